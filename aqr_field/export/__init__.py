"""The run's deliverables for the field crew: the sick-plant list (``plant_list``) and its
files (``formats``: CSV, GeoJSON, KML, GeoPackage)."""
