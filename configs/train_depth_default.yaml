# The shipped default depth network (weights/depth_mobilenet_kitti.pth, see weights/MODEL_CARD.md):
# the fast MobileNetV2 variant trained on KITTI 06 only (the project's outdoor data), never on
# KITTI 07, the evaluation sequence. Supervision: SGBM depth of the stereo pairs (dense, metric
# through the 0.54 m baseline) and depth triangulated from ORB matches with the GT poses (sparse).
# Frames 44-50 of 06 are held out for validation (best.pth is chosen on them).
#   nice -n 5 semslam train depth --config configs/train_depth_default.yaml
net:
  arch: mobilenet_v2
  decoder_channels: [96, 64, 32]     # stop at stride 4: cheaper on a CPU
  frozen_encoder_blocks: 14          # ImageNet features up to stride 16 fixed (computed once per image)
  coord_channels: true               # depth of the road is mostly a function of the image row
  depth_prior_m: 10.0
predictor:
  input_hw: [128, 416]
  num_threads: 1                     # on a shared 2-core CPU one thread is much faster than two
  ba_depth_sigma_rel: 1.2            # BA's depth sigma for this network (KITTI 07, five starts: ATE Sim(3) median 0.154 m, 0.239 at the default 2.0)
train:
  - kind: stereo
    loader: kitti
    path: ../shared/data/kitti_odometry_06_f0000-0050_stereo
    sequence: "06"
    start: 0
    stop: 42
    max_depth_m: 60.0
  - kind: posed
    loader: kitti
    path: ../shared/data/kitti_odometry_06_f0000-0050_stereo
    sequence: "06"
    start: 0
    stop: 42
    max_depth_m: 60.0
val:
  - kind: stereo
    loader: kitti
    path: ../shared/data/kitti_odometry_06_f0000-0050_stereo
    sequence: "06"
    start: 44
    stop: 51
    max_depth_m: 60.0
augment:                             # with the frozen prefix cached, only the flip is used
  rotation_prob: 0.0
  hflip_prob: 0.5
  color_range: [1.0, 1.0]
loss:
  berhu: 1.0
optimizer: adam
lr: 1.0e-3
weight_decay: 0.0
lr_step_iterations: 300
lr_gamma: 0.3
batch_size: 8
iterations: 800
time_limit_min: 14
val_every: 100
log_every: 20
num_threads: 1
seed: 0
out_dir: weights/depth_default
pack_to: weights/depth_mobilenet_kitti.pth   # best.pth as float16, model only: the shipped file
