# KITTI odometry, left camera only, depth from a trained network (semslam train depth): the
# monocular setting of seed 004. The network's scale drifts, so the pose graph is Sim(3).
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml --depth-weights W.pt
dataset:
  loader: kitti
slam:
  depth:
    source: net
    max_depth_m: 40.0
loops:
  graph_mode: sim3
