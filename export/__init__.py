"""Stage-by-stage ONNX export of the SHARP reference models (`sharp-export`)."""
