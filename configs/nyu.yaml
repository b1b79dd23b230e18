# NYU Depth V2: a raw capture folder (r-*.ppm / d-*.pgm, Kinect depth) or the labeled .mat, with the
# sensor's depth and NYU's published camera. An RGB-only folder has no depth: add --depth net.
#   semslam run nyu PATH --config configs/nyu.yaml
dataset:
  loader: nyu
slam:
  depth:
    source: sensor
    max_depth_m: 8.0  # NYU's depth maps end near 10 m; the far end is the noisiest
