"""Camera calibration: ChArUco boards, eye-to-hand and eye-in-hand solves, the calibration store."""
