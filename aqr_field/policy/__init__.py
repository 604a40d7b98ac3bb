"""Policies the drones fly: the scout's Q-table and its routes, the capture network, packages."""
