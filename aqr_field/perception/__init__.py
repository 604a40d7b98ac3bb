"""What the scout sees: frame sources, the ONNX detector, georeferencing, the detection map."""
