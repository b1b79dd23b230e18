# TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt), the sensor's depth. The camera is guessed from a
# "freiburgN" folder name; set it with --opt camera=fr1|fr2|fr3 (or a camera YAML) otherwise.
#   semslam run tum PATH --config configs/tum_rgbd.yaml
dataset:
  loader: tum
slam:
  depth:
    source: sensor
    max_depth_m: 6.0  # Kinect depth beyond ~6 m is sparse and noisy
