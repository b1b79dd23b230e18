"""The frontend on the synthetic room: exact depth, noisy depth, pure rotation, loss and recovery."""

import numpy as np
import pytest

from slam.datasets import build_dataset
from slam.depth import DepthConfig, SensorDepth
from slam.frontend import Frontend, FrontendConfig
from slam.geometry import inv_se3, rotation_angle_deg
from slam.metrics import ate


def _track(ds, cfg=None, depth_cfg=None):
    src = SensorDepth(depth_cfg or DepthConfig())
    fe = Frontend(cfg or FrontendConfig(), ds.camera)
    results = [fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f)) for f in ds]
    return fe, results


@pytest.fixture(scope="module")
def loop_run():
    ds = build_dataset("synthetic", None, n_frames=150, width=320, height=240)
    return ds, *_track(ds)


def test_exact_depth_loop_ate_below_2cm(loop_run):
    ds, fe, res = loop_run
    assert all(r.state in ("INIT", "OK") for r in res), {r.state for r in res}
    est = np.array([r.T_world_cam for r in res])
    assert ate(est, ds.gt_poses, align="se3")["rmse"] < 0.02
    assert 5 <= len(fe.keyframes) < 150
    assert fe.map.n_alive > 500


def test_first_frame_is_origin_and_bootstrap_without_motion_model(loop_run):
    ds, _, res = loop_run
    np.testing.assert_allclose(res[0].T_world_cam, np.eye(4))
    # Frame 1 has no motion model yet (an 18 px shift from frame 0): descriptor matching must find it.
    T_gt = inv_se3(ds.gt_poses[0]) @ ds.gt_poses[1]
    assert np.linalg.norm(res[1].T_world_cam[:3, 3] - T_gt[:3, 3]) < 0.008
    T_gt = inv_se3(ds.gt_poses[0]) @ ds.gt_poses[75]
    assert np.linalg.norm(res[75].T_world_cam[:3, 3] - T_gt[:3, 3]) < 0.06
    assert rotation_angle_deg(res[75].T_world_cam[:3, :3].T @ T_gt[:3, :3]) < 1.5


def test_noisy_depth_loop_ate_bound():
    # Depth noise std = 0.004 * z^2 (3.6 cm at 3 m), like a Kinect-class sensor.
    ds = build_dataset("synthetic", None, n_frames=150, width=320, height=240, depth_noise_m=0.004)
    _, res = _track(ds)
    assert sum(r.state == "LOST" for r in res) == 0
    est = np.array([r.T_world_cam for r in res])
    assert ate(est, ds.gt_poses, align="se3")["rmse"] < 0.05


def test_pure_rotation_keeps_tracking():
    ds = build_dataset("synthetic", None, n_frames=120, width=320, height=240, trajectory="rotation")
    _, res = _track(ds)
    assert all(r.state in ("INIT", "OK") for r in res)
    est = np.array([r.T_world_cam for r in res])
    # No translation should appear, and the rotation must follow GT.
    assert np.max(np.linalg.norm(est[:, :3, 3], axis=1)) < 0.03
    for i in (30, 60, 119):
        R_gt = ds.gt_poses[0][:3, :3].T @ ds.gt_poses[i][:3, :3]
        assert rotation_angle_deg(est[i][:3, :3].T @ R_gt) < 1.0


def test_tracking_loss_is_reported_and_recovered():
    ds = build_dataset("synthetic", None, n_frames=40, width=320, height=240)
    src = SensorDepth(DepthConfig())
    fe = Frontend(FrontendConfig(), ds.camera)
    states = []
    for f in ds:
        rgb = f.rgb
        if 20 <= f.index < 23:
            rgb = np.zeros_like(rgb)  # a blacked-out camera: nothing to track
        states.append(fe.track(f.index, f.timestamp_s, rgb, src.depth(f)).state)
    assert states[20:23] == ["LOST"] * 3
    assert states[23] in ("OK", "RELOCALIZED")
    assert all(s in ("OK", "INIT") for s in states[25:])


def test_apply_correction_moves_keyframes_points_and_tracking(loop_run):
    ds = build_dataset("synthetic", None, n_frames=30, width=320, height=240)
    fe, _ = _track(ds)
    D = np.eye(4)
    D[:3, 3] = [0.5, 0.0, 0.0]
    kf = fe.keyframes[-1]
    sel = fe.map.ref_kf == kf.id
    before = fe.map.xyz[sel].copy()
    T_last = fe._T_last.copy()
    fe.apply_correction({kf.id: D @ kf.T_world_cam})
    np.testing.assert_allclose(fe.map.xyz[sel], before + [0.5, 0, 0])
    np.testing.assert_allclose(fe._T_last[:3, 3], T_last[:3, 3] + [0.5, 0, 0])


def test_keypoint_trees_reuse_rebuild_and_evict():
    """A keypoint set's tree is built once and finds what a fresh ``cKDTree`` finds; another object
    under the same key gets its own tree; the oldest key goes past ``size``."""
    from scipy.spatial import cKDTree

    from slam.features import Features, KeypointTrees

    rng = np.random.default_rng(0)

    def feats(n):
        uv = rng.uniform(0, 300, (n, 2))
        return Features(uv, uv.astype(np.float32), np.zeros(n, np.int32), np.zeros((n, 32), np.uint8),
                        np.zeros(n, np.float32), np.full((n, 3), np.nan))

    trees = KeypointTrees(2)
    a, b, c = feats(50), feats(60), feats(70)
    ta = trees.get(1, a)
    assert trees.get(1, a) is ta and ta.n == 50
    q = cKDTree(rng.uniform(0, 300, (40, 2)))
    got, fresh = (q.sparse_distance_matrix(t, 30.0, output_type="ndarray") for t in (ta, cKDTree(a.uv)))
    assert len(got) > 0 and np.array_equal(got, fresh)
    assert trees.get(1, b).n == 60  # same key, another keypoint set
    trees.get(2, a), trees.get(3, c)  # key 1 is now the oldest of three: evicted
    assert trees.get(2, a) is not ta and trees.get(3, c).n == 70 and len(trees._trees) == 2
    assert 1 not in trees._trees


def test_features_detected_ahead_on_a_thread_track_the_same(loop_run):
    """``Frontend.detect`` run ahead (the concurrent run's prefetch thread) gives the poses that
    tracking the frames inline gives, to the bit, also after a Sim(3) correction set a depth scale
    (the prefetched depths are the source's own; ``track`` rescales them)."""
    from concurrent.futures import ThreadPoolExecutor

    ds, _, _ = loop_run
    src = SensorDepth(DepthConfig())
    frames = [ds[i] for i in range(30)]
    runs = []
    for ahead in (False, True):
        fe = Frontend(FrontendConfig(), ds.camera)
        with ThreadPoolExecutor(1) as pool:
            det = [pool.submit(fe.detect, f.index, f.rgb, src.depth(f)) if ahead else None for f in frames]
            poses = []
            for i, f in enumerate(frames):
                if i == 15:
                    fe.depth_scale = 1.01
                r = fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f), detected=det[i] and det[i].result())
                poses.append(r.T_world_cam)
        runs.append(np.array(poses))
    assert np.array_equal(runs[0], runs[1])
    # The scale took effect: the frames after it moved (against a run that never sets one).
    fe = Frontend(FrontendConfig(), ds.camera)
    plain = np.array([fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f)).T_world_cam for f in frames])
    assert np.array_equal(plain[:15], runs[0][:15]) and not np.allclose(plain[20:], runs[0][20:], atol=1e-6)
