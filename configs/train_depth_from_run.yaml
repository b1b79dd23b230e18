# `semslam train depth --from-run RESULTS`: fine-tune the depth network on a sequence semslam itself
# tracked (its poses, no ground truth). The run's frames become one `posed` source whose sparse depth
# is triangulated from ORB matches with the run's poses; the network starts from the one the run
# used (else the shipped weights/depth_mobilenet_kitti.pth). The architecture must be that network's.
net:
  arch: mobilenet_v2
  decoder_channels: [96, 64, 32]
  frozen_encoder_blocks: 14
  coord_channels: true
  depth_prior_m: 10.0
predictor:
  input_hw: [128, 416]
  num_threads: 1
  # BA's depth sigma the fine-tuned network carries (sigma_z / z). KITTI 07, the shipped network's run from
  # frame 0 fine-tuned, then tracked from starts 0-4: ATE Sim(3) median 0.181 m at 1.2 z (the shipped
  # network's own value), 0.111 m at 0.5 z (the shipped network: 0.154 m); benchmarks/NOTES.md.
  ba_depth_sigma_rel: 0.5
augment:
  rotation_prob: 0.0
  hflip_prob: 0.5
  color_range: [1.0, 1.0]
loss:
  berhu: 1.0
optimizer: adam
lr: 3.0e-4
weight_decay: 0.0
lr_step_iterations: 200
lr_gamma: 0.3
batch_size: 8
iterations: 300
time_limit_min: 10
val_every: 100
log_every: 20
num_threads: 1
seed: 0
