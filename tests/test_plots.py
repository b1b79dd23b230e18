"""Figures of results (app.plots): what they are drawn from, and that a run with ground truth gets them."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from app.plots import accepted_loops, plot_pair, top_view_axes
from slam.metrics import write_tum


def test_top_view_looks_down_the_cameras_image_down_axis():
    from scipy.spatial.transform import Rotation

    s = np.linspace(0, 1, 50)
    # KITTI: world = first camera frame (y down); a nearly straight drive that climbs 2 m over 60 m
    # spreads more in y than in x, yet the top view is x-z.
    kitti = np.tile(np.eye(4), (50, 1, 1))
    kitti[:, :3, 3] = np.c_[0.5 * s, -2.0 * s, 60 * s]
    kitti[:, :3, :3] = Rotation.from_euler("y", 0.3 * s[:, None]).as_matrix()
    assert top_view_axes(kitti) == (0, 2)
    # A room with z up: cameras look horizontally, image down = world -z.
    room = np.tile(np.eye(4), (50, 1, 1))
    room[:, :3, :3] = Rotation.from_euler("ZX", np.c_[2 * np.pi * s, np.full_like(s, -np.pi / 2)]).as_matrix()
    assert np.allclose(room[:, 2, 1], -1.0)
    assert top_view_axes(room) == (0, 1)


def test_accepted_loops_come_from_keyframes_and_loops_csv(tmp_path):
    with open(tmp_path / "keyframes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["kf_id", "frame_index", "timestamp_s", "tx", "ty", "tz", "qx", "qy", "qz", "qw"])
        for k in range(5):
            w.writerow([k, 3 * k, f"{0.3 * k:.9f}", 0, 0, 0, 0, 0, 0, 1])
    with open(tmp_path / "loops.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["query_kf", "match_kf", "status"])
        w.writeheader()
        w.writerow({"query_kf": 4, "match_kf": 0, "status": "accepted"})
        w.writerow({"query_kf": 3, "match_kf": 1, "status": "rejected"})
    assert accepted_loops(tmp_path) == [(pytest.approx(1.2), 0.0)]
    assert accepted_loops(tmp_path / "missing") == []


def test_plot_pair_draws_both_figures(tmp_path):
    import matplotlib.image as mpimg

    s = np.linspace(0, 2 * np.pi, 80)
    t = 0.1 * np.arange(len(s))
    P = np.tile(np.eye(4), (len(s), 1, 1))
    P[:, :3, 3] = np.c_[np.cos(s), np.sin(s), np.zeros_like(s)]
    E = P.copy()
    E[:, :3, 3] += np.random.default_rng(0).normal(0, 0.05, (len(s), 3))
    write_tum(tmp_path / "gt.txt", t, P)
    write_tum(tmp_path / "est.txt", t, E)
    pngs = plot_pair(tmp_path / "est.txt", tmp_path / "gt.txt", tmp_path / "out", loops=[(7.9, 0.0)])
    assert [p.name for p in pngs] == ["trajectory.png", "errors.png"]
    traj, err = (mpimg.imread(p) for p in pngs)
    assert traj.shape[:2] == (660, 770) and err.shape[:2] == (440, 1210)  # figsize x dpi 110
    # Not blank: the colour-mapped estimate puts saturated pixels on the white canvas.
    rgb = traj[..., :3]
    assert (rgb.max(-1) - rgb.min(-1) > 0.3).mean() > 0.005


def test_a_run_with_ground_truth_writes_its_plots(tmp_path):
    from app.config import load_config
    from app.pipeline import Pipeline

    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 24, "width": 160, "height": 120}},
                             "output": {"out_dir": str(tmp_path)}, "detector": {"name": "none"}, "loops": {"encoder": "none"}})
    s = Pipeline(cfg).run(progress=False)
    for png in ("trajectory.png", "errors.png"):
        assert (s.run_dir / png).stat().st_size > 20_000
    off = load_config(None, {**cfg.model_dump(), "output": {"out_dir": str(tmp_path / "off"), "plots": False}})
    s2 = Pipeline(off).run(progress=False)
    assert not (s2.run_dir / "trajectory.png").exists()
