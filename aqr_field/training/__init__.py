"""Headless training of the scout Q-table and the capture DQN (torch only in the trainers).

Importing this package registers ``aqr_field/Scout-v0`` with gymnasium.
"""

import gymnasium

if "aqr_field/Scout-v0" not in gymnasium.registry:
    gymnasium.register(id="aqr_field/Scout-v0", entry_point="aqr_field.training.scout_env:ScoutEnv")
