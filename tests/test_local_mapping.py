"""Local mapping on the synthetic room: covisibility, observations, triangulation, culling, BA's effect."""

import numpy as np
import pytest

from app.bench import track_synthetic
from slam.covisibility import CovisibilityGraph
from slam.datasets import build_dataset
from slam.depth import DepthConfig, SensorDepth
from slam.features import Features
from slam.frontend import Frontend, FrontendConfig
from slam.geometry import inv_se3, transform
from slam.map import Keyframe, MapPoints
from slam.metrics import ate


def _kf(kf_id: int, point_ids) -> Keyframe:
    n = len(point_ids)
    f = Features(np.zeros((n, 2)), np.zeros((n, 2), np.float32), np.zeros(n, np.int32), np.zeros((n, 32), np.uint8),
                 np.zeros(n, np.float32), np.zeros((n, 3)))
    return Keyframe(kf_id, kf_id, float(kf_id), np.eye(4), f, np.asarray(point_ids, np.int64))


def test_covisibility_weights_windows_and_removal():
    mp = MapPoints()
    mp.add(np.zeros((6, 3)), np.zeros((6, 32), np.uint8), np.ones(6), 0, np.zeros((6, 3)))
    kfs = [_kf(0, [0, 1, 2, 3]), _kf(1, [0, 1, 2, -1]), _kf(2, [2, 3, 4, 5]), _kf(3, [4, 5, -1, -1])]
    g = CovisibilityGraph()
    for kf in kfs:
        mp.add_observations(kf, np.nonzero(kf.point_ids >= 0)[0])
        g.update(kf, mp)
    assert g.weight(0, 1) == 3 and g.weight(1, 0) == 3
    assert g.weight(0, 2) == 2 and g.weight(1, 2) == 1 and g.weight(2, 3) == 2 and g.weight(0, 3) == 0
    assert g.neighbors(0) == [1, 2] and g.neighbors(0, min_weight=3) == [1]
    # The window: strongest neighbours first, then neighbours of neighbours.
    assert g.local_window(0, n_local=2, min_weight=1) == [0, 1]
    assert g.local_window(0, n_local=4, min_weight=1) == [0, 1, 2, 3]
    g.remove(2)
    assert 2 not in g and g.neighbors(3) == [] and g.neighbors(0) == [1]


def test_replace_moves_observations_and_kills_the_duplicate():
    mp = MapPoints()
    mp.add(np.zeros((2, 3)), np.zeros((2, 32), np.uint8), np.ones(2), 0, np.zeros((2, 3)))
    kfs = [_kf(0, [0, -1]), _kf(1, [1, -1]), _kf(2, [0, 1])]
    for kf in kfs:
        mp.add_observations(kf, np.nonzero(kf.point_ids >= 0)[0])
    mp.replace(1, 0, kfs)
    assert not mp.alive[1] and mp.alive[0]
    assert mp.obs[0] == {0: 0, 1: 0, 2: 0}
    # Keyframe 2 saw both: it keeps its observation of the survivor and drops the duplicate's.
    assert kfs[1].point_ids[0] == 0 and kfs[2].point_ids.tolist() == [0, -1]


@pytest.fixture(scope="module")
def sparse_run():
    """80 frames of the room with exact depth only up to 3 m: farther keypoints get points by triangulation."""
    ds = build_dataset("synthetic", None, n_frames=80, width=320, height=240)
    fe = Frontend(FrontendConfig(), ds.camera)
    src = SensorDepth(DepthConfig(max_depth_m=3.0))
    res = [fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f)) for f in ds]
    return ds, fe, res


def test_observations_and_keyframe_point_ids_agree(sparse_run):
    _, fe, _ = sparse_run
    mp = fe.map
    for p in np.nonzero(mp.alive)[0].tolist():
        assert mp.obs[p], f"alive point {p} has no observation"
        for kf_id, k in mp.obs[p].items():
            assert fe.keyframes[kf_id].point_ids[k] == p
    for kf in fe.keyframes:
        for k in np.nonzero(kf.point_ids >= 0)[0].tolist():
            p = kf.point_ids[k]
            assert mp.alive[p] and mp.obs[p].get(kf.id) == k
    # The covisibility weights are the counts of shared points.
    kf = fe.keyframes[-1]
    mine = set(kf.point_ids[kf.point_ids >= 0].tolist())
    for j in fe.mapper.covis.neighbors(kf.id):
        other = fe.keyframes[j]
        assert fe.mapper.covis.weight(kf.id, j) == len(mine & set(other.point_ids[other.point_ids >= 0].tolist()))
    n_obs = mp.n_obs(np.nonzero(mp.alive)[0])
    assert (n_obs >= 3).sum() > 300, "points should be seen from several keyframes"


def test_triangulated_points_lie_on_the_scene(sparse_run):
    ds, fe, res = sparse_run
    assert all(r.state in ("INIT", "OK") for r in res)
    mp = fe.map
    # Points created by triangulation have no depth-derived weight.
    tri = np.nonzero(mp.alive & (mp.weight == 0))[0]
    assert len(tri) > 100, len(tri)
    # Each one's depth in its first keyframe against the scene's exact depth at that pixel.
    errs = []
    for p in tri[:300].tolist():
        kf_id, k = min(mp.obs[p].items())
        kf = fe.keyframes[kf_id]
        u, v = np.rint(kf.features.uv_raw[k]).astype(int)
        z_true = ds[kf.frame_index].depth_m[v, u]
        z_est = transform(inv_se3(kf.T_world_cam), mp.xyz[p][None])[0, 2]
        errs.append(abs(z_est - z_true) / z_true)
    assert np.median(errs) < 0.02, np.median(errs)
    est = np.array([r.T_world_cam for r in res])
    assert ate(est, ds.gt_poses, align="se3")["rmse"] < 0.03


def test_keyframe_culling_keeps_tracking_alive():
    """Slow motion with a keyframe on every frame makes most of them redundant: culled ones stay
    listed, tracking goes on."""
    ds = build_dataset("synthetic", None, n_frames=400, width=320, height=240)
    fe = Frontend(FrontendConfig(kf_max_frames=1), ds.camera)
    src = SensorDepth(DepthConfig())
    frames = [ds[i] for i in range(40)]
    res = [fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f)) for f in frames]
    assert all(r.state in ("INIT", "OK") for r in res)
    assert len(fe.keyframes) == 40
    culled = [kf for kf in fe.keyframes if kf.culled]
    assert fe.mapper.n_culled_keyframes == len(culled) >= 3
    assert all(kf.id not in fe.mapper.covis for kf in culled)
    assert all(not (kf.point_ids >= 0).any() for kf in culled)
    # Culled keyframes follow their parents: their poses stay on the trajectory.
    est = np.array([kf.T_world_cam for kf in fe.keyframes])
    assert ate(est, ds.gt_poses[:40], align="se3")["rmse"] < 0.01


def test_local_ba_lowers_the_error_with_noisy_depth():
    """Depth noise std 0.004 z^2: the final trajectory with BA beats the one without (bench mapping: ~2x on 150 frames)."""
    off = track_synthetic(80, 0.004, 0.0, ba=False)
    on = track_synthetic(80, 0.004, 0.0, ba=True)
    assert on["tracked"] == off["tracked"] == 80
    assert on["ate_se3"] < 0.8 * off["ate_se3"], (on["ate_se3"], off["ate_se3"])


def test_network_depth_has_its_own_range():
    """net_depth_max_m lets network depth count out to its range; sensor depth keeps the virtual-baseline rule."""
    ds = build_dataset("synthetic", None, n_frames=10, width=320, height=240)
    cfg = FrontendConfig.model_validate({"mapping": {"net_depth_max_m": 40.0}})
    net = Frontend(cfg, ds.camera, depth_kind="net")
    sensor = Frontend(cfg, ds.camera, depth_kind="sensor")
    default = Frontend(FrontendConfig(), ds.camera, depth_kind="net")
    b = cfg.virtual_baseline_m
    assert net.mapper.depth_max_m == 40.0 and net._close_depth_m == 40.0
    assert sensor.mapper.depth_max_m == pytest.approx(cfg.mapping.ba.depth_max_baselines * b)
    assert default.mapper.depth_max_m == pytest.approx(cfg.mapping.ba.depth_max_baselines * b)
    # Pose refinement's depth range: 10 baselines for a network (and stereo), 40 for a depth sensor
    # (ORB-SLAM2's RGB-D rule), unless set.
    assert default._close_depth_m == pytest.approx(10.0 * b)
    assert sensor._close_depth_m == pytest.approx(40.0 * b)
    fixed = FrontendConfig.model_validate({"depth_residual_max_baselines": 20.0})
    assert Frontend(fixed, ds.camera, depth_kind="sensor")._close_depth_m == pytest.approx(20.0 * b)


def test_ba_window_is_wide_without_depth():
    """Unset, the BA window is 5 keyframes with any depth and WIDE_WINDOW_KEYFRAMES in monocular mode
    (only the window's overlap carries the scale there); a set value holds for every depth kind."""
    from slam.bundle_adjustment import WIDE_WINDOW_KEYFRAMES

    ds = build_dataset("synthetic", None, n_frames=10, width=320, height=240)
    windows = {k: Frontend(FrontendConfig(), ds.camera, depth_kind=k).mapper.ba_window for k in ("sensor", "stereo", "net", "none")}
    assert windows == {"sensor": 5, "stereo": 5, "net": 5, "none": WIDE_WINDOW_KEYFRAMES}
    assert WIDE_WINDOW_KEYFRAMES > 5
    set_cfg = FrontendConfig.model_validate({"mapping": {"ba": {"window_keyframes": 12}}})
    assert {Frontend(set_cfg, ds.camera, depth_kind=k).mapper.ba_window for k in ("sensor", "none")} == {12}


def test_live_ids_is_the_sorted_unique_live_set():
    """``MapPoints.live_ids``: what np.unique of the tables gives, less -1s, dead and excluded points."""
    from slam.map import MapPoints

    mp = MapPoints()
    mp.add(np.zeros((10, 3)), np.zeros((10, 32), np.uint8), np.zeros(10), 0, np.zeros((10, 3), np.uint8))
    mp.alive[[3, 7]] = False
    a, b = np.array([5, -1, 3, 9, 5]), np.array([-1, 0, 7, 2, 9])
    assert mp.live_ids([a, b]).tolist() == [0, 2, 5, 9]
    assert mp.live_ids([a, b], exclude=np.array([9, -1, 0])).tolist() == [2, 5]
    assert mp.live_ids([]).tolist() == []
