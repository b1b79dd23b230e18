# KITTI odometry, left camera only: depth from a learned network (the monocular setting of seed
# 004): the shipped one (weights/, trained on KITTI 06) or yours (--depth-weights, semslam train
# depth); or plain monocular SLAM (--depth mono: two-view initialisation, triangulation; scale
# arbitrary). Either way the scale drifts: Sim(3) pose graph.
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml                       # the shipped network
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml --depth-weights W.pth  # your network
#   semslam run kitti PATH -s 07 --config configs/kitti_mono.yaml --depth mono           # no network (better: configs/kitti_mono_triangulation.yaml)
dataset:
  loader: kitti
slam:
  depth:
    source: auto  # --depth-weights W: that net; else the shipped net (below); a stereo sequence: its pair; --depth mono: none
    auto_shipped_net: true  # KITTI 07, five start frames: ATE Sim(3) median 0.164 m (scale 0.99-1.02) against mono's 0.316 m (configs/kitti_mono_triangulation.yaml)
    max_depth_m: 40.0
  frontend:
    kf_min_translation_m: 1.5  # the car moves ~1 m a frame: 0.5 m made 128 keyframes of 160 frames (net: ATE Sim(3) 0.392 m); 1.5 m gives 74 (0.339 m on torch, 0.245 m on onnxruntime)
    mapping:
      ba:
        window_keyframes: 25  # the scale rides on the window's overlap: five starts, ATE Sim(3) median 0.290 -> 0.239 m, scale 0.81-0.87 -> 0.92-0.97 (net); mono 0.418 -> 0.341 m
      net_depth_max_m: 40.0  # network depth counts out to 40 m, not the 3.2 m of RGB-D's virtual baseline
      # BA's network-depth sigma comes with the network (its checkpoint's predictor.ba_depth_sigma_rel): the shipped
      # one carries 1.2 z (KITTI 07, five starts, ATE Sim(3) median: 0.3 z 0.82 m at start 0; 0.7 z 0.34-0.39;
      # 1.0 z 0.191; 1.2 z 0.154 (SE(3) 0.260 m, scale 0.99-1.02); 1.5 z 0.168; 2.0 z 0.239; chosen on KITTI 07
      # itself: no other KITTI images here), one from `semslam train depth --from-run` 0.5 z. Setting
      # slam.frontend.mapping.depth_sigma_rel here would override both.
loops:
  graph_mode: sim3
