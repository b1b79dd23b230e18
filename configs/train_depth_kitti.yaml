# Self-supervised fine-tuning of the fast depth network on KITTI 07 frames 0-99 (sparse depth
# triangulated from ORB matches with the GT poses). Frames 100-159 are validation only (never
# trained on); the tracker is then run on them with --depth net.
net:
  arch: mobilenet_v2
  decoder_channels: [96, 64, 32]     # stop at stride 4: cheaper on a CPU
  frozen_encoder_blocks: 14          # ImageNet features up to stride 16 fixed (computed once per image)
  coord_channels: true               # depth of the road is mostly a function of the image row
  depth_prior_m: 10.0
predictor:
  input_hw: [128, 416]
  num_threads: 1                     # on a shared 2-core CPU one thread is much faster than two
train:
  - kind: posed
    loader: kitti
    path: ../shared/data/kitti_odometry_07_f0000-0159
    sequence: "07"
    start: 0
    stop: 100
    max_depth_m: 60.0
val:
  - kind: posed
    loader: kitti
    path: ../shared/data/kitti_odometry_07_f0000-0159
    sequence: "07"
    start: 100
    stop: 160
    step: 3
    max_depth_m: 60.0
augment:                             # with the frozen prefix cached, only the flip is used
  scales: [1.0, 1.1, 1.2]
  rotation_prob: 0.0                 # road scenes: no 90/180 degree rotations
  hflip_prob: 0.5
  color_range: [1.0, 1.0]            # gray images: no colour change
  brightness_range: [-0.1, 0.1]
loss:
  berhu: 1.0
optimizer: adam
lr: 1.0e-3
weight_decay: 0.0
lr_step_iterations: 800
lr_gamma: 0.3
batch_size: 8
iterations: 2000
time_limit_min: 22
val_every: 250
log_every: 20
num_threads: 1
out_dir: weights/depth_kitti07
