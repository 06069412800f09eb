"""Camera calibration: initial extrinsics (mocap file or ChArUco board) refined by ICP -> calib file."""
