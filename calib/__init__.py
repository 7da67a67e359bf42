"""Camera calibration: a chessboard video or image folder -> cam.json (`sharp-calib`), on the core's intrinsics."""
