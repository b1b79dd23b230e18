# KITTI odometry, left camera only: with --depth-weights, depth from a trained network (semslam
# train depth; the monocular setting of seed 004), else plain monocular SLAM (two-view
# initialisation, triangulation; scale arbitrary). Either way the scale drifts: Sim(3) pose graph.
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml                     # mono
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml --depth-weights W.pt  # learned depth
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml --depth net             # the shipped network (weights/)
dataset:
  loader: kitti
slam:
  depth:
    source: auto  # net with --depth-weights, else mono (a stereo sequence: its pair); --depth net: the shipped net
    max_depth_m: 40.0
  frontend:
    kf_min_translation_m: 1.5  # the car moves ~1 m a frame: 0.5 m made 128 keyframes of 160 frames (net: ATE Sim(3) 0.392 m); 1.5 m gives 74 (0.339 m)
    mapping:
      net_depth_max_m: 40.0  # network depth counts out to 40 m, not the 3.2 m of RGB-D's virtual baseline
loops:
  graph_mode: sim3
