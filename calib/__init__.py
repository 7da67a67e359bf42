"""Camera intrinsics and quantisation calibration (torch-free)."""
