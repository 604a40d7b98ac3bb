"""Vehicle backends behind ``aqr_field.vehicles.base.Vehicle``: the in-process sim and MAVSDK.

``factory.build_vehicles`` picks the backend a mission (or ``rehearse``) names.
"""
