"""CLI smoke tests: run, demo, eval, datasets, dump-config, and the one-line errors of bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam.metrics import read_kitti, read_tum

EXE = [sys.executable, "-m", "app.cli"]


def cli(*args, cwd=None):
    return subprocess.run([*EXE, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=600)


def _one_line_error(r, *needles):
    assert r.returncode != 0
    lines = [l for l in r.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("semslam: error:")
    for n in needles:
        assert n in lines[0], lines[0]


def test_help_and_version():
    assert "demo" in cli("--help").stdout
    assert cli("--version").stdout.startswith("semslam ")


def test_datasets_lists_every_loader():
    out = cli("datasets").stdout
    for name in ("kitti", "tum", "euroc", "nyu", "folder", "video", "synthetic"):
        assert name in out


def test_dump_config_round_trips(tmp_path):
    r = cli("dump-config")
    assert r.returncode == 0 and "frontend:" in r.stdout
    f = tmp_path / "c.yaml"
    f.write_text(r.stdout)
    assert cli("dump-config", "--config", f).stdout == r.stdout


def test_demo_runs_and_eval_reads_the_results(tmp_path):
    r = cli("demo", "-n", "40", "-o", tmp_path, "--no-progress")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "synthetic-loop" / "latest"
    assert run.is_symlink() and (run / "config.yaml").is_file()
    m = json.loads((run / "metrics.json").read_text())
    assert m["frames"] == 40 and m["trajectory"]["ate_se3"]["rmse"] < 0.05
    assert len(read_tum(run / "poses_tum.txt")[0]) == 40
    assert len(read_kitti(run / "poses_kitti.txt")) == 40
    pts = np.load(run / "map_points.npz")
    assert pts["xyz"].shape[0] == m["map_points"] > 0
    e = cli("eval", run)
    assert e.returncode == 0, e.stderr
    ev = json.loads((run / "eval.json").read_text())
    assert ev["ate_se3"]["rmse"] == pytest.approx(m["trajectory"]["ate_se3"]["rmse"], rel=1e-6)


def test_run_synthetic_with_options(tmp_path):
    r = cli("run", "synthetic", "--opt", "width=320", "--opt", "height=240", "--opt", "n_frames=30",
            "--start", "5", "-n", "20", "-o", tmp_path, "--no-progress")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "synthetic-loop" / "latest"
    assert len(read_tum(run / "poses_tum.txt")[0]) == 20
    assert len(read_tum(run / "gt_tum.txt")[0]) == 20


def test_eval_matches_evo_on_real_tum(shared_data):
    root = shared_data / "tum_rgbd_groundtruth_only_evo"
    est = root / "estimates"
    if not est.exists():
        pytest.skip(f"{root} absent")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt_file = root / "rgbd_dataset_freiburg1_xyz" / "groundtruth.txt"
    est_file = next(p for p in sorted(est.iterdir()) if "fr1" in p.name.lower() or "freiburg1" in p.name.lower())
    r = cli("eval", est_file, "--gt", gt_file)
    assert r.returncode == 0, r.stderr
    ref, e = sync.associate_trajectories(file_interface.read_tum_trajectory_file(gt_file), file_interface.read_tum_trajectory_file(est_file), max_diff=0.01)
    e.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    assert f"{ape.get_statistic(metrics.StatisticsType.rmse):.6f} m" in r.stdout


def test_missing_folder(tmp_path):
    _one_line_error(cli("run", "kitti", tmp_path / "nope", "--no-progress"), "nope")


def test_empty_folder(tmp_path):
    (tmp_path / "camera.yaml").write_text("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n")
    _one_line_error(cli("run", "folder", tmp_path, "--no-progress"), str(tmp_path))


def test_malformed_calibration(tmp_path):
    seq = tmp_path / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    import cv2

    cv2.imwrite(str(seq / "image_0" / "000000.png"), np.zeros((20, 30), np.uint8))
    (seq / "times.txt").write_text("0.0\n")
    (seq / "calib.txt").write_text("P0: 1 2 three\n")
    _one_line_error(cli("run", "kitti", tmp_path, "-s", "00", "--no-progress"), "calib.txt")


def test_config_typo_is_an_error(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("slam:\n  frontend:\n    n_featurez: 10\n")
    _one_line_error(cli("run", "synthetic", "--config", f, "--no-progress"), "n_featurez")


def test_depth_net_without_any_weights_is_one_clear_line(shared_data, tmp_path):
    """--depth net with the shipped network turned off and no --depth-weights (with it, the run goes on)."""
    root = shared_data / "kitti_odometry_07_f0000-0159"
    if not root.exists():
        pytest.skip(f"{root} absent")
    cfg = tmp_path / "no_shipped.yaml"
    cfg.write_text("slam:\n  depth:\n    shipped_weights: false\n")
    _one_line_error(cli("run", "kitti", root, "-s", "07", "--depth", "net", "-c", cfg, "-o", tmp_path / "out", "--no-progress"),
                    "--depth net needs --depth-weights PATH", "shipped_weights is off")


def test_stereo_on_mono_dataset_is_an_error(shared_data):
    root = shared_data / "kitti_odometry_07_f0000-0159"
    if not root.exists():
        pytest.skip(f"{root} absent")
    _one_line_error(cli("run", "kitti", root, "-s", "07", "--depth", "stereo", "--no-progress"), "stereo")


def test_depth_weights_with_a_source_that_uses_none_is_an_error(tmp_path):
    _one_line_error(cli("run", "synthetic", "--depth", "stereo", "--depth-weights", tmp_path / "w.pth", "--no-progress"),
                    "--depth-weights", "--depth stereo uses none")


def test_depth_weights_over_a_mono_preset_run_the_network(shared_data, tmp_path):
    """configs/kitti_mono_triangulation.yaml says mono; --depth-weights makes the run use that network."""
    root = shared_data / "kitti_odometry_07_f0000-0159"
    if not root.exists():
        pytest.skip(f"{root} absent")
    weights = Path(__file__).resolve().parents[1] / "weights" / "depth_mobilenet_kitti.pth"
    r = cli("run", "kitti", root, "-s", "07", "-c", Path(__file__).resolve().parents[1] / "configs" / "kitti_mono_triangulation.yaml",
            "--depth-weights", weights, "-n", "3", "--sync", "-o", tmp_path / "out", "--no-progress")
    assert r.returncode == 0, r.stderr
    m = json.loads(next((tmp_path / "out").glob("kitti-07/2*/metrics.json")).read_text())
    assert m["depth_source"] == "net" and m["depth_weights"].endswith("depth_mobilenet_kitti.pth")
