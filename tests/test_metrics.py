"""Tests of slam.metrics: file round trips, Umeyama, agreement with evo, KITTI devkit drift."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam import metrics
from slam.errors import EvaluationError
from slam.paths import shared_dir

REPO = Path(__file__).resolve().parents[1]
DATA = shared_dir() / "data"
TUM = DATA / "tum_rgbd_groundtruth_only_evo"
KITTI_GT = DATA / "kitti_odometry_gt" / "poses"
STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max")

# (ground-truth folder, estimate file) of the real TUM data shipped with evo's tests.
TUM_CASES = [
    ("rgbd_dataset_freiburg1_xyz", "freiburg1_xyz-rgbdslam"),
    ("rgbd_dataset_freiburg1_xyz", "freiburg1_xyz-ORB_kf_mono"),
    ("rgbd_dataset_freiburg2_desk", "fr2_desk_ORB"),
    ("rgbd_dataset_freiburg2_desk", "fr2_desk_ORB_kf_mono"),
]

needs_tum = pytest.mark.skipif(
    not TUM.is_dir(), reason=f"real TUM trajectories not found at {TUM} (../shared/data)"
)
needs_kitti = pytest.mark.skipif(
    not (KITTI_GT / "07.txt").is_file(), reason=f"KITTI GT poses not found at {KITTI_GT}"
)


def _se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _synthetic_gt(n: int, rng: np.random.Generator, dt_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A smooth curvy trajectory with turning orientation: timestamps (n,), poses (n, 4, 4)."""
    s = np.linspace(0.0, 4.0 * np.pi, n)
    positions = np.stack([3.0 * np.cos(s) + 0.2 * s, 2.0 * np.sin(1.3 * s), 0.3 * np.sin(0.7 * s)], 1)
    rotvecs = np.stack([0.2 * np.sin(s), 0.3 * np.cos(0.5 * s), s], 1) + 0.01 * rng.standard_normal((n, 3))
    R = Rotation.from_rotvec(rotvecs).as_matrix()
    poses = np.array([_se3(R[i], positions[i]) for i in range(n)])
    return 1000.0 + dt_s * np.arange(n), poses


def _noisy_estimate(poses_ref: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """The reference in another world frame and scale, with position and rotation noise."""
    T_est_ref = _se3(Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), np.array([5.0, -1.0, 2.0]))
    est = np.empty_like(poses_ref)
    for i, T in enumerate(poses_ref):
        noise_R = Rotation.from_rotvec(0.02 * rng.standard_normal(3)).as_matrix()
        est[i] = _se3(
            T_est_ref[:3, :3] @ T[:3, :3] @ noise_R,
            scale * (T_est_ref[:3, :3] @ T[:3, 3]) + T_est_ref[:3, 3] + 0.05 * rng.standard_normal(3),
        )
    return est


def _evo_traj(t: np.ndarray, poses: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(poses), timestamps=t.copy())


def _evo_ape(traj_ref, traj_est, correct_scale: bool) -> dict:
    from evo.core import metrics as evo_metrics

    traj_est = copy.deepcopy(traj_est)
    traj_est.align(traj_ref, correct_scale=correct_scale)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    return ape.get_all_statistics()


def _evo_rpe(traj_ref, traj_est, relation: str, delta=1, unit: str = "frames", **kwargs) -> dict:
    from evo.core import metrics as evo_metrics

    pose_relation = {
        "trans": evo_metrics.PoseRelation.translation_part,
        "rot": evo_metrics.PoseRelation.rotation_angle_deg,
    }[relation]
    delta_unit = {"frames": evo_metrics.Unit.frames, "m": evo_metrics.Unit.meters}[unit]
    rpe = evo_metrics.RPE(pose_relation, delta, delta_unit, **kwargs)
    rpe.process_data((traj_ref, traj_est))
    return rpe.get_all_statistics()


def _assert_stats_close(ours: dict, theirs: dict, atol: float = 1e-6) -> None:
    for key in STAT_KEYS:
        assert ours[key] == pytest.approx(theirs[key], abs=atol), key


def test_tum_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t, poses = _synthetic_gt(50, rng)
    path = tmp_path / "traj.txt"
    metrics.write_tum(path, t, poses)
    t_back, poses_back = metrics.read_tum(path)
    np.testing.assert_allclose(t_back, t, atol=1e-9)
    np.testing.assert_allclose(poses_back, poses, atol=1e-8)
    assert path.read_text().startswith("#")


def test_kitti_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    _, poses = _synthetic_gt(40, rng)
    path = tmp_path / "poses.txt"
    metrics.write_kitti(path, poses)
    assert all(len(line.split()) == 12 for line in path.read_text().splitlines())
    np.testing.assert_allclose(metrics.read_kitti(path), poses, atol=1e-9)


@pytest.mark.parametrize(
    "reader, good, bad",
    [
        (metrics.read_tum, "1.0 0 0 0 0 0 0 1", "2.0 0 0 0 0 0 1"),
        (metrics.read_tum, "1.0 0 0 0 0 0 0 1", "2.0 0 0 0 0 0 x 1"),
        (metrics.read_tum, "1.0 0 0 0 0 0 0 1", "2.0 0 0 0 0 0 0 0"),
        (metrics.read_kitti, "1 0 0 0 0 1 0 0 0 0 1 0", "1 0 0 0 0 1 0 0 0 0 1"),
        (metrics.read_kitti, "1 0 0 0 0 1 0 0 0 0 1 0", "1 0 0 0 0 1 0 0 0 0 1 nan"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path: Path, reader, good: str, bad: str) -> None:
    path = tmp_path / "broken_traj.txt"
    path.write_text(f"# header\n{good}\n{bad}\n{good}\n")
    with pytest.raises(EvaluationError, match=r"broken_traj\.txt:3"):
        reader(path)


def test_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match="nothere.txt"):
        metrics.read_tum(tmp_path / "nothere.txt")


def test_trajectory_writer_appends_and_rewrites(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    t, poses = _synthetic_gt(6, rng)
    path_tum, path_kitti = tmp_path / "traj_tum.txt", tmp_path / "traj_kitti.txt"
    writer = metrics.TrajectoryWriter(path_tum, path_kitti)
    for i in range(3):
        writer.append(t[i], poses[i])
    # Readable while the writer is still open: each line is flushed.
    t_back, poses_back = metrics.read_tum(path_tum)
    np.testing.assert_allclose(t_back, t[:3], atol=1e-9)
    np.testing.assert_allclose(metrics.read_kitti(path_kitti), poses[:3], atol=1e-9)

    moved = poses.copy()
    moved[:, :3, 3] += 1.0
    writer.rewrite(t[:4], moved[:4])
    writer.append(t[4], moved[4])
    writer.close()
    t_back, poses_back = metrics.read_tum(path_tum)
    np.testing.assert_allclose(t_back, t[:5], atol=1e-9)
    np.testing.assert_allclose(poses_back, moved[:5], atol=1e-8)
    np.testing.assert_allclose(metrics.read_kitti(path_kitti), moved[:5], atol=1e-9)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj_kitti.txt", "traj_tum.txt"]


def test_umeyama_recovers_known_sim3() -> None:
    rng = np.random.default_rng(3)
    src = rng.uniform(-5, 5, (100, 3))
    R = Rotation.from_rotvec([0.4, -1.2, 2.0]).as_matrix()
    t = np.array([1.5, -3.0, 0.25])
    s = 2.7
    dst = s * src @ R.T + t
    R_est, t_est, s_est = metrics.umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t_est, t, atol=1e-9)
    assert s_est == pytest.approx(s, abs=1e-9)

    R_est, t_est, s_est = metrics.umeyama_alignment(src, src @ R.T + t, with_scale=False)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t_est, t, atol=1e-9)
    assert s_est == 1.0


def test_umeyama_rejects_degenerate_points_like_evo() -> None:
    # evo's test is an absolute one (singular values <= eps): an exactly axis-aligned line and a
    # single repeated point are rejected; a general straight line passes (its ATE is well defined).
    for points in (np.outer(np.arange(10.0), [1.0, 0.0, 0.0]), np.ones((10, 3))):
        with pytest.raises(EvaluationError, match="degenerate"):
            metrics.umeyama_alignment(points, points + 1.0, with_scale=True)


def test_align_sim3_maps_estimate_onto_reference() -> None:
    rng = np.random.default_rng(4)
    _, ref = _synthetic_gt(60, rng)
    T_est_ref = _se3(Rotation.from_rotvec([0.1, 0.5, -0.3]).as_matrix(), np.array([2.0, 0.0, -1.0]))
    est = np.array([T_est_ref @ T for T in ref])
    est[:, :3, 3] *= 0.5
    aligned, s, T = metrics.align(est, ref, "sim3")
    np.testing.assert_allclose(aligned, ref, atol=1e-9)
    assert s == pytest.approx(2.0, abs=1e-9)
    np.testing.assert_allclose(T[:3, :3] @ est[7, :3, 3] + T[:3, 3], ref[7, :3, 3], atol=1e-9)
    assert metrics.ate(est, ref, align="sim3")["rmse"] < 1e-9
    assert metrics.ate(est, ref, align="se3")["rmse"] > 0.1


def test_associate_matches_evo_on_jittered_and_unsorted_stamps() -> None:
    from evo.core import sync

    rng = np.random.default_rng(5)
    t_ref = np.sort(rng.uniform(0, 10, 700))
    t_ref[100] = t_ref[99]  # a repeated stamp, as in the real fr2/desk ground truth
    t_est = np.sort(rng.uniform(-0.5, 10.5, 300))
    cases = [(t_est, t_ref), (t_ref, t_est), (rng.permutation(t_est), t_ref), (t_est, rng.permutation(t_ref))]
    for stamps_est, stamps_ref in cases:
        idx_est, idx_ref = metrics.associate(stamps_est, stamps_ref, max_dt_s=0.01)
        poses_est = np.tile(np.eye(4), (len(stamps_est), 1, 1))
        poses_ref = np.tile(np.eye(4), (len(stamps_ref), 1, 1))
        poses_est[:, 0, 3] = np.arange(len(stamps_est))
        poses_ref[:, 0, 3] = np.arange(len(stamps_ref))
        evo_ref, evo_est = sync.associate_trajectories(
            _evo_traj(stamps_ref, poses_ref), _evo_traj(stamps_est, poses_est), max_diff=0.01
        )
        assert len(idx_est) > 20
        np.testing.assert_array_equal(evo_est.positions_xyz[:, 0], idx_est)
        np.testing.assert_array_equal(evo_ref.positions_xyz[:, 0], idx_ref)
        assert np.all(np.abs(stamps_est[idx_est] - stamps_ref[idx_ref]) <= 0.01)


def test_associate_without_overlap_raises() -> None:
    with pytest.raises(EvaluationError, match="no matching timestamps"):
        metrics.associate(np.arange(10.0), np.arange(10.0) + 100.0)


def test_ate_rpe_agree_with_evo_on_synthetic_data() -> None:
    from evo.core import sync

    rng = np.random.default_rng(6)
    t_ref, ref = _synthetic_gt(400, rng, dt_s=0.01)
    t_est = t_ref[::3] + rng.uniform(-0.004, 0.004, len(t_ref[::3]))
    est = _noisy_estimate(ref[::3], rng, scale=0.6)
    idx_est, idx_ref = metrics.associate(t_est, t_ref)
    evo_ref, evo_est = sync.associate_trajectories(_evo_traj(t_ref, ref), _evo_traj(t_est, est))
    assert len(idx_est) == len(t_est)

    for mode, correct_scale in (("se3", False), ("sim3", True)):
        ours = metrics.ate(est[idx_est], ref[idx_ref], align=mode)
        _assert_stats_close(ours, _evo_ape(evo_ref, evo_est, correct_scale))
    assert metrics.ate(est[idx_est], ref[idx_ref], align="sim3")["scale"] == pytest.approx(1 / 0.6, rel=0.02)

    for delta, unit, kwargs in ((1, "frames", {}), (4, "frames", {"all_pairs": True}),
                                (1.0, "m", {}), (1.0, "m", {"pairs_from_reference": True}),
                                (0.5, "m", {"all_pairs": True})):
        ours = metrics.rpe(est[idx_est], ref[idx_ref], delta, unit, **kwargs)
        for relation in ("trans", "rot"):
            _assert_stats_close(ours[relation], _evo_rpe(evo_ref, evo_est, relation, delta, unit, **kwargs))


@needs_tum
@pytest.mark.parametrize("gt_dir, estimate", TUM_CASES)
def test_ate_rpe_agree_with_evo_on_real_tum(gt_dir: str, estimate: str) -> None:
    from evo.core import sync
    from evo.tools import file_interface

    gt_path = TUM / gt_dir / "groundtruth.txt"
    est_path = TUM / "estimates" / f"{estimate}.txt"
    t_ref, ref = metrics.read_tum(gt_path)
    t_est, est = metrics.read_tum(est_path)
    idx_est, idx_ref = metrics.associate(t_est, t_ref)
    evo_ref, evo_est = sync.associate_trajectories(
        file_interface.read_tum_trajectory_file(gt_path), file_interface.read_tum_trajectory_file(est_path)
    )
    np.testing.assert_array_equal(t_ref[idx_ref], evo_ref.timestamps)
    np.testing.assert_array_equal(t_est[idx_est], evo_est.timestamps)

    result = metrics.evaluate(t_est, est, t_ref, ref)
    theirs_se3 = _evo_ape(evo_ref, evo_est, correct_scale=False)
    theirs_sim3 = _evo_ape(evo_ref, evo_est, correct_scale=True)
    theirs_trans = _evo_rpe(evo_ref, evo_est, "trans")
    theirs_rot = _evo_rpe(evo_ref, evo_est, "rot")
    print(
        f"\n{estimate}: n={result['n_matched']} "
        f"ATE SE3 ours {result['ate_se3']['rmse']:.9f} evo {theirs_se3['rmse']:.9f} | "
        f"ATE Sim3 ours {result['ate_sim3']['rmse']:.9f} evo {theirs_sim3['rmse']:.9f} "
        f"(s={result['ate_sim3']['scale']:.4f}) | "
        f"RPE t ours {result['rpe_trans']['rmse']:.9f} evo {theirs_trans['rmse']:.9f} | "
        f"RPE r ours {result['rpe_rot']['rmse']:.9f} evo {theirs_rot['rmse']:.9f} deg"
    )
    assert result["n_matched"] == evo_est.num_poses
    _assert_stats_close(result["ate_se3"], theirs_se3)
    _assert_stats_close(result["ate_sim3"], theirs_sim3)
    _assert_stats_close(result["rpe_trans"], theirs_trans)
    _assert_stats_close(result["rpe_rot"], theirs_rot)
    ours_m = metrics.rpe(est[idx_est], ref[idx_ref], 0.1, "m")
    _assert_stats_close(ours_m["trans"], _evo_rpe(evo_ref, evo_est, "trans", 0.1, "m"))
    json.dumps(result)  # plain Python values only


@needs_tum
def test_known_published_figure_fr1_xyz_rgbdslam() -> None:
    # evo_ape tum groundtruth.txt freiburg1_xyz-rgbdslam.txt -a prints rmse 0.013470.
    t_ref, ref = metrics.read_tum(TUM / "rgbd_dataset_freiburg1_xyz" / "groundtruth.txt")
    t_est, est = metrics.read_tum(TUM / "estimates" / "freiburg1_xyz-rgbdslam.txt")
    assert metrics.evaluate(t_est, est, t_ref, ref)["ate_se3"]["rmse"] == pytest.approx(0.013470, abs=1e-6)


@needs_tum
def test_evo_cli_agrees(tmp_path: Path) -> None:
    bin_dir = Path(sys.executable).parent
    if not (bin_dir / "evo_ape").exists():
        pytest.skip(f"evo command line tools not installed next to {sys.executable}")
    gt_path = TUM / "rgbd_dataset_freiburg1_xyz" / "groundtruth.txt"
    est_path = TUM / "estimates" / "freiburg1_xyz-ORB_kf_mono.txt"
    env = {**os.environ, "MPLBACKEND": "Agg", "HOME": str(tmp_path)}
    commands = {
        "ape_sim3": [bin_dir / "evo_ape", "tum", gt_path, est_path, "-as"],
        "rpe_rot": [bin_dir / "evo_rpe", "tum", gt_path, est_path, "-r", "angle_deg",
                    "--delta", "1", "--delta_unit", "f"],
    }
    t_ref, ref = metrics.read_tum(gt_path)
    t_est, est = metrics.read_tum(est_path)
    result = metrics.evaluate(t_est, est, t_ref, ref)
    ours = {"ape_sim3": result["ate_sim3"], "rpe_rot": result["rpe_rot"]}
    for name, command in commands.items():
        zip_path = tmp_path / f"{name}.zip"
        subprocess.run([*map(str, command), "--save_results", str(zip_path), "--no_warnings"],
                       check=True, env=env, cwd=tmp_path, capture_output=True, timeout=60)
        with zipfile.ZipFile(zip_path) as z:
            _assert_stats_close(ours[name], json.loads(z.read("stats.json")))


@needs_tum
@needs_kitti
def test_kitti_format_agrees_with_evo_on_real_kitti_00() -> None:
    from evo.tools import file_interface

    gt_path = KITTI_GT / "00.txt"
    est_path = TUM / "estimates" / "KITTI_00_ORB.txt"
    if not gt_path.is_file() or not est_path.is_file():
        pytest.skip("KITTI 00 ground truth or the ORB estimate is missing")
    ref, est = metrics.read_kitti(gt_path), metrics.read_kitti(est_path)
    evo_ref = file_interface.read_kitti_poses_file(gt_path)
    evo_est = file_interface.read_kitti_poses_file(est_path)
    np.testing.assert_array_equal(est, np.array(evo_est.poses_se3))
    _assert_stats_close(metrics.ate(est, ref, align="sim3"), _evo_ape(evo_ref, evo_est, True))
    ours = metrics.rpe(est, ref, 100.0, "m", pairs_from_reference=True)
    for relation in ("trans", "rot"):
        theirs = _evo_rpe(evo_ref, evo_est, relation, 100.0, "m", pairs_from_reference=True)
        _assert_stats_close(ours[relation], theirs)


def _devkit_reference(gt: np.ndarray, est: np.ndarray, lengths, step: int = 10) -> tuple[float, float, int]:
    """A line-by-line transcription of evaluate_odometry.cpp (calcSequenceErrors + saveStats)."""
    dist = [0.0]
    for k in range(1, len(gt)):
        dist.append(dist[k - 1] + float(np.linalg.norm(gt[k - 1][:3, 3] - gt[k][:3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), step):
        for length in lengths:
            last = next((k for k in range(first, len(dist)) if dist[k] > dist[first] + length), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            error = np.linalg.inv(delta_est) @ delta_gt
            d = 0.5 * (np.trace(error[:3, :3]) - 1.0)
            r_errs.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(error[:3, 3]) / length)
    return 100.0 * float(np.mean(t_errs)), float(np.degrees(np.mean(r_errs))) * 100.0, len(t_errs)


def _drifting_odometry(gt: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Chain GT increments with small noise and a yaw bias: a drifting odometry estimate."""
    est = [gt[0].copy()]
    for k in range(1, len(gt)):
        step = np.linalg.inv(gt[k - 1]) @ gt[k]
        noise = _se3(Rotation.from_rotvec([0.0, 2e-4, 0.0] + 2e-4 * rng.standard_normal(3)).as_matrix(),
                     0.01 * rng.standard_normal(3))
        est.append(est[-1] @ step @ noise)
    return np.array(est)


def test_kitti_drift_zero_for_perfect_estimate_and_scale_error_on_a_line() -> None:
    # A straight line of 1 m steps: a segment of length L ends at L + 1 m (devkit: dist > L).
    n = 1000
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 2, 3] = np.arange(n, dtype=float)
    perfect = metrics.kitti_drift(gt, gt)
    assert perfect["t_rel_percent"] == pytest.approx(0.0, abs=1e-9)
    assert perfect["r_rel_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)

    scaled = gt.copy()
    scaled[:, :3, 3] *= 1.01
    result = metrics.kitti_drift(scaled, gt)
    counts = [len(range(0, n - int(L) - 1, 10)) for L in metrics.KITTI_LENGTHS_M]
    expected = sum(c * (L + 1) / L for c, L in zip(counts, metrics.KITTI_LENGTHS_M)) / sum(counts)
    assert result["n_segments"] == sum(counts)
    assert result["t_rel_percent"] == pytest.approx(expected, rel=1e-9)
    assert result["r_rel_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)

    assert metrics.rpe_percent_over_distance(scaled, gt, 10.0)["mean"] == pytest.approx(1.0, rel=1e-9)


def test_kitti_drift_on_short_trajectory_is_none() -> None:
    gt = np.tile(np.eye(4), (50, 1, 1))
    gt[:, 0, 3] = np.arange(50) * 1.5  # 73.5 m
    result = metrics.kitti_drift(gt, gt)
    assert result == {"t_rel_percent": None, "r_rel_deg_per_100m": None, "n_segments": 0,
                      "lengths_m": list(metrics.KITTI_LENGTHS_M)}
    short = metrics.kitti_drift(gt, gt, lengths=metrics.SHORT_LENGTHS_M)
    assert short["n_segments"] > 0 and short["t_rel_percent"] == pytest.approx(0.0, abs=1e-9)


@needs_kitti
def test_kitti_drift_on_real_kitti_07_matches_devkit_transcription() -> None:
    gt = metrics.read_kitti(KITTI_GT / "07.txt")
    assert len(gt) == 1101
    assert 650.0 < metrics.path_length(gt) < 720.0

    perfect = metrics.kitti_drift(gt, gt)
    assert perfect["t_rel_percent"] == pytest.approx(0.0, abs=1e-9)
    assert perfect["n_segments"] > 200

    # A constant 1% scale error: each segment's error is 1% of its chord |p_j - p_i|, so t_rel is
    # 1% times the mean chord / length: well under 1% here, as 07 turns and closes a loop.
    scaled = gt.copy()
    scaled[:, :3, 3] *= 1.01
    result = metrics.kitti_drift(scaled, gt)
    t_ref, r_ref, n_ref = _devkit_reference(gt, scaled, metrics.KITTI_LENGTHS_M)
    assert result["n_segments"] == n_ref
    assert result["t_rel_percent"] == pytest.approx(t_ref, rel=1e-9)
    assert 0.3 < result["t_rel_percent"] < 1.0
    assert result["r_rel_deg_per_100m"] == pytest.approx(0.0, abs=1e-6)

    est = _drifting_odometry(gt, np.random.default_rng(7))
    ours = metrics.kitti_drift(est, gt)
    t_ref, r_ref, n_ref = _devkit_reference(gt, est, metrics.KITTI_LENGTHS_M)
    assert ours["n_segments"] == n_ref
    assert ours["t_rel_percent"] == pytest.approx(t_ref, rel=1e-9)
    assert ours["r_rel_deg_per_100m"] == pytest.approx(r_ref, rel=1e-6)
    assert ours["t_rel_percent"] > 0.5


def test_evaluate_reports_every_key_as_plain_values() -> None:
    rng = np.random.default_rng(8)
    t_ref, ref = _synthetic_gt(300, rng)
    ref[:, :3, 3] *= 3.0  # about 130 m of path, so both drift variants have segments
    est = _noisy_estimate(ref, rng, scale=1.0)
    result = metrics.evaluate(t_ref + 0.002, est, t_ref, ref)
    assert result["n_matched"] == 300
    assert result["path_length_m"] == pytest.approx(metrics.path_length(ref))
    assert result["path_length_m"] > 100.0
    assert result["ate_sim3"]["rmse"] <= result["ate_se3"]["rmse"] + 1e-12
    assert result["kitti_drift"]["n_segments"] > 0 and result["kitti_drift_short"]["n_segments"] > 0
    assert result["rpe_trans_10m_percent"]["n_pairs"] > 5

    def leaves(value):
        if isinstance(value, dict):
            return [leaf for v in value.values() for leaf in leaves(v)]
        if isinstance(value, list):
            return [leaf for v in value for leaf in leaves(v)]
        return [value]

    assert {type(leaf) for leaf in leaves(result)} <= {float, int, type(None)}

    with pytest.raises(EvaluationError, match="no matching"):
        metrics.evaluate(t_ref + 5.0, est, t_ref[:10], ref[:10])


def test_slam_metrics_imports_no_heavy_library() -> None:
    code = (
        "import sys, slam.metrics; "
        "bad = [m for m in ('evo', 'torch', 'rerun', 'open3d') if m in sys.modules]; "
        "sys.exit(f'imported {bad}' if bad else 0)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=60)


def test_rpe_pairs_by_path_counted_by_hand() -> None:
    # 1 m steps along x: stretches of "at least 2 m" are (0, 2), (2, 4), ..., (8, 10); the
    # estimate is 10% long, so every stretch is 0.2 m too long and 1/11 of its estimated length.
    gt = np.tile(np.eye(4), (11, 1, 1))
    gt[:, 0, 3] = np.arange(11.0)
    est = gt.copy()
    est[:, 0, 3] *= 1.1
    result = metrics.rpe(est, gt, 2.0, "m", pairs_from_reference=True)
    assert result["n_pairs"] == 5
    assert result["trans"]["max"] == pytest.approx(0.2, abs=1e-12)
    assert result["trans"]["min"] == pytest.approx(0.2, abs=1e-12)
    assert metrics.rpe(est, gt, 2.0, "m")["n_pairs"] == 5  # 1.1 m estimated steps: every 2nd too
    assert metrics.rpe(est, gt, 2, "frames")["n_pairs"] == 5


@needs_tum
@needs_kitti
def test_devkit_drift_reproduces_published_orb_slam2_kitti_00() -> None:
    # evo's test estimate KITTI_00_ORB is ORB-SLAM2 (stereo) on KITTI 00; its paper (Mur-Artal and
    # Tardos, T-RO 2017, Table II) reports t_rel 0.70 %, r_rel 0.25 deg/100 m, ATE 1.3 m.
    est_path = TUM / "estimates" / "KITTI_00_ORB.txt"
    if not (KITTI_GT / "00.txt").is_file() or not est_path.is_file():
        pytest.skip("KITTI 00 ground truth or the ORB estimate is missing")
    gt, est = metrics.read_kitti(KITTI_GT / "00.txt"), metrics.read_kitti(est_path)
    drift = metrics.kitti_drift(est, gt)
    assert drift["t_rel_percent"] == pytest.approx(0.70, abs=0.005)
    assert drift["r_rel_deg_per_100m"] == pytest.approx(0.25, abs=0.005)
    assert metrics.ate(est, gt, align="se3")["rmse"] == pytest.approx(1.3, abs=0.05)
