# KITTI odometry, left camera only, no depth network: plain monocular SLAM (two-view initialisation,
# triangulation, scale arbitrary) with ORB-SLAM's extractor and ORB-SLAM2's monocular triangulation
# settings (the other presets keep OpenCV's extractor: slam/features.py, FeatureConfig.extractor).
#   semslam run kitti PATH -s 07 --config configs/kitti_mono_triangulation.yaml
# KITTI 07 frames 0-159, starts 0-4 (--start K, --sync): ATE Sim(3) 0.336 0.316 0.330 0.284 0.309 m, every
# frame after initialisation tracked; configs/kitti_mono.yaml with --depth mono: 0.338 0.282 0.367 1.910 0.364.
dataset:
  loader: kitti
slam:
  depth:
    source: mono
    max_depth_m: 40.0
  frontend:
    kf_min_translation_m: 1.5  # as configs/kitti_mono.yaml (the map's scale is arbitrary: keyframes come from the tracked-points ratio)
    features:
      extractor: orbslam  # FAST per level, 20 then 7 in empty 30 px cells, each level's share spread (ORB-SLAM, Sec. IV-A)
    mapping:
      triangulation_neighbors: 20  # ORB-SLAM2's monocular value (5 elsewhere)
      triangulation_ratio: 0.6     # ORB-SLAM2's CreateNewMapPoints (0.9 elsewhere)
      ba:
        window_keyframes: 25  # the monocular default, said here as in configs/kitti_mono.yaml
loops:
  graph_mode: sim3
