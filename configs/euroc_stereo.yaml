# EuRoC MAV (ASL folder mav0/cam0, cam1 + sensor.yaml), rectified stereo depth; ground truth
# through the body-camera transform T_BS.
#   semslam run euroc PATH --config configs/euroc_stereo.yaml
dataset:
  loader: euroc
slam:
  depth:
    source: stereo
    max_depth_m: 10.0  # the Vicon room: 0.11 m baseline, about 5 px of disparity at 10 m
