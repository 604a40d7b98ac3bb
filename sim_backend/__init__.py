"""Everything simulated: plantation, kinematic multirotor, sensors, renderer, MAVLink autopilot.

This package never imports ``aqr_field``: it stands in for the world and the vehicle.
"""
