# A pinhole camera for `folder` / `video` (and TUM's camera= option): pixels, OpenCV distortion.
# These are NYU Depth V2's Kinect RGB intrinsics at 640x480; measure your own (cv2.calibrateCamera).
fx: 518.857901
fy: 519.469611
cx: 325.582449
cy: 253.736166
width: 640
height: 480
dist: [0.0, 0.0, 0.0, 0.0, 0.0]  # k1 k2 p1 p2 k3; zeros = already undistorted
