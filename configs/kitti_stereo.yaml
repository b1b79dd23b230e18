# KITTI odometry, stereo depth (SGBM on image_0 + image_1): the reference run on real images.
#   semslam run kitti PATH -s 06 --config configs/kitti_stereo.yaml
dataset:
  loader: kitti
slam:
  depth:
    source: stereo
    max_depth_m: 40.0
    sgbm_block_size: 11
