# NYU Depth V2: a raw capture folder (r-*.ppm / d-*.pgm, Kinect depth) or the labeled .mat, with the
# sensor's depth and NYU's published camera. An RGB-only folder has no depth: auto then uses the
# network with --depth-weights, else mono (which needs a sequence: single shots cannot initialise).
#   semslam run nyu PATH --config configs/nyu.yaml
dataset:
  loader: nyu
slam:
  depth:
    source: auto  # sensor depth when the folder has it
    max_depth_m: 8.0  # NYU's depth maps end near 10 m; the far end is the noisiest
