"""aqr-field: fly the AQR scout + capture drone pair on real PX4 / MAVSDK vehicles.

Importing the package registers ``aqr_field/Scout-v0`` with gymnasium (the usual form:
``import aqr_field; gymnasium.make("aqr_field/Scout-v0")``). The entry point is a string,
so nothing of the training code, and no torch, is imported until ``make`` is called.
"""

import gymnasium

__version__ = "0.1.0"

if "aqr_field/Scout-v0" not in gymnasium.registry:
    gymnasium.register(id="aqr_field/Scout-v0", entry_point="aqr_field.training.scout_env:ScoutEnv")
