# Eight short runs for `semslam batch` (issue 17's measurement; benchmarks/NOTES.md has the figures):
# KITTI 06 stereo, the demo's synthetic room with two depth noises, the EuRoC clip; two repeats each.
#   semslam batch benchmarks/batch_short.yaml --workers 2
# Paths are relative to the repository root (run it from there).
out_dir: results/batch/short
repeats: 2
resources: {num_cpus: 1}
runs:
  - name: kitti06
    loader: kitti
    path: ../shared/data/kitti_odometry_06_f0000-0050_stereo
    sequence: "06"
    config: configs/kitti_stereo.yaml
    n_frames: 20
  - name: synthetic        # the demo's loop (300 frames a lap), its first 40 frames
    loader: synthetic
    depth: sensor
    n_frames: 40
    variants:
      noise0: {dataset: {options: {n_frames: 300, depth_noise_m: 0.0}}}
      noise8mm: {dataset: {options: {n_frames: 300, depth_noise_m: 0.008}}}
  - name: euroc
    loader: euroc
    path: ../shared/data/euroc_V1_01_easy_first95
    config: configs/euroc_stereo.yaml
    n_frames: 30
