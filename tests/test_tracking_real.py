"""The frontend on real images with stereo depth: KITTI 06 (60 m of driving) and EuRoC V1_01 (still)."""

import numpy as np
import pytest

from app.bench import bench_frontend
from slam.datasets import build_dataset
from slam.depth import DepthConfig, build_depth_source
from slam.frontend import Frontend, FrontendConfig
from slam.geometry import inv_se3
from slam.metrics import ate


def test_kitti06_stereo_beats_frame_to_frame_pnp(shared_data):
    root = shared_data / "kitti_odometry_06_f0000-0050_stereo"
    if not root.exists():
        pytest.skip(f"{root} absent")
    out = bench_frontend(root, "06")
    ours, base = out["semslam frontend"], out["frame-to-frame PnP"]
    assert ours["tracked"] == 51
    assert ours["ate_se3"] < 0.10
    assert ours["ate_se3"] < base["ate_se3"]


def test_euroc_still_vehicle_does_not_drift(shared_data):
    root = shared_data / "euroc_V1_01_easy_first95"
    if not root.exists():
        pytest.skip(f"{root} absent")
    ds = build_dataset("euroc", root)
    src = build_depth_source(DepthConfig(source="stereo"), ds.camera)
    fe = Frontend(FrontendConfig(), ds.camera)
    res = [fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f)) for f in ds]
    assert all(r.state in ("INIT", "OK") for r in res)
    est = np.array([r.T_world_cam for r in res])
    gt = np.array([inv_se3(ds.gt_poses[0]) @ g for g in ds.gt_poses])
    # Without any alignment: the estimated path stays within 5 cm of the GT path from the same start.
    assert np.max(np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)) < 0.05
    assert ate(est, ds.gt_poses, align="se3")["rmse"] < 0.02
