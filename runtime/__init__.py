"""Torch-free onnxruntime pipeline: numpy, opencv and onnxruntime only."""
