"""Monocular mode: two-view initialisation, tracking without depth, and ``--depth auto`` choosing it."""

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from app.bench import _FinalTrajectory
from app.config import load_config
from app.pipeline import Pipeline
from slam.datasets import build_dataset
from slam.depth import resolve_depth_source
from slam.errors import DepthError
from slam.features import FeatureConfig, OrbExtractor, extract_features
from slam.geometry import inv_se3, rotation_angle_deg
from slam.initializer import InitializerConfig, TwoViewInitializer
from slam.metrics import evaluate
from slam.system import SlamConfig, SlamSystem


@pytest.fixture(scope="module")
def room():
    return build_dataset("synthetic", None, n_frames=150, width=320, height=240)


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


def _feats(ds, i):
    return extract_features(OrbExtractor(FeatureConfig()), ds[i].rgb, None, ds.camera)


def test_two_view_initialisation_recovers_the_motion(room):
    """The raw two-view estimate (before BA) on frames 0 and 3 of the room (8 deg of rotation)."""
    ini = TwoViewInitializer(InitializerConfig(), room.camera.K, 1.2)
    res = ini.try_initialize(_feats(room, 0), _feats(room, 3))
    assert res is not None, ini.last_reason
    T_gt = inv_se3(room.gt_poses[3]) @ room.gt_poses[0]
    assert rotation_angle_deg(res.T_cur_ref[:3, :3].T @ T_gt[:3, :3]) < 4.0
    assert _angle_deg(res.T_cur_ref[:3, 3], T_gt[:3, 3]) < 8.0
    # Points in front of the reference, scaled to median depth 1, one per matched keypoint pair.
    assert len(res.kp_ref) == len(res.kp_cur) == len(res.xyz_ref) >= 60
    assert np.all(res.xyz_ref[:, 2] > 0) and abs(np.median(res.xyz_ref[:, 2]) - 1.0) < 1e-9


def test_initialisation_refuses_a_pair_without_parallax(room):
    ini = TwoViewInitializer(InitializerConfig(), room.camera.K, 1.2)
    f = _feats(room, 0)
    assert ini.try_initialize(f, f) is None
    assert ini.last_reason


def test_mono_system_initialises_and_tracks_every_later_frame(room):
    """60 frames of the room loop without depth: a map from two views, then every frame tracked."""
    system = SlamSystem(SlamConfig.model_validate({"depth": {"source": "mono"}}), room.camera)
    seen = []
    system.add_keyframe_listener(lambda kf, frame, depth: seen.append((kf.id, frame.index, depth)))
    fe = system.frontend
    traj, states, idx = _FinalTrajectory(fe), [], []
    for i in range(60):
        r, depth = system.process(room[i])
        assert depth is None
        states.append(r.state)
        if fe.keyframes:
            traj.add(r)
            idx.append(i)
    init = fe.init_frame
    assert init is not None and init <= 5
    assert states[:init] == ["WAIT"] * init and states[init] == "INIT"
    assert Counter(states[init + 1:]) == Counter({"OK": 60 - init - 1})
    # The reference frame became keyframe 0 and its listeners saw it, before keyframe 1.
    assert [s[0] for s in seen[:2]] == [0, 1] and seen[0][1] < init == seen[1][1]
    assert len(seen) == len(fe.keyframes)
    assert fe.map.n_alive > 500
    # After the initial BA the second keyframe's motion is accurate (up to scale).
    k0, k1 = fe.keyframes[0], fe.keyframes[1]
    T = inv_se3(k1.T_world_cam) @ k0.T_world_cam
    T_gt = inv_se3(room.gt_poses[k1.frame_index]) @ room.gt_poses[k0.frame_index]
    assert rotation_angle_deg(T[:3, :3].T @ T_gt[:3, :3]) < 1.0 and _angle_deg(T[:3, 3], T_gt[:3, 3]) < 3.0
    P = traj.poses()
    keep = np.array([states[i] != "WAIT" for i in idx])
    ii = np.array(idx)[keep]
    m = evaluate(room.timestamps_s[ii], P[keep], room.timestamps_s[ii], room.gt_poses[ii])
    assert m["ate_sim3"]["rmse"] < 0.05


def test_auto_depth_resolution():
    assert resolve_depth_source("auto", True, True, None) == "sensor"
    assert resolve_depth_source("auto", False, True, None) == "stereo"
    assert resolve_depth_source("auto", False, False, None) == "mono"
    assert resolve_depth_source("auto", True, False, "w.pt") == "net"
    assert resolve_depth_source("stereo", True, True, None) == "stereo"
    # The shipped network comes after the dataset's own depth, before mono.
    assert resolve_depth_source("auto", False, False, None, shipped_net=True) == "net"
    assert resolve_depth_source("auto", True, False, None, shipped_net=True) == "sensor"
    assert resolve_depth_source("auto", False, True, None, shipped_net=True) == "stereo"


def test_auto_stays_mono_unless_the_shipped_network_is_allowed(tmp_path):
    ds = build_dataset("synthetic", None, n_frames=8, width=320, height=240)
    ds.has_depth = False
    cfg = load_config(None, {"dataset": {"loader": "synthetic"}, "detector": {"name": "none"}, "output": {"out_dir": str(tmp_path)}})
    assert cfg.slam.depth.source == "auto" and not cfg.slam.depth.auto_shipped_net
    p = Pipeline(cfg, dataset=ds)
    assert p.cfg.slam.depth.source == "mono" and p.cfg.slam.depth.weights is None


@pytest.mark.parametrize("source", ["auto", "net"])
def test_net_and_allowed_auto_use_the_shipped_network_without_weights(tmp_path, source):
    """No --depth-weights, a dataset with neither depth nor stereo: net (and auto with
    auto_shipped_net) load the shipped weights/depth_mobilenet_kitti.pth; metrics.json names it."""
    from slam.paths import default_depth_weights

    shipped = default_depth_weights()
    assert shipped is not None, "weights/depth_mobilenet_kitti.pth is missing from the checkout"
    ds = build_dataset("synthetic", None, n_frames=8, width=320, height=240)
    ds.has_depth = False
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "n_frames": 3}, "detector": {"name": "none"},
                             "slam": {"depth": {"source": source, "auto_shipped_net": source == "auto"}},
                             "output": {"out_dir": str(tmp_path), "plots": False}})
    p = Pipeline(cfg, dataset=ds)
    assert p.cfg.slam.depth.source == "net" and p.cfg.slam.depth.weights == str(shipped)
    assert p.system.depth_source.name == "net"
    s = p.run(progress=False)
    m = json.loads((s.run_dir / "metrics.json").read_text())
    assert m["depth_source"] == "net" and m["depth_weights"] == str(shipped) and m["frames"] == 3
    net = m["depth_net"]
    assert net["weights"] == str(shipped) and net["calls"] == 3 and net["input_hw"] == [128, 416]
    assert 0 < net["cpu_ms_median"] and 0 < net["ms_median"]


def test_weights_given_through_a_link_are_recorded_as_the_real_file(tmp_path):
    """--depth-weights results/.../latest/W: the run records W's real path, since ``latest`` moves to
    the new run's own folder (where a later --from-run would find no W)."""
    from slam.paths import default_depth_weights

    shipped = default_depth_weights()
    assert shipped is not None, "weights/depth_mobilenet_kitti.pth is missing from the checkout"
    (tmp_path / "old_run").mkdir()
    (tmp_path / "old_run" / "w.pth").symlink_to(shipped)
    (tmp_path / "latest").symlink_to(tmp_path / "old_run")
    given = str(tmp_path / "latest" / "w.pth")
    cfg = load_config(None, {"dataset": {"loader": "synthetic"}, "detector": {"name": "none"},
                             "slam": {"depth": {"source": "net", "weights": given}},
                             "output": {"out_dir": str(tmp_path / "out"), "plots": False}})
    p = Pipeline(cfg, dataset=build_dataset("synthetic", None, n_frames=4, width=320, height=240))
    assert p.cfg.slam.depth.weights == str(Path(shipped).resolve()) != given


def test_net_without_any_weights_names_what_is_missing(tmp_path):
    ds = build_dataset("synthetic", None, n_frames=4, width=320, height=240)
    ds.has_depth = False
    cfg = load_config(None, {"dataset": {"loader": "synthetic"}, "detector": {"name": "none"},
                             "slam": {"depth": {"source": "net", "shipped_weights": False}}, "output": {"out_dir": str(tmp_path)}})
    with pytest.raises(DepthError, match="needs --depth-weights PATH.*shipped_weights is off"):
        Pipeline(cfg, dataset=ds)


def test_auto_runs_mono_on_a_dataset_without_depth_and_closes_the_loop(tmp_path):
    """The room loop (150 frames) without depth: auto picks mono, metrics.json says so, WAIT frames
    are not evaluated, and the loop closes in the Sim(3) graph on map points (no depth anywhere)."""
    ds = build_dataset("synthetic", None, n_frames=150, width=320, height=240)
    ds.has_depth = False
    cfg = load_config(None, {"dataset": {"loader": "synthetic"}, "detector": {"name": "none"},
                             "output": {"out_dir": str(tmp_path), "plots": False}})
    assert cfg.slam.depth.source == "auto"
    p = Pipeline(cfg, dataset=ds)
    assert p.backend.mode == "sim3"
    s = p.run(progress=False)
    m = json.loads((s.run_dir / "metrics.json").read_text())
    assert m["status"] == "finished" and m["depth_source"] == "mono"
    assert m["init_frame"] is not None and m["frames_before_init"] == m["init_frame"] <= 5
    assert m["lost_frames"] == 0 and m["trajectory"]["n_matched"] == 150 - m["frames_before_init"]
    assert m["loops"]["loops_accepted"] >= 1
    after, before = m["trajectory"]["ate_sim3"]["rmse"], m["trajectory_before_loops"]["ate_sim3"]["rmse"]
    assert after < 0.04 and after < 0.6 * before
