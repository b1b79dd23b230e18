# KITTI odometry with stereo depth (SGBM): semslam run kitti PATH -s 06 --config configs/kitti_stereo.yaml
slam:
  depth:
    source: stereo
    max_depth_m: 40.0
    sgbm_block_size: 11
