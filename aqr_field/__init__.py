"""aqr-field: fly the AQR scout + capture drone pair on real PX4 / MAVSDK vehicles."""

__version__ = "0.1.0"
