"""Headless training of the scout Q-table and the capture DQN (torch only in the trainers).

``aqr_field/Scout-v0`` is registered with gymnasium by ``import aqr_field``.
"""
