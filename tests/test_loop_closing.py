"""Loop closing and the back end on the synthetic room loop with learned-like depth.

The depth is the scene's exact depth with noise (std 0.01 z^2) and a scale that drifts slowly
from 1.0 to 1.3 over the loop, the way a monocular depth network drifts; the back end runs in
Sim(3) mode. The camera goes once round the loop and 12 frames into a second lap. The place
encoder is the default of ``semslam run`` (``loops.encoder: auto``): the ORB bag of words with the
committed vocabulary (weights/orb_vocab_k10_L4.npz, trained on other images), so these tests need
no downloaded weights. GeM and MetricNet close the shorter lap below when their weights are found.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.bench import DriftingDepth
from slam.backend import Backend, BackendConfig
from slam.datasets import build_dataset
from slam.features import FeatureConfig, OrbExtractor, extract_features
from slam.frontend import Keyframe
from slam.loop_closing import (
    LOOP_RECORD_FIELDS, REJECT_REASONS, GlobalDescriptorIndex, LoopCloser, LoopClosingConfig, PlaceEncoder,
    loop_summary,
)
from slam.metrics import align, ate
from slam.paths import shared_dir
from slam.pose_graph import PoseGraphConfig
from slam.system import SlamConfig, SlamSystem
from slam.types import Frame

N_LOOP = 120
N_EXTRA = 12
SCALE_DRIFT = 0.3
GEM_WEIGHTS = shared_dir() / "weights" / "imagenet_mobilenet_v2" / "mobilenet_v2_imagenet_features.pth"


def room_distance(p: np.ndarray) -> np.ndarray:
    """Distance (N,) of world points (N, 3) to the nearest wall, floor or ceiling of the synthetic room."""
    lo, hi = np.array([-3.0, -2.5, 0.0]), np.array([3.0, 2.5, 3.0])
    return np.min(np.concatenate([np.abs(p - lo), np.abs(p - hi)], axis=1), axis=1)


@pytest.fixture(scope="module")
def closed_run():
    """The synthetic loop through SlamSystem + Backend (sim3); snapshots of the first correction."""
    from app.config import load_config
    from app.pipeline import build_place_encoder

    ds = build_dataset("synthetic", None, n_frames=N_LOOP, trajectory="loop", depth_noise_m=0.01, width=320, height=240)
    system = SlamSystem(SlamConfig(), ds.camera, depth_source=DriftingDepth(N_LOOP, SCALE_DRIFT))
    encoder = build_place_encoder(load_config())  # the run's default proposer
    name = type(encoder).__name__
    records: list[dict] = []
    backend = Backend(BackendConfig(pose_graph=PoseGraphConfig(mode="sim3")), system.frontend, encoder, on_record=records.append)
    system.add_keyframe_listener(backend.on_keyframe)

    # Snapshot the map and keyframes around the first correction.
    fe = system.frontend
    snaps = []
    original = fe.apply_correction

    def recording_correction(poses, scales=None):
        before = {"xyz": fe.map.xyz.copy(), "ref": fe.map.ref_kf.copy(), "alive": fe.map.alive.copy(),
                  "T": {kf.id: kf.T_world_cam.copy() for kf in fe.keyframes}}
        original(poses, scales)
        snaps.append({"before": before, "xyz": fe.map.xyz.copy(), "poses": dict(poses), "scales": dict(scales or {})})

    fe.apply_correction = recording_correction
    gt, tracked = {}, {}
    frames = list(range(N_LOOP)) + list(range(1, N_EXTRA + 1))
    rgb_of_frame = {}
    for idx, i in enumerate(frames):
        f = ds[i]
        frame = Frame(idx, idx / ds.fps, f.rgb, f.depth_m, f.T_world_cam)
        gt[idx] = frame.T_world_cam
        result, _ = system.process(frame)
        tracked[idx] = result.T_world_cam
        backend.add_frame(result)
        if result.keyframe_id is not None:
            rgb_of_frame[idx] = (frame.rgb, frame.depth_m)
    fe.apply_correction = original
    return {"ds": ds, "system": system, "backend": backend, "records": records, "gt": gt, "tracked": tracked,
            "snaps": snaps, "encoder": name, "images": rgb_of_frame}


def test_the_loop_is_proposed_verified_and_closed(closed_run):
    r = closed_run
    kfs = r["system"].keyframes
    accepted = [row for row in r["records"] if row["status"] == "accepted"]
    assert accepted, f"no loop closed with the {r['encoder']} encoder: {loop_summary(r['records'])}"
    first = accepted[0]
    # The end of the first lap closes onto its start, with the depth drift as the Sim(3) scale.
    assert first["query_kf"] >= len(kfs) - 12 and first["match_kf"] <= 3
    assert first["n_inliers"] >= 40 and first["reproj_rmse_px"] <= 2.0
    assert first["scale"] == pytest.approx(1.0 + SCALE_DRIFT, abs=0.08)
    assert first["consistency"] >= 3
    assert set(first) == set(LOOP_RECORD_FIELDS)
    # After the correction the frontend works in the corrected scale.
    assert r["system"].frontend.depth_scale == pytest.approx(1.0 / (1.0 + SCALE_DRIFT), abs=0.06)
    s = r["backend"].summary()
    assert s["loops_accepted"] == len(accepted) and s["corrections"] == len(accepted)
    assert all(row["reason"] in REJECT_REASONS for row in r["records"] if row["status"] == "rejected")


def test_ate_is_lower_after_closing(closed_run):
    r = closed_run
    backend, gt = r["backend"], r["gt"]
    fi, T_tracked = backend.keyframe_poses(tracked=True)
    _, T_closed = backend.keyframe_poses()
    G = np.array([gt[i] for i in fi])
    for mode in ("se3", "sim3"):
        before, after = ate(T_tracked, G, mode)["rmse"], ate(T_closed, G, mode)["rmse"]
        print(f"\nsynthetic loop ({r['encoder']}), keyframe ATE {mode}: {before:.4f} -> {after:.4f} m")
        assert after < 0.6 * before
    # Every frame, corrected through its keyframe.
    idx, P = backend.trajectory()
    Gf = np.array([gt[i] for i in idx])
    Tf = np.array([r["tracked"][i] for i in idx])
    assert len(idx) == N_LOOP + N_EXTRA
    assert ate(P, Gf, "sim3")["rmse"] < 0.6 * ate(Tf, Gf, "sim3")["rmse"]


def test_map_points_move_with_their_keyframes(closed_run):
    snap = closed_run["snaps"][0]
    before, xyz_after, poses, scales = snap["before"], snap["xyz"], snap["poses"], snap["scales"]
    n = len(before["ref"])
    moved = 0
    for k, T_new in poses.items():
        sel = before["ref"] == k
        if not sel.any():
            continue
        D = T_new @ np.diag([scales.get(k, 1.0)] * 3 + [1.0]) @ np.linalg.inv(before["T"][k])
        expect = before["xyz"][sel] @ D[:3, :3].T + D[:3, 3]
        assert np.allclose(xyz_after[:n][sel], expect, atol=1e-9)
        moved += int(np.linalg.norm(expect - before["xyz"][sel], axis=1).max() > 0.01)
    assert moved >= len(poses) // 3
    # The points of the second half of the loop lie closer to the room's walls afterwards.
    gt = closed_run["gt"]
    kfs = closed_run["system"].keyframes
    ids = sorted(before["T"])
    G = np.array([gt[kfs[k].frame_index] for k in ids])
    sel = before["alive"] & (before["ref"] >= len(ids) // 2)
    dist = []
    for T, X in ((np.array([before["T"][k] for k in ids]), before["xyz"]), (np.array([poses[k] for k in ids]), xyz_after[:n])):
        _, _, A = align(T, G, "sim3")
        dist.append(np.median(room_distance(X[sel] @ A[:3, :3].T + A[:3, 3])))
    print(f"\nmap points of the second half: median distance to the room {dist[0]:.3f} -> {dist[1]:.3f} m")
    assert dist[1] < 0.75 * dist[0]


def keyframe_from_image(frontend, kf_id: int, frame_index: int, rgb: np.ndarray, depth_m: np.ndarray) -> Keyframe:
    feats = extract_features(frontend.extractor, rgb, depth_m, frontend.camera)
    return Keyframe(kf_id, frame_index, 0.0, np.eye(4), feats, np.full(len(feats), -1, np.int64))


def test_bad_proposals_are_rejected_with_reasons(closed_run, tmp_path):
    r = closed_run
    fe, lc = r["system"].frontend, r["backend"].loop_closer
    kfs = fe.keyframes
    first = next(row for row in r["records"] if row["status"] == "accepted")
    q, m = kfs[first["query_kf"]], kfs[first["match_kf"]]
    n0 = len(r["records"])
    depth = DriftingDepth(N_LOOP, SCALE_DRIFT)

    # Positive control: the accepted pair, re-proposed, verifies again.
    assert lc.propose(q, m, first["score"]) is not None
    # Another place: the far side of the loop.
    window = lc.cfg.exclude_recent_kfs
    far = min(kfs[: q.id - window + 1], key=lambda k: -np.linalg.norm(r["gt"][k.frame_index][:3, 3] - r["gt"][q.frame_index][:3, 3]))
    assert lc.propose(q, far, 0.5) is None
    # A flipped image: the query's own image mirrored (and its depth), against the true match.
    rgb, d = r["images"][q.frame_index]
    d_learned = depth.depth(Frame(q.frame_index, 0.0, rgb, d))
    flipped = keyframe_from_image(fe, 10_000, q.frame_index, np.ascontiguousarray(rgb[:, ::-1]), np.ascontiguousarray(d_learned[:, ::-1]))
    assert lc.propose(flipped, m, 0.9) is None
    # A too-recent keyframe.
    assert lc.propose(q, kfs[q.id - 2], 0.99) is None

    # The positive control is returned, not recorded (its fate is the graph's); the three are recorded.
    rejected = r["records"][n0:]
    assert [row["status"] for row in rejected] == ["rejected"] * 3
    far_row, flip_row, recent_row = rejected
    assert far_row["match_kf"] == far.id and far_row["reason"] in ("few_matches", "ransac_failed", "few_ransac_inliers", "few_inliers")
    assert flip_row["query_kf"] == 10_000 and flip_row["reason"] in ("few_matches", "ransac_failed", "few_ransac_inliers", "few_inliers", "reprojection_error")
    assert recent_row["reason"] == "too_recent"
    for row in rejected:
        print(f"\nrejected {row['query_kf']}-{row['match_kf']}: {row['reason']} ({row['detail']}), "
              f"{row['n_matches']} matches, {row['n_inliers']} inliers, {row['verify_ms']:.1f} ms")

    # The rows as the results folder writes them (loops.csv), reasons included.
    path = tmp_path / "loops.csv"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=LOOP_RECORD_FIELDS)
        w.writeheader()
        w.writerows(r["records"])
    back = list(csv.DictReader(path.open()))
    reasons = {row["reason"] for row in back}
    assert {"accepted", "too_recent"} <= reasons and len(back) == len(r["records"])


# ----------------------------------------------------------------- verification on exact pairs


@pytest.fixture(scope="module")
def view_pair():
    """Two views of the synthetic room 8 frames apart (exact depth), as keyframes, and their GT relative pose."""
    ds = build_dataset("synthetic", None, n_frames=N_LOOP, trajectory="loop", width=320, height=240)
    ex = OrbExtractor(FeatureConfig())
    a, b = ds[0], ds[6]

    def kf(i, f, scale=1.0):
        feats = extract_features(ex, f.rgb, f.depth_m * np.float32(scale), ds.camera)
        return Keyframe(i, f.index, 0.0, f.T_world_cam, feats, np.full(len(feats), -1, np.int64))

    T_b_a = np.linalg.inv(b.T_world_cam) @ a.T_world_cam
    return ds, kf, a, b, T_b_a


def rot_deg(R):
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("matcher", ["lsh", "bf"])
def test_pnp_verification_recovers_the_relative_pose(view_pair, matcher):
    ds, kf, a, b, T_b_a = view_pair
    lc = LoopCloser(LoopClosingConfig(matcher=matcher), ds.camera, mode="se3")
    v = lc.verify(kf(1, b), kf(0, a))
    assert v.ok, v.reason
    S = v.S_query_match
    assert rot_deg(S[:3, :3].T @ T_b_a[:3, :3]) < 0.5
    assert np.linalg.norm(S[:3, 3] - T_b_a[:3, 3]) < 0.02
    assert v.scale == pytest.approx(1.0, abs=1e-9) and v.n_inliers >= 100 and v.reproj_rmse_px < 1.5


def test_verification_geometry_runs_with_the_map_lock_released(view_pair, monkeypatch):
    """The back end's concurrent listener holds the map lock; ``verify`` reads the keypoints' 3D
    positions under it, then gives it up for matching and RANSAC, and holds it again after."""
    import slam.loop_closing as lcm
    from slam.concurrency import MapLock

    ds, kf, a, b, T_b_a = view_pair
    lock, seen = MapLock(), []
    real = lcm.match_descriptors
    monkeypatch.setattr(lcm, "match_descriptors", lambda *a, **k: (seen.append(lock._lock.locked()), real(*a, **k))[1])
    lc = LoopCloser(LoopClosingConfig(), ds.camera, mode="se3")
    lc.unlocked = lock.released
    with lock:
        v = lc.verify(kf(1, b), kf(0, a))
        assert lock._lock.locked()  # held again for the caller
    assert v.ok, v.reason
    assert seen == [False]


def test_sim3_verification_recovers_the_depth_scale(view_pair):
    ds, kf, a, b, T_b_a = view_pair
    lc = LoopCloser(LoopClosingConfig(), ds.camera, mode="sim3")
    v = lc.verify(kf(1, b, scale=1.25), kf(0, a))
    assert v.ok, v.reason
    # b's coordinates are 1.25 x metric, a's metric: S_b_a = [1.25 R, 1.25 t].
    assert v.scale == pytest.approx(1.25, abs=0.02)
    S = v.S_query_match
    assert rot_deg(S[:3, :3] / v.scale @ T_b_a[:3, :3].T) < 0.5
    assert np.linalg.norm(S[:3, 3] - 1.25 * T_b_a[:3, 3]) < 0.03


@pytest.mark.parametrize("backend", ["kiss_icp", "open3d"])
def test_icp_refinement_keeps_a_good_pose(view_pair, backend):
    ds, kf, a, b, T_b_a = view_pair
    cfg = LoopClosingConfig(icp_refine=True, icp_backend=backend)
    lc = LoopCloser(cfg, ds.camera, mode="se3")
    qa, qb = kf(0, a), kf(1, b)
    lc.process(qa, a.rgb, [qa], a.depth_m)
    lc.process(qb, b.rgb, [qa, qb], b.depth_m)
    v = lc.verify(qb, qa)
    assert v.ok, v.reason
    assert v.icp_fitness > 0.6 and v.icp_correction_m < 0.03
    assert np.linalg.norm(v.S_query_match[:3, 3] - T_b_a[:3, 3]) < 0.03
    # A grossly wrong hypothesis is caught by ICP: shift the match cloud by 1 m.
    lc._clouds[qa.id] = lc._clouds[qa.id] + np.float32([1.0, 0.0, 0.0])
    v = lc.verify(qb, qa)
    assert not v.ok and v.reason in ("icp_low_fitness", "icp_disagrees")


# ----------------------------------------------------------------- pieces


def test_global_descriptor_index_scores_all_in_one_product():
    rng = np.random.default_rng(0)
    idx = GlobalDescriptorIndex()
    ids, scores = idx.query(rng.normal(size=8))
    assert len(ids) == 0 and len(scores) == 0
    D = rng.normal(size=(100, 8))
    for k, d in enumerate(D):
        idx.add(1000 + k, d)
    ids, scores = idx.query(D[37] * 3.0)
    assert ids[int(np.argmax(scores))] == 1037 and scores.max() == pytest.approx(1.0, abs=1e-6)
    unit = D / np.linalg.norm(D, axis=1, keepdims=True)
    assert np.allclose(scores, unit @ unit[37], atol=1e-6)
    with pytest.raises(ValueError):
        idx.add(5, np.ones(3))


def test_encoders_satisfy_the_protocol(oracle_place_encoder):
    assert isinstance(oracle_place_encoder(), PlaceEncoder)
    if GEM_WEIGHTS.is_file():
        from nets.place_gem import GemPlaceEncoder

        enc = GemPlaceEncoder(GEM_WEIGHTS, input_size=(64, 80))
        assert isinstance(enc, PlaceEncoder)
        rng = np.random.default_rng(1)
        img = rng.integers(0, 256, (60, 90, 3), dtype=np.uint8)
        d = enc.encode(img)
        assert d.shape == (1280,) and d.dtype == np.float32 and np.linalg.norm(d) == pytest.approx(1.0, abs=1e-5)
        enc.add(3, d)
        enc.add(4, enc.encode(img[::-1].copy()))
        ids, scores = enc.query(d)
        assert list(ids) == [3, 4] and scores[0] == pytest.approx(1.0, abs=1e-5) and scores[1] < scores[0]


def test_consistency_needs_consecutive_detections():
    lc = LoopCloser(LoopClosingConfig(min_consistent=3, consistency_radius_kfs=2), build_dataset("synthetic", None, n_frames=2).camera)
    assert lc._update_consistency(np.array([10])) == [1]
    assert lc._update_consistency(np.array([12, 40])) == [2, 1]
    assert lc._update_consistency(np.array([11, 41])) == [3, 2]
    assert lc._update_consistency(np.array([])) == []
    assert lc._update_consistency(np.array([11])) == [1]


def test_loop_summary_counts_by_reason():
    rows = [{"status": "accepted", "reason": "accepted"}, {"status": "rejected", "reason": "too_recent"},
            {"status": "rejected", "reason": "too_recent"}, {"status": "rejected", "reason": "few_inliers"}]
    s = loop_summary(rows)
    assert s == {"loops_proposed": 4, "loops_accepted": 1, "loops_rejected": 3,
                 "rejected_by_reason": {"too_recent": 2, "few_inliers": 1}}


def test_slam_back_end_imports_no_heavy_libraries():
    code = ("import sys, slam.system, slam.backend, slam.loop_closing, slam.registration, slam.pose_graph; "
            "bad = [m for m in ('torch', 'rerun', 'open3d', 'kiss_icp') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stdout + res.stderr


def _closes_the_drifting_loop(encoder, name: str, n_loop: int = 60) -> list[dict]:
    """Run the synthetic lap (``n_loop`` frames, 320x240, drifting depth) and N_EXTRA frames past its
    start with ``encoder`` proposing loops; assert the first accepted loop joins the lap's end to its
    start, recovers the depth drift as Sim(3) scale and lowers the keyframe ATE. Returns the records."""
    ds = build_dataset("synthetic", None, n_frames=n_loop, trajectory="loop", depth_noise_m=0.01, width=320, height=240)
    system = SlamSystem(SlamConfig(), ds.camera, depth_source=DriftingDepth(n_loop, SCALE_DRIFT))
    records: list[dict] = []
    cfg = BackendConfig(pose_graph=PoseGraphConfig(mode="sim3"))
    assert cfg.loop_closing.min_score is None, "the encoder's floor applies"
    backend = Backend(cfg, system.frontend, encoder, on_record=records.append)
    system.add_keyframe_listener(backend.on_keyframe)
    gt = {}
    for idx, i in enumerate(list(range(n_loop)) + list(range(1, N_EXTRA + 1))):
        f = ds[i]
        frame = Frame(idx, idx / ds.fps, f.rgb, f.depth_m, f.T_world_cam)
        gt[idx] = frame.T_world_cam
        result, _ = system.process(frame)
        backend.add_frame(result)
    n_kf = len(system.keyframes)
    accepted = [row for row in records if row["status"] == "accepted"]
    assert accepted, f"{name} closed no loop: {loop_summary(records)}"
    first = accepted[0]
    print(f"\n{name} loop: kf {first['query_kf']} -> kf {first['match_kf']} of {n_kf}, score {first['score']:.3f}, "
          f"{first['n_inliers']} inliers, scale {first['scale']:.3f}; {loop_summary(records)}")
    assert first["query_kf"] >= n_kf - 12 and first["match_kf"] <= 4
    assert first["n_inliers"] >= 40 and first["scale"] == pytest.approx(1.0 + SCALE_DRIFT, abs=0.1)
    fi, T_tracked = backend.keyframe_poses(tracked=True)
    _, T_closed = backend.keyframe_poses()
    G = np.array([gt[i] for i in fi])
    before, after = ate(T_tracked, G, "sim3")["rmse"], ate(T_closed, G, "sim3")["rmse"]
    print(f"keyframe ATE sim3: {before:.4f} -> {after:.4f} m")
    assert after < 0.6 * before
    return records


def test_metricnet_encoder_closes_the_synthetic_loop():
    """MetricNet as the place encoder proposes the loop (end of the lap -> its start) that the back end verifies and closes."""
    if not GEM_WEIGHTS.is_file():
        pytest.skip(f"ImageNet MobileNetV2 weights not found at {GEM_WEIGHTS}")
    import torch

    from nets.place_db import MetricNetEncoderConfig, build_metricnet_encoder

    torch.set_num_threads(1)
    encoder = build_metricnet_encoder(MetricNetEncoderConfig(backbone="mobilenet_v2", input_hw=(240, 320)))
    # MetricNet's own score floor (0.08): on this room true loops score 0.10-0.42, other old keyframes
    # 0.01-0.03; with a floor of 0 every one of those reaches geometric verification (61 rejections
    # in a 132-frame run), with 0.08 none does.
    assert encoder.min_score == pytest.approx(0.08)
    records = _closes_the_drifting_loop(encoder, "MetricNet")
    # The threshold keeps wrong places out of verification.
    assert not [row for row in records if row["reason"] in ("few_ransac_inliers", "ransac_failed", "few_matches")]


def test_orb_bow_encoder_closes_the_synthetic_loop():
    """The classical peer inside SLAM: an ORB bag of words, its vocabulary learnt on another room
    (other textures: seed 7), proposes the loop that the back end verifies and closes."""
    from slam.bow import OrbBowPlaceEncoder, train_vocabulary

    other = build_dataset("synthetic", None, n_frames=24, trajectory="loop", seed=7, width=320, height=240)
    voc = train_vocabulary([other[i].rgb for i in range(len(other))], k=8, levels=3)
    _closes_the_drifting_loop(OrbBowPlaceEncoder(voc), "ORB BoW")
