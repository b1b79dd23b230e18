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
  frontend:
    # The car moves ~1.2 m a frame: at the default 0.5 m every frame was a keyframe in --sync, while the
    # concurrent run deferred every other one to its busy mapping (51 against 27 keyframes), so the two
    # modes mapped different keyframes. With 1.5 m both make 26: --sync 0.0710 m ATE SE(3) (0.0785 before)
    # at 5.3-6.0 fps (3.2), and six concurrent runs 0.068-0.076 m (seven before: 0.064-0.084).
    kf_min_translation_m: 1.5
