# KITTI odometry, stereo depth (SGBM on image_0 + image_1): the reference run on real images.
#   semslam run kitti PATH -s 06 --config configs/kitti_stereo.yaml
dataset:
  loader: kitti
slam:
  depth:
    source: stereo
    max_depth_m: 40.0
    sgbm_block_size: 11
    # SGBM on the half-size pair (613x185, the same 128 px disparity range at full size): on KITTI 06
    # frames 0-50, 9.7 ms a pair against 49 ms (two threads), and --sync ATE SE(3) 0.0785 m against 0.0872.
    sgbm_downscale: 2
