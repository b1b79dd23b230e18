"""Trajectory files in TUM, KITTI and EuRoC formats, and `eval` across formats (against evo on real KITTI 00)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.errors import EvaluationError
from slam.metrics import write_kitti, write_tum
from slam.paths import shared_dir
from slam.trajectory_files import detect_format, evaluate_files, read_trajectory

DATA = shared_dir() / "data"


def _trajectory(n: int = 60, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth seeded 3D path with turning orientation: stamps (n,) s at 10 Hz, poses (n, 4, 4)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 2 * np.pi, n)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, 3] = np.c_[3 * np.cos(s), 2 * np.sin(s), 0.3 * np.sin(3 * s)] + rng.normal(0, 0.001, (n, 3))
    P[:, :3, :3] = Rotation.from_euler("zyx", np.c_[s, 0.2 * np.sin(s), 0.1 * np.cos(2 * s)]).as_matrix()
    return 1403715273.0 + 0.1 * np.arange(n), P


def _write_euroc(path: Path, t: np.ndarray, P: np.ndarray) -> None:
    """EuRoC ground-truth CSV: ns stamps, position, quaternion w x y z, then velocity/bias columns (ignored)."""
    q = Rotation.from_matrix(P[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    with open(path, "w") as f:
        f.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_x, v_y, v_z\n")
        for ti, Pi, qi in zip(t, P, q):
            f.write(f"{int(round(ti * 1e9))},{','.join(f'{v:.9f}' for v in (*Pi[:3, 3], *qi))},0,0,0\n")


@pytest.fixture
def files(tmp_path):
    t, P = _trajectory()
    paths = {"tum": tmp_path / "a.txt", "kitti": tmp_path / "a_kitti.txt", "euroc": tmp_path / "data.csv"}
    write_tum(paths["tum"], t, P)
    write_kitti(paths["kitti"], P)
    _write_euroc(paths["euroc"], t, P)
    return t, P, paths


def test_every_format_reads_back_the_same_poses(files):
    t, P, paths = files
    for fmt, path in paths.items():
        assert detect_format(path) == fmt
        t_r, P_r, got = read_trajectory(path)
        assert got == fmt
        np.testing.assert_allclose(P_r, P, atol=1e-6)
        if fmt == "kitti":
            assert t_r is None
        else:
            np.testing.assert_allclose(t_r, t, atol=1e-6)


@pytest.mark.parametrize("est_fmt", ["tum", "kitti", "euroc"])
@pytest.mark.parametrize("ref_fmt", ["tum", "kitti", "euroc"])
def test_eval_gives_the_same_figures_whatever_the_formats(files, tmp_path, est_fmt, ref_fmt):
    t, P, paths = files
    # The estimate: the reference moved by a rigid transform and scaled by 1.1, plus seeded noise.
    rng = np.random.default_rng(1)
    E = P.copy()
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("z", 0.5).as_matrix()
    G[:3, 3] = [1.0, -2.0, 0.5]
    E = G @ E
    E[:, :3, 3] = 1.1 * E[:, :3, 3] + rng.normal(0, 0.01, (len(E), 3))
    est = {"tum": tmp_path / "e.txt", "kitti": tmp_path / "e_kitti.txt", "euroc": tmp_path / "e.csv"}[est_fmt]
    {"tum": lambda: write_tum(est, t, E), "kitti": lambda: write_kitti(est, E), "euroc": lambda: _write_euroc(est, t, E)}[est_fmt]()
    m = evaluate_files(est, paths[ref_fmt], align_mode="sim3")
    assert (m["est_format"], m["ref_format"]) == (est_fmt, ref_fmt) and m["n_matched"] == len(P)
    assert m["ate"] == m["ate_sim3"]
    assert m["ate_sim3"]["scale"] == pytest.approx(1 / 1.1, rel=0.01)
    assert m["ate_sim3"]["rmse"] == pytest.approx(0.01 * np.sqrt(3) / 1.1, rel=0.25)
    assert m["ate_se3"]["rmse"] > 5 * m["ate_sim3"]["rmse"]  # the scale error shows without Sim(3)
    base = evaluate_files(est, paths["tum"], align_mode="sim3")  # same figures as against the TUM reference
    assert m["ate_sim3"]["rmse"] == pytest.approx(base["ate_sim3"]["rmse"], rel=1e-5)


def test_align_none_keeps_the_offset(files, tmp_path):
    t, P, paths = files
    E = P.copy()
    E[:, :3, 3] += [0.3, 0.4, 0.0]  # 0.5 m off everywhere
    write_tum(tmp_path / "shifted.txt", t, E)
    none = evaluate_files(tmp_path / "shifted.txt", paths["tum"], align_mode="none")
    se3 = evaluate_files(tmp_path / "shifted.txt", paths["tum"], align_mode="se3")
    assert none["ate"]["rmse"] == pytest.approx(0.5, abs=1e-6) and none["align"] == "none"
    assert se3["ate"]["rmse"] < 1e-6


def test_a_kitti_file_of_another_length_needs_timestamps(files, tmp_path):
    t, P, paths = files
    write_kitti(tmp_path / "short.txt", P[:40])
    with pytest.raises(EvaluationError, match="no timestamps and 40 poses against 60"):
        evaluate_files(tmp_path / "short.txt", paths["tum"])
    (tmp_path / "bad.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(EvaluationError, match="5 values; expected 8 \\(TUM\\), 12 \\(KITTI\\)"):
        evaluate_files(tmp_path / "bad.txt", paths["tum"])


def test_kitti_00_orb_matches_evo_with_sim3():
    est = DATA / "tum_rgbd_groundtruth_only_evo" / "estimates" / "KITTI_00_ORB.txt"
    gt = DATA / "kitti_odometry_gt" / "poses" / "00.txt"
    if not est.is_file() or not gt.is_file():
        pytest.skip(f"{est} or {gt} absent")
    from evo.core import metrics as evo_metrics
    from evo.tools import file_interface

    m = evaluate_files(est, gt, align_mode="sim3")
    for scale in (True, False):
        ref_traj, est_traj = file_interface.read_kitti_poses_file(str(gt)), file_interface.read_kitti_poses_file(str(est))
        est_traj.align(ref_traj, correct_scale=scale)
        ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        ape.process_data((ref_traj, est_traj))
        ours = m["ate_sim3" if scale else "ate_se3"]
        assert ours["rmse"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-6)


def test_eval_cli_out_json_and_plots(files, tmp_path):
    t, P, paths = files
    E = P.copy()
    E[:, :3, 3] += np.random.default_rng(3).normal(0, 0.02, (len(E), 3))
    _write_euroc(tmp_path / "est.csv", t, E)
    out = tmp_path / "report" / "ev.json"
    r = subprocess.run([sys.executable, "-m", "app.cli", "eval", str(tmp_path / "est.csv"), "--gt", str(paths["kitti"]),
                        "--align", "se3", "--out", str(out), "--plot"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads(out.read_text())
    assert m["est_format"] == "euroc" and m["ref_format"] == "kitti" and m["align"] == "se3"
    assert 0.02 < m["ate"]["rmse"] < 0.045
    for png in ("trajectory.png", "errors.png"):
        assert (out.parent / png).stat().st_size > 20_000
