"""The fault sweep: bad inputs, bad options, bad weights, unwritable outputs and interrupted runs.

Every case asserts what a user sees and what is left on disk: a non-zero exit with exactly one
error line (``semslam: error: ...`` naming the file or value and what was expected; log warnings
may precede it), no traceback, and every file the run already wrote still parses (no temporary
files left, ``metrics.json`` with a final status). Most cases run the CLI in-process (``main``);
the signal and file-size cases run it as a subprocess. Parsers are also fed by hypothesis.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.config import load_config
from conftest import Result, run_cli
from slam.datasets import build_dataset
from slam.datasets.base import is_rotation, load_camera_yaml, read_image_rgb, read_times, read_tum_trajectory
from slam.datasets.kitti import read_kitti_calib, read_kitti_poses
from slam.datasets.tum import read_tum_list
from slam.errors import ConfigError, DatasetError, SemslamError
from slam.metrics import read_kitti, read_tum

REPO = Path(__file__).resolve().parents[1]
FAST = {"detector": {"name": "none"}, "loops": {"encoder": "none"}}
"""A run config without networks: the sweep's runs take a second or two."""


# ----------------------------------------------------------------- running the CLI and judging what it left
def run_subprocess(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "app.cli", *map(str, args)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def assert_one_error(r: Result, *needles: str, prefix: str = "semslam: error:") -> str:
    """Non-zero exit, no traceback, exactly one ``semslam:`` line (after log warnings) holding ``needles``."""
    assert r.code != 0, (r.out, r.err)
    assert "Traceback" not in r.err + r.out, r.err
    lines = [line for line in r.err.splitlines() if line.strip()]
    ours = [line for line in lines if line.startswith("semslam:")]
    assert len(ours) == 1, r.err
    assert all(line.startswith(("WARNING ", "semslam:")) for line in lines), r.err
    assert ours[0].startswith(prefix), ours[0]
    for n in needles:
        assert str(n) in ours[0], (n, ours[0])
    return ours[0]


def assert_files_parse(root: Path) -> list[Path]:
    """Every results file under ``root`` parses; no temporary file is left; returns the run folders."""
    runs = sorted({p.parent for p in root.rglob("config.yaml")}) if root.exists() else []
    for p in root.rglob("*") if root.exists() else ():
        assert ".tmp" not in p.name, f"temporary file left behind: {p}"
    for run in runs:
        for p in run.iterdir():
            if p.name in ("poses_tum.txt", "gt_tum.txt"):
                read_tum(p)
            elif p.name in ("poses_kitti.txt", "gt_kitti.txt"):
                read_kitti(p)
            elif p.suffix == ".csv":
                rows = list(csv.reader(io.StringIO(p.read_text())))
                assert rows and all(len(r) == len(rows[0]) for r in rows), p
            elif p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix == ".npz":
                with np.load(p) as z:
                    for k in z.files:
                        z[k]
            elif p.suffix == ".yaml":
                yaml.safe_load(p.read_text())
        if (run / "keyframes.csv").is_file() and (run / "poses_tum.txt").is_file():
            n_kf = len((run / "keyframes.csv").read_text().splitlines()) - 1
            assert n_kf <= len(read_tum(run / "poses_tum.txt")[0]), f"{run}: keyframes.csv runs ahead of the poses"
    return runs


def status_of(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


# ----------------------------------------------------------------- tiny inputs
def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (h // 4, w // 4), dtype=np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)


def write_yaml(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


CAM = {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0, "width": 64, "height": 48}


def kitti_tree(root: Path, n: int = 3, calib: str | None = None, times: str | None = None, poses: str | None = None,
               stereo: bool = False) -> Path:
    seq = root / "sequences" / "00"
    for name in ("image_0", "image_1") if stereo else ("image_0",):
        (seq / name).mkdir(parents=True)
        for k in range(n):
            cv2.imwrite(str(seq / name / f"{k:06d}.png"), texture(48, 64, k))
    p0 = "100 0 32 0 0 100 24 0 0 0 1 0"
    (seq / "calib.txt").write_text(calib if calib is not None else f"P0: {p0}\nP1: 100 0 32 -54 0 100 24 0 0 0 1 0\n")
    (seq / "times.txt").write_text(times if times is not None else "".join(f"{0.1 * k}\n" for k in range(n)))
    (root / "poses").mkdir(exist_ok=True)
    rows = poses if poses is not None else "".join(f"1 0 0 {0.1 * k} 0 1 0 0 0 0 1 {k}\n" for k in range(n))
    (root / "poses" / "00.txt").write_text(rows)
    return root


def tum_tree(root: Path, rgbs: list[np.ndarray], depths: list[np.ndarray], camera: dict | None = None,
             gt: str | None = None, rgb_dtype=np.uint8) -> Path:
    """A TUM RGB-D folder: ``rgbs`` (H, W, 3) uint8 (stored as 12-bit PNGs with ``rgb_dtype=np.uint16``),
    ``depths`` (H, W) float32 metres, a camera YAML, optional groundtruth.txt text."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = [], []
    for k, (rgb, d) in enumerate(zip(rgbs, depths)):
        t = 1.0 + k / 30.0
        img = rgb[:, :, ::-1]
        if rgb_dtype == np.uint16:
            img = img.astype(np.uint16) << 4  # 12-bit data in a 16-bit PNG
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), img)
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.round(d * 5000).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png\n")
    (root / "rgb.txt").write_text("".join(rgb_lines))
    (root / "depth.txt").write_text("".join(depth_lines))
    h, w = rgbs[0].shape[:2]
    write_yaml(root / "cam.yaml", camera or {**CAM, "width": w, "height": h})
    if gt is not None:
        (root / "groundtruth.txt").write_text(gt)
    return root


def tum_gt(poses) -> str:
    """groundtruth.txt for ``tum_tree``'s timestamps (frame k at 1 + k / 30 s)."""
    from app.results import pose_to_tum_fields

    return "".join(f"{1.0 + k / 30.0:.6f} " + " ".join(f"{v:.9f}" for v in pose_to_tum_fields(T)) + "\n" for k, T in enumerate(poses))


def synthetic_poses(indices) -> list[np.ndarray]:
    from slam.datasets.synthetic import SyntheticScene

    return [SyntheticScene(n_frames=120).gt_poses[i] for i in indices]


def synthetic_frames(indices, w: int = 240, h: int = 180):
    """Rendered frames of the synthetic loop: (rgbs, depths, camera dict)."""
    from slam.datasets.synthetic import SyntheticScene

    ds = SyntheticScene(n_frames=120, width=w, height=h)
    frames = [ds[i] for i in indices]
    K = ds.camera.K
    cam = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]), "width": w, "height": h}
    return [f.rgb for f in frames], [f.depth_m for f in frames], cam


@pytest.fixture
def fast_cfg(tmp_path: Path) -> Path:
    return write_yaml(tmp_path / "fast.yaml", FAST)


# ----------------------------------------------------------------- the sweep of bad inputs (in-process CLI)
def _kitti(**kw):
    return lambda t: ["run", "kitti", kitti_tree(t / "k", **kw), "-s", "00"]


def _camera_folder(cam):
    def build(t: Path):
        (t / "imgs").mkdir()
        for k in range(2):
            cv2.imwrite(str(t / "imgs" / f"{k}.png"), texture(48, 64, k))
        write_yaml(t / "imgs" / "camera.yaml", cam)
        return ["run", "folder", t / "imgs"]
    return build


def _tum(gt=None, camera=None, rgb_txt=None, opt=()):
    def build(t: Path):
        root = tum_tree(t / "tum", [texture(48, 64, k)[:, :, None].repeat(3, 2) for k in range(3)],
                        [np.full((48, 64), 2.0, np.float32)] * 3, gt=gt)
        if rgb_txt is not None:
            (root / "rgb.txt").write_text(rgb_txt)
        cam = root / "cam.yaml" if camera is None else write_yaml(t / "c.yaml", camera)
        return ["run", "tum", root, "--opt", f"camera={cam}", *[x for o in opt for x in ("--opt", o)]]
    return build


def _config(data):
    return lambda t: ["run", "synthetic", "--opt", "n_frames=3", "-c", write_yaml(t / "c.yaml", data), "-o", t / "out"]


def _synthetic(*extra):
    return lambda t: ["run", "synthetic", "--opt", "n_frames=3", "-o", t / "out", *extra]


def _file(t: Path, name: str, text: str | bytes) -> Path:
    p = t / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


ROTATION_BAD = "1 0 0 0 0 2 0 0 0 0 1 0\n"
SWEEP = {
    # loaders and their files
    "unknown-loader": (lambda t: ["run", "nope", t], ("unknown dataset loader 'nope'", "expected one of")),
    "kitti-no-folder": (lambda t: ["run", "kitti", t / "missing"], ("missing: no such folder",)),
    "kitti-not-kitti": (lambda t: ["run", "kitti", t], ("no sequences/ or image_0/",)),
    "kitti-unknown-sequence": (lambda t: ["run", "kitti", kitti_tree(t / "k"), "-s", "05"], ("05: no such sequence", "found 00")),
    "kitti-calib-missing": (lambda t: ["run", "kitti", _rm(kitti_tree(t / "k"), "sequences/00/calib.txt"), "-s", "00"],
                            ("calib.txt: calibration file not found",)),
    "kitti-calib-garbage": (_kitti(calib="P0: 1 2 3\n"), ("calib.txt: line 1 (P0) must hold 12 numbers",)),
    "kitti-calib-binary": (lambda t: ["run", "kitti", _write_bytes(kitti_tree(t / "k"), "sequences/00/calib.txt", b"P0: \xff\xfe\n"),
                                      "-s", "00"], ("calib.txt: not a text file",)),
    "kitti-calib-no-colon": (_kitti(calib="P0 1 2\n"), ("calib.txt: line 1 is not 'KEY: numbers'",)),
    "kitti-P0-zeros": (_kitti(calib="P0: " + " ".join(["0"] * 12) + "\n"), ("P0 is not a projection matrix",)),
    "kitti-P0-negative-focal": (_kitti(calib="P0: -100 0 32 0 0 100 24 0 0 0 1 0\n"), ("P0 has focal lengths fx=-100", "expected both > 0")),
    "kitti-P0-nan": (_kitti(calib="P0: nan 0 32 0 0 100 24 0 0 0 1 0\n"), ("line 1 (P0) must hold 12 numbers",)),
    "kitti-no-P0": (_kitti(calib="P2: 100 0 32 0 0 100 24 0 0 0 1 0\n"), ("no P0 line",)),
    "kitti-P1-wrong-side": (lambda t: ["run", "kitti", kitti_tree(t / "k", stereo=True, calib="P0: 100 0 32 0 0 100 24 0 0 0 1 0\n"
                                                                  "P1: 100 0 32 54 0 100 24 0 0 0 1 0\n"), "-s", "00"],
                            ("P1 puts the right camera at x=-0.540 m",)),
    "kitti-times-count": (_kitti(times="0\n0.1\n"), ("times.txt: 2 timestamps for 3 images",)),
    "kitti-times-order": (_kitti(times="0\n0.2\n0.1\n"), ("times.txt: timestamps out of order at entry 2",)),
    "kitti-times-text": (_kitti(times="0\nabc\n0.2\n"), ("times.txt: line 2 is not a timestamp",)),
    "kitti-times-inf": (_kitti(times="0\ninf\n0.2\n"), ("times.txt: timestamps contain NaN or inf",)),
    "kitti-poses-nan-row": (_kitti(poses="1 0 0 0 0 1 0 0 0 0 1 0\nnan 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n"),
                            ("00.txt: line 2 must hold 12 numbers, all finite",)),
    "kitti-poses-not-rotation": (_kitti(poses=ROTATION_BAD * 3), ("00.txt: line 1 is not a rigid pose",)),
    "kitti-poses-count": (_kitti(poses="1 0 0 0 0 1 0 0 0 0 1 0\n"), ("00.txt: 1 poses for 3 images",)),
    "kitti-color-nope": (lambda t: [*_kitti()(t), "--opt", "color=nope"], ("option color='nope': expected true or false",)),
    "kitti-unknown-option": (lambda t: [*_kitti()(t), "--opt", "colour=true"], ("unknown option(s) colour", "expected color")),
    "kitti-mono-sensor-depth": (lambda t: [*_kitti()(t), "--depth", "sensor"], ("no depth sensor", "--depth net --depth-weights PATH")),
    "kitti-mono-never-initialises": (_kitti(), ("tracking never started: no two of the 3 frames gave a monocular initialisation",)),
    "kitti-mono-stereo-depth": (lambda t: [*_kitti()(t), "--depth", "stereo"], ("no rectified stereo pair",)),
    "tum-no-rgb-txt": (lambda t: ["run", "tum", t], ("rgb.txt: not found",)),
    "tum-rgb-txt-garbage": (_tum(rgb_txt="abc\n"), ("rgb.txt: line 1 is not 'timestamp filename'",)),
    "tum-rgb-txt-empty": (_tum(rgb_txt="# nothing\n"), ("rgb.txt: lists no images",)),
    "tum-gt-zero-quaternion": (_tum(gt="1.0 0 0 0 0 0 0 0\n"), ("groundtruth.txt: line 1 has a zero quaternion",)),
    "tum-gt-nan": (_tum(gt="1.0 0 0 nan 0 0 0 1\n"), ("groundtruth.txt: line 1 is not 'timestamp tx ty tz qx qy qz qw'",)),
    "tum-gt-empty": (_tum(gt="# empty\n"), ("groundtruth.txt: trajectory file has no poses",)),
    "tum-gt-outside": (_tum(gt="100 0 0 0 0 0 0 1\n101 0 0 0 0 0 0 1\n"), ("no GT pose near any frame",)),
    "tum-camera-size": (_tum(camera={**CAM, "width": 640, "height": 480}), ("c.yaml: camera is 640x480, but the images are 64x48",)),
    "tum-max-dt-negative": (_tum(opt=("max_dt_s=-1",)), ("max_dt_s=-1", "expected seconds >= 0")),
    "tum-unknown-camera": (lambda t: [*_tum()(t)[:3], "--opt", "camera=fr9"], ("unknown TUM camera 'fr9'",)),
    "folder-empty": (lambda t: ["run", "folder", t], ("no images",)),
    "folder-fps-text": (lambda t: [*_camera_folder(CAM)(t), "--opt", "fps=abc"], ("option fps='abc': expected a finite number",)),
    "folder-fps-negative": (lambda t: [*_camera_folder(CAM)(t), "--opt", "fps=-5"], ("option fps=-5.0; expected a frame rate in Hz > 0",)),
    "folder-no-camera": (lambda t: ["run", "folder", _rm(Path(_camera_folder(CAM)(t)[2]), "camera.yaml")],
                         ("camera.yaml: camera file not found",)),
    "folder-times-count": (lambda t: ["run", "folder", _write(Path(_camera_folder(CAM)(t)[2]), "timestamps.txt", "0\n")],
                           ("timestamps.txt: 1 timestamps for 2 images",)),
    "video-not-a-video": (lambda t: ["run", "video", _file(t, "v.mp4", b"not a video"), "--opt", f"camera={write_yaml(t / 'c.yaml', CAM)}"],
                          ("v.mp4",)),
    "video-no-camera": (lambda t: ["run", "video", _file(t, "v.mp4", b"x")], ("no camera file",)),
    "euroc-no-mav0": (lambda t: ["run", "euroc", t], ("mav0: no such folder",)),
    "euroc-sensor-yaml-garbage": (lambda t: ["run", "euroc", _euroc_sensor(t, "intrinsics: [1, 2]\n")], ("sensor.yaml",)),
    "nyu-no-path": (lambda t: ["run", "nyu", t / "missing"], ("missing",)),
    "synthetic-one-frame": (_synthetic("--opt", "n_frames=1"), ("n_frames",)),
    "synthetic-width-text": (_synthetic("--opt", "width=abc"), ("width='abc'", "expected a whole number")),
    "synthetic-bad-trajectory": (_synthetic("--opt", "trajectory=spiral"), ("unknown trajectory 'spiral'",)),
    # camera YAML
    "camera-fx-true": (_camera_folder({**CAM, "fx": True}), ("camera.yaml: fx: True is not a finite number",)),
    "camera-fx-negative": (_camera_folder({**CAM, "fx": -50.0}), ("fx: -50.0; expected a focal length in pixels > 0",)),
    "camera-fx-text": (_camera_folder({**CAM, "fx": "fifty"}), ("fx: 'fifty' is not a finite number",)),
    "camera-cx-inf": (_camera_folder("fx: 50\nfy: 50\ncx: .inf\ncy: 24\nwidth: 64\nheight: 48\n"), ("cx: inf is not a finite number",)),
    "camera-cx-far": (_camera_folder({**CAM, "cx": 5000.0}), ("cx: 5000.0 is far outside the 64x48 image",)),
    "camera-width-fraction": (_camera_folder({**CAM, "width": 64.5}), ("width: 64.5; expected a whole number of pixels",)),
    "camera-baseline-negative": (_camera_folder({**CAM, "baseline_m": -0.1}), ("baseline_m: -0.1; expected the stereo baseline in metres > 0",)),
    "camera-dist-count": (_camera_folder({**CAM, "dist": [0.1, 0.2]}), ("dist has 2 coefficients",)),
    "camera-dist-scalar": (_camera_folder({**CAM, "dist": 0.1}), ("dist: 0.1; expected a list",)),
    "camera-unknown-key": (_camera_folder({**CAM, "skew": 0}), ("unknown camera keys skew",)),
    "camera-missing-key": (_camera_folder({k: v for k, v in CAM.items() if k != "fy"}), ("camera file lacks fy",)),
    "camera-not-mapping": (_camera_folder("- 1\n- 2\n"), ("camera file must be a mapping",)),
    "camera-bad-yaml": (_camera_folder("fx: [1,\n"), ("camera file does not parse as YAML",)),
    "camera-size-mismatch": (_camera_folder({**CAM, "width": 640, "height": 480}), ("camera.yaml: camera is 640x480, but the images are 64x48",)),
    # configuration
    "config-missing": (lambda t: ["run", "synthetic", "-c", t / "nope.yaml"], ("nope.yaml: config file not found",)),
    "config-bad-yaml": (_config("slam: [1,\n"), ("does not parse as YAML",)),
    "config-not-mapping": (_config("- 1\n"), ("expected a mapping at the top level",)),
    "config-unknown-key": (_config({"slam": {"frontend": {"max_hamingg": 3}}}), ("slam.frontend.max_hamingg", "Extra inputs")),
    "config-depth-range": (_config({"slam": {"depth": {"min_depth_m": 5.0, "max_depth_m": 1.0}}}),
                           ("min_depth_m (5.0) must be below max_depth_m (1.0)",)),
    "config-unknown-detector": (_config({"detector": {"name": "yolov99"}}), ("detector.name: unknown detector 'yolov99'",)),
    "config-object-model-missing": (_config({"semantic": {"object_models": {"cup": "/nonexistent/cup.ply"}}, "detector": {"name": "oracle"}}),
                                    ("semantic.object_models.cup: /nonexistent/cup.ply: no such file",)),
    "config-unknown-encoder": (_config({"loops": {"encoder": "netvlad"}}), ("loops.encoder",)),
    "config-status-period-zero": (_config({"output": {"status_every_s": 0}}), ("output.status_every_s",)),
    "config-tracked-fraction": (_config({"min_tracked_fraction": 2}), ("min_tracked_fraction",)),
    "config-string-for-number": (_config({"slam": {"frontend": {"min_inliers": "many"}}}), ("slam.frontend.min_inliers",)),
    "dump-config-missing": (lambda t: ["dump-config", "-c", t / "nope.yaml"], ("nope.yaml: config file not found",)),
    # command-line options
    "usage-bad-choice": (_synthetic("--depth", "lidar"), ("Invalid value for '--depth'", "'lidar' is not one of", "semslam run --help")),
    "usage-missing-argument": (lambda t: ["run"], ("Missing argument 'dataloader'",)),
    "usage-unknown-option": (_synthetic("--frames", "3"), ("No such option: --frames",)),
    "usage-not-a-number": (_synthetic("-n", "three"), ("Invalid value for '--n-frames'", "valid integer")),
    "usage-bench-range": (lambda t: ["bench", "backend", "--keyframes", "-5"], ("--keyframes", "greater than or equal to 2")),
    "opt-no-equals": (_synthetic("--opt", "n_frames"), ("--opt 'n_frames': expected KEY=VALUE",)),
    "start-past-end": (_synthetic("--start", "10"), ("--start 10 is past the end of the sequence (3 frames)",)),
    "n-frames-zero": (_synthetic("-n", "0"), ("dataset.n_frames",)),
    "depth-net-no-weights": (_config({**FAST, "slam": {"depth": {"source": "net", "shipped_weights": False}}}),
                             ("--depth net needs --depth-weights PATH", "shipped_weights is off", "also works with --depth sensor")),
    "depth-stereo-synthetic": (_synthetic("--depth", "stereo"), ("no rectified stereo pair", "--depth sensor")),
    "eval-max-dt-negative": (lambda t: ["eval", t, "--max-dt", "-1"], ("--max-dt -1.0: expected a tolerance in seconds >= 0",)),
    "eval-missing": (lambda t: ["eval", t / "nope"], ("nope: no such results folder",)),
    "eval-no-gt": (lambda t: ["eval", _file(t, "p.txt", "1 0 0 0 0 0 0 1\n")], ("no ground truth; pass --gt FILE",)),
    "eval-empty-trajectory": (lambda t: ["eval", _file(t, "p.txt", "# nothing\n"), "--gt", _file(t, "g.txt", "1 0 0 0 0 0 0 1\n")],
                              ("p.txt: no poses in the file",)),
    "eval-binary-trajectory": (lambda t: ["eval", _file(t, "p.txt", b"\xff\xfe\x00"), "--gt", _file(t, "g.txt", "1 0 0 0 0 0 0 1\n")],
                               ("p.txt: not a text file",)),
    "eval-bad-line": (lambda t: ["eval", _file(t, "p.txt", "1 2 3\n"), "--gt", _file(t, "g.txt", "1 0 0 0 0 0 0 1\n")],
                      ("p.txt: first data line has 3 values", "expected 8 (TUM)")),
    "eval-few-matches": (lambda t: ["eval", _file(t, "p.txt", "1 0 0 0 0 0 0 1\n"), "--gt", _file(t, "g.txt", "5 0 0 0 0 0 0 1\n")],
                         ("no matching timestamps", "within 0.01 s")),
    "export-missing": (lambda t: ["export", t / "nope"], ("nope: results folder not found",)),
    "export-not-results": (lambda t: ["export", t, "-f", "ply"], ("no map_points.npz",)),
    "export-objects-none": (lambda t: ["export", t, "-f", "objects"], ("no objects.json",)),
    "export-damaged-npz": (lambda t: ["export", _write(t, "map_points.npz", "garbage"), "-f", "ply"], ("map_points.npz: not a readable .npz",)),
    "export-colmap-damaged-keyframes": (lambda t: ["export", _damaged_results(t, "keyframes.csv", "kf_id,x\n1\n"), "-f", "colmap"],
                                        ("keyframes.csv: line 2 is not a keyframe row",)),
    "export-colmap-damaged-camera": (lambda t: ["export", _damaged_results(t, "camera.json", "[1, 2]"), "-f", "colmap"],
                                     ("camera.json: not a camera file",)),
    "view-damaged-results": (lambda t: ["view", _damaged_results(t, "keyframes.csv", "kf_id,x\n1\n"), "--rrd", t / "x.rrd"],
                             ("cannot rebuild the recording from its files",)),
    "view-not-results": (lambda t: ["view", t, "--rrd", t / "x.rrd"], ("not a results folder",)),
    "eval-loops-missing-folder": (lambda t: ["eval-loops", t / "nope"], ("nope: no such folder", "loop GT matrix")),
    "eval-loops-default-missing": (lambda t: ["eval-loops"], ("rtabmap_loop_closure_samples in the shared data", "pass PATH")),
    "bench-frontend-default-missing": (lambda t: ["bench", "frontend"], ("kitti_odometry_06_f0000-0050_stereo in the shared data",)),
    "bench-tracking-default-missing": (lambda t: ["bench", "tracking"], ("kitti_odometry_07_f0000-0159 in the shared data",)),
    # weights files
    "depth-weights-missing": (_synthetic("--depth", "net", "--depth-weights", "/nonexistent/w.pth"), ("w.pth",)),
    "depth-weights-garbage": (lambda t: _synthetic("--depth", "net", "--depth-weights", _file(t, "w.pth", b"garbage"))(t), ("w.pth",)),
    "detector-weights-missing": (_config({"detector": {"weights": "/nonexistent/yolox.onnx"}}), ("detector.weights: /nonexistent/yolox.onnx: no such file",)),
    "detector-weights-garbage": (lambda t: _config({"detector": {"weights": str(_file(t, "m.onnx", b"garbage"))}})(t), ("m.onnx",)),
    "gem-weights-missing": (_config({"loops": {"encoder": "gem", "weights": "/nonexistent/mnv2.pth"}, "detector": {"name": "none"}}),
                            ("/nonexistent/mnv2.pth: MobileNetV2 weights not found",)),
    "gem-weights-garbage": (lambda t: _config({"loops": {"encoder": "gem", "weights": str(_file(t, "g.pth", b"garbage"))},
                                               "detector": {"name": "none"}})(t), ("g.pth",)),
    "bow-vocabulary-garbage": (lambda t: _config({"loops": {"encoder": "orb_bow", "vocabulary": str(_file(t, "v.npz", b"garbage"))},
                                                  "detector": {"name": "none"}})(t), ("v.npz",)),
    # output locations
    "out-dir-is-a-file": (lambda t: _synthetic()(t)[:-2] + ["-o", _file(t, "f", "x")], ("is a file; --out-dir needs a folder",)),
    "out-dir-under-a-file": (lambda t: _synthetic()(t)[:-2] + ["-o", _file(t, "f", "x") / "sub"], ("is a file; --out-dir needs a folder",)),
    "rrd-is-a-folder": (lambda t: _synthetic("--rrd", t)(t), ("--rrd", "is a folder; expected a file path")),
    "rrd-under-a-file": (lambda t: _synthetic("--rrd", _file(t, "f", "x") / "run.rrd")(t), ("--rrd", "cannot write there")),
}


def _rm(root: Path, rel: str) -> Path:
    (root / rel).unlink()
    return root


def _write(root: Path, rel: str, text: str) -> Path:
    (root / rel).write_text(text)
    return root


def _damaged_results(t: Path, name: str, text: str) -> Path:
    """A results folder with every file a COLMAP export reads, ``name`` replaced by ``text``."""
    from slam.files import atomic_savez

    (t / "poses_tum.txt").write_text("0 0 0 0 0 0 0 1\n")
    (t / "keyframes.csv").write_text("kf_id,frame_index,timestamp_s,tx,ty,tz,qx,qy,qz,qw\n0,0,0,0,0,0,0,0,0,1\n")
    (t / "camera.json").write_text(json.dumps({"K": np.eye(3).tolist(), "width": 64, "height": 48}))
    atomic_savez(t / "map_points.npz", xyz=np.zeros((1, 3)), rgb=np.zeros((1, 3), np.uint8), point_id=np.zeros(1, np.int64))
    atomic_savez(t / "observations.npz", kf_id=np.zeros(1, np.int64), point_id=np.zeros(1, np.int64), u=np.zeros(1), v=np.zeros(1))
    (t / name).write_text(text)
    return t


def _write_bytes(root: Path, rel: str, data: bytes) -> Path:
    (root / rel).write_bytes(data)
    return root


def _euroc_sensor(t: Path, text: str) -> Path:
    cam = t / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    (cam / "data.csv").write_text("#timestamp [ns],filename\n1000,1000.png\n")
    cv2.imwrite(str(cam / "data" / "1000.png"), texture(48, 64))
    (cam / "sensor.yaml").write_text(text)
    return t


@pytest.mark.parametrize("case", sorted(SWEEP))
def test_sweep(case, tmp_path, capsys, monkeypatch):
    """One bad input: one error line that names it and says what was expected; nothing half-written."""
    monkeypatch.setenv("SEMSLAM_SHARED", str(tmp_path / "no-shared"))
    build, needles = SWEEP[case]
    (tmp_path / "in").mkdir()
    args = [str(a) for a in build(tmp_path / "in")]
    if args[0] == "run" and "-o" not in args:
        args += ["-o", str(tmp_path / "out")]
    if args[0] == "run" and "-c" not in args:
        args += ["-c", str(write_yaml(tmp_path / "fast.yaml", FAST))]
    r = run_cli(capsys, *args, *(["--no-progress"] if args[0] == "run" else []))
    assert_one_error(r, *needles)
    for run in assert_files_parse(tmp_path / "out"):
        assert status_of(run)["status"] in ("crashed", "failed"), run


def test_depth_net_hint_fits_the_dataset(tmp_path, capsys, fast_cfg):
    """A mono dataset is not told to use --depth sensor or stereo, which it cannot."""
    no_shipped = write_yaml(tmp_path / "no_shipped.yaml", {**FAST, "slam": {"depth": {"shipped_weights": False}}})
    line = assert_one_error(run_cli(capsys, "run", "kitti", kitti_tree(tmp_path / "k"), "-s", "00", "--depth", "net",
                                    "-c", no_shipped, "-o", tmp_path / "out"), "--depth net needs --depth-weights PATH")
    assert "sensor" not in line and "stereo" not in line


# ----------------------------------------------------------------- silent wrong results that now fail or work
def test_twelve_bit_pngs_track_like_eight_bit(tmp_path, capsys, fast_cfg):
    """12-bit data in 16-bit PNGs was read as near-black (0 keyframes, exit 0); now it tracks."""
    rgbs, depths, cam = synthetic_frames(range(0, 12))
    root = tum_tree(tmp_path / "tum12", rgbs, depths, camera=cam, rgb_dtype=np.uint16)
    img = read_image_rgb(sorted((root / "rgb").iterdir())[0])
    assert np.abs(img.astype(int) - rgbs[0]).max() <= 1
    r = run_cli(capsys, "run", "tum", root, "--opt", f"camera={root / 'cam.yaml'}", "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress")
    assert r.code == 0, r.err
    (run,) = assert_files_parse(tmp_path / "out")
    m = status_of(run)
    assert m["status"] == "finished" and m["keyframes"] >= 1 and m["frames_tracked"] == 12


def test_uniform_grey_sequence_fails_loudly(tmp_path, capsys, fast_cfg):
    """No features anywhere: every frame waits for initialisation; that is an error, counted as such."""
    grey = [np.full((48, 64, 3), 128, np.uint8)] * 4
    root = tum_tree(tmp_path / "grey", grey, [np.full((48, 64), 2.0, np.float32)] * 4)
    r = run_cli(capsys, "run", "tum", root, "--opt", f"camera={root / 'cam.yaml'}", "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress")
    assert_one_error(r, "tracking never started", "none of the 4 frames", "status failed")
    assert re.search(r"frames before initialisation\s*│\s*4\s", r.out) and re.search(r"frames\s*│\s*4 \(0 tracked\)", r.out), r.out
    (run,) = assert_files_parse(tmp_path / "out")
    m = status_of(run)
    assert (m["status"], m["frames_before_init"], m["frames_tracked"], m["keyframes"]) == ("failed", 4, 0, 0)
    assert "ERROR" in (run / "semslam.log").read_text()


def test_run_tracking_too_few_frames_fails(tmp_path, capsys):
    """Tracked under min_tracked_fraction: a failed run (non-zero exit), lost frames counted."""
    rgbs, depths, cam = synthetic_frames(range(0, 6))
    black = [np.zeros_like(rgbs[0])] * 8
    root = tum_tree(tmp_path / "dark", rgbs[:2] + black, depths[:2] + depths[2:] + depths[:4], camera=cam)
    cfg = write_yaml(tmp_path / "c.yaml", {**FAST, "min_tracked_fraction": 0.9})
    r = run_cli(capsys, "run", "tum", root, "--opt", f"camera={root / 'cam.yaml'}", "-c", cfg, "-o", tmp_path / "out", "--no-progress")
    assert_one_error(r, "tracked only 2 of 10 frames", "8 lost", "min_tracked_fraction 0.9")
    (run,) = assert_files_parse(tmp_path / "out")
    assert (status_of(run)["status"], status_of(run)["lost_frames"]) == ("failed", 8)


def test_new_map_after_loss_keeps_the_first_maps_points(tmp_path, capsys, fast_cfg):
    """Eight black frames, then another part of the room: a new map starts, the first one stays in the outputs."""
    rgbs, depths, cam = synthetic_frames([*range(0, 8), *range(60, 68)])
    black = [np.zeros_like(rgbs[0])] * 8
    root = tum_tree(tmp_path / "gap", rgbs[:8] + black + rgbs[8:], depths[:8] + depths[:8] + depths[8:], camera=cam)
    r = run_cli(capsys, "run", "tum", root, "--opt", f"camera={root / 'cam.yaml'}", "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress")
    assert r.code == 0, r.err
    (run,) = assert_files_parse(tmp_path / "out")
    kfs = list(csv.DictReader(open(run / "keyframes.csv")))
    first_new = min(int(k["kf_id"]) for k in kfs if int(k["frame_index"]) >= 16)
    ref_kf = np.load(run / "map_points.npz")["ref_kf"]
    assert (ref_kf < first_new).sum() > 100 and (ref_kf >= first_new).sum() > 100
    m = status_of(run)
    assert m["lost_frames"] >= 8 and m["map_points"] == len(ref_kf)


# ----------------------------------------------------------------- crash records and what a run leaves
def test_crash_mid_run_is_recorded(tmp_path, capsys, fast_cfg):
    """A corrupt depth image at frame 5: one line naming it, status crashed, an ERROR line in the log,
    the five frames before it written; ``latest`` moved (the run had frames)."""
    rgbs, depths, cam = synthetic_frames(range(0, 8))
    root = tum_tree(tmp_path / "tum", rgbs, depths, camera=cam)
    bad = sorted((root / "depth").iterdir())[5]
    bad.write_bytes(b"not a png")
    r = run_cli(capsys, "run", "tum", root, "--opt", f"camera={root / 'cam.yaml'}", "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress")
    assert_one_error(r, bad.name, "cannot read depth image", "stopped after 5 frames", "status crashed")
    (run,) = assert_files_parse(tmp_path / "out")
    m = status_of(run)
    assert (m["status"], m["frames"], m["interrupted"]) == ("crashed", 5, True) and bad.name in m["error"]
    assert len(read_tum(run / "poses_tum.txt")[0]) == 5
    assert "ERROR" in (run / "semslam.log").read_text()
    assert (run.parent / "latest").resolve() == run.resolve()


def test_latest_stays_on_the_last_run_with_frames(tmp_path, capsys, fast_cfg):
    """A run that fails at its first frame leaves ``latest`` on the previous run, so ``eval latest`` works."""
    rgbs, depths, cam = synthetic_frames(range(0, 6))
    root = tum_tree(tmp_path / "tum", rgbs, depths, camera=cam, gt=tum_gt(synthetic_poses(range(0, 6))))
    args = ["run", "tum", root, "--opt", f"camera={root / 'cam.yaml'}", "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress"]
    assert run_cli(capsys, *args).code == 0
    latest = tmp_path / "out" / "tum-tum" / "latest"
    good = latest.resolve()
    sorted((root / "depth").iterdir())[0].write_bytes(b"")
    assert_one_error(run_cli(capsys, *args), "cannot read depth image", "stopped after 0 frames")
    assert latest.resolve() == good
    assert run_cli(capsys, "eval", latest).code == 0
    assert len(assert_files_parse(tmp_path / "out")) == 2


def test_finished_run_files_and_modes(tmp_path, capsys, fast_cfg):
    """A clean run: status finished; pose, GT and every other file 0644; loops.csv has its header even
    without proposals; "relocalised" is not logged on frame 1."""
    old = os.umask(0o022)
    try:
        r = run_cli(capsys, "run", "synthetic", "--opt", "width=160", "--opt", "height=120", "-n", "6",
                    "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress")
    finally:
        os.umask(old)
    assert r.code == 0, r.err
    (run,) = assert_files_parse(tmp_path / "out")
    m = status_of(run)
    assert m["status"] == "finished" and m["pid"] == os.getpid() and m["frames"] == 6
    modes = {p.name: p.stat().st_mode & 0o777 for p in run.iterdir()}
    assert set(modes.values()) == {0o644}, modes
    from slam.loop_closing import LOOP_RECORD_FIELDS

    assert (run / "loops.csv").read_text().splitlines() == [",".join(LOOP_RECORD_FIELDS)]
    assert "relocalised" not in (run / "semslam.log").read_text()


def test_colmap_export_never_deletes(tmp_path, capsys):
    """``--out`` set to the results folder, to a folder with user files or to a file: refused, all kept;
    an earlier export is replaced in place."""
    r = run_cli(capsys, "run", "synthetic", "--opt", "width=160", "--opt", "height=120", "-n", "6",
                "-c", write_yaml(tmp_path / "c.yaml", {"detector": {"name": "oracle"}, "loops": {"encoder": "none"}}),
                "-o", tmp_path / "out", "--no-progress")
    assert r.code == 0, r.err
    (run,) = assert_files_parse(tmp_path / "out")
    before = sorted(p.name for p in run.iterdir())
    assert_one_error(run_cli(capsys, "export", run, "-f", "colmap", "--out", run), "holds other files", "nothing is deleted")
    assert sorted(p.name for p in run.iterdir()) == before
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    assert_one_error(run_cli(capsys, "export", run, "-f", "colmap", "--out", user), "notes.txt")
    assert (user / "notes.txt").read_text() == "keep me"
    assert_one_error(run_cli(capsys, "export", run, "-f", "colmap", "--out", _file(tmp_path, "f.bin", "x")), "is a file")
    for _ in range(2):  # a new folder, then the same folder again
        r = run_cli(capsys, "export", run, "-f", "colmap", "--out", tmp_path / "model")
        assert r.code == 0, r.err
    assert {p.name for p in (tmp_path / "model").iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    assert_one_error(run_cli(capsys, "export", run, "-f", "ply", "--out", tmp_path / "model"), "is a folder")


# ----------------------------------------------------------------- unwritable outputs (simulated by failing writes)
def _fail_writes_under(monkeypatch, root: Path, err: int = errno.EROFS):
    """Every attempt to create or write a file or folder under ``root`` fails with ``err``."""
    import builtins

    root = str(Path(root).resolve())
    real_open, real_os_open, real_mkdir, real_replace = builtins.open, os.open, os.mkdir, os.replace

    def inside(p) -> bool:
        try:
            return str(Path(os.fspath(p)).resolve()).startswith(root)
        except TypeError:
            return False

    def deny(p):
        raise OSError(err, os.strerror(err), os.fspath(p))

    def fake_open(file, mode="r", *a, **kw):
        if any(c in mode for c in "wax+") and inside(file):
            deny(file)
        return real_open(file, mode, *a, **kw)

    def fake_os_open(path, flags, *a, **kw):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and inside(path):
            deny(path)
        return real_os_open(path, flags, *a, **kw)

    def fake_mkdir(path, *a, **kw):
        if inside(path):
            deny(path)
        return real_mkdir(path, *a, **kw)

    def fake_replace(src, dst, *a, **kw):
        if inside(dst):
            deny(dst)
        return real_replace(src, dst, *a, **kw)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(os, "open", fake_os_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)
    monkeypatch.setattr(os, "replace", fake_replace)


def test_read_only_out_dir(tmp_path, capsys, monkeypatch, fast_cfg):
    (tmp_path / "ro").mkdir()
    _fail_writes_under(monkeypatch, tmp_path / "ro")
    r = run_cli(capsys, "run", "synthetic", "--opt", "n_frames=3", "-c", fast_cfg, "-o", tmp_path / "ro", "--no-progress")
    assert_one_error(r, "cannot create the results folder", "Read-only file system", "choose another --out-dir")
    assert list((tmp_path / "ro").iterdir()) == []


def test_eval_and_export_on_a_read_only_results_folder(tmp_path, capsys, monkeypatch, fast_cfg):
    """eval prints its figures (a warning says eval.json could not be written); export fails in one line."""
    r = run_cli(capsys, "run", "synthetic", "--opt", "width=160", "--opt", "height=120", "-n", "6",
                "-c", fast_cfg, "-o", tmp_path / "out", "--no-progress")
    assert r.code == 0, r.err
    (run,) = assert_files_parse(tmp_path / "out")
    _fail_writes_under(monkeypatch, tmp_path / "out")
    e = run_cli(capsys, "eval", run)
    assert e.code == 0 and "ATE SE(3) rmse" in e.out and "eval.json" in e.err and "Read-only" in e.err, e.err
    assert not (run / "eval.json").exists()
    assert_one_error(run_cli(capsys, "export", run, "-f", "ply"), "semantic_map.ply", "Read-only file system")
    assert_one_error(run_cli(capsys, "view", run, "--rrd", run / "x.rrd"), "--rrd", "Read-only file system")
    monkeypatch.undo()
    assert_files_parse(tmp_path / "out")


class _FailAtFrame:
    """A viewer stand-in that, at frame ``at``, makes every later write under ``root`` fail."""

    def __init__(self, monkeypatch, root: Path, at: int, err: int):
        self.mp, self.root, self.at, self.err = monkeypatch, root, at, err

    def start(self, camera, gt):
        pass

    def update(self, frame, result, depth, state):
        if frame.index == self.at:
            _fail_writes_under(self.mp, self.root, self.err)

    def close(self):
        pass


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_disk_full_or_read_only_mid_run(tmp_path, capsys, monkeypatch, err):
    """The results folder stops taking new files at frame 4: one line naming the file and the reason, no
    traceback, no temporary file, and what was written before still parses."""
    import app.pipeline

    monkeypatch.setattr(app.pipeline, "NullViewer", lambda: _FailAtFrame(monkeypatch, tmp_path / "out", 4, err))
    cfg = write_yaml(tmp_path / "c.yaml", {**FAST, "output": {"status_every_s": 0.001}})  # a status write per frame
    r = run_cli(capsys, "run", "synthetic", "--opt", "width=160", "--opt", "height=120", "-n", "12",
                "-c", cfg, "-o", tmp_path / "out", "--no-progress")
    # Frame 5's row went to the already open poses file; its periodic map write was refused.
    assert_one_error(r, "cannot write", os.strerror(err), "stopped after 6 frames")
    monkeypatch.undo()
    (run,) = assert_files_parse(tmp_path / "out")
    assert len(read_tum(run / "poses_tum.txt")[0]) == 6
    assert status_of(run)["status"] == "running"  # the last status that could be written; its pid is gone
    from app.results import read_status

    assert read_status(run)["status"] == "running"  # this process still lives; a dead one reads "killed"


def test_killed_run_loses_its_temporary_files(tmp_path):
    """kill -9 in the middle of an atomic write leaves its hidden temporary file; reading the status of
    the run (dead pid) removes it, and keeps it while the writer lives."""
    from app.results import read_status

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for pid, kept in ((os.getpid(), True), (dead.pid, False)):
        (tmp_path / "metrics.json").write_text(json.dumps({"status": "running", "pid": pid, "frames": 3}))
        (tmp_path / ".metrics.json.x1y2.tmp").write_text('{"status": "runn')
        assert read_status(tmp_path)["status"] == ("running" if kept else "killed")
        assert (tmp_path / ".metrics.json.x1y2.tmp").exists() == kept
        assert json.loads((tmp_path / "metrics.json").read_text())["frames"] == 3


def test_atomic_write_failure_keeps_the_old_file(tmp_path, monkeypatch):
    """A write that fails half-way (disk full) leaves the previous file whole and no temporary file."""
    import slam.files
    from slam.errors import OutputError
    from slam.files import atomic_savez

    path = tmp_path / "semantic_points.npz"
    atomic_savez(path, a=np.arange(3))
    real = slam.files.os.fdopen

    class Half:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(slam.files.os, "fdopen", lambda fd, mode: Half(real(fd, mode)))
    with pytest.raises(OutputError, match="semantic_points.npz: cannot write \\(No space left on device\\)"):
        atomic_savez(path, a=np.arange(1000))
    monkeypatch.undo()
    assert np.load(path)["a"].tolist() == [0, 1, 2] and [p.name for p in tmp_path.iterdir()] == [path.name]


def test_append_file_cut_back_to_its_last_line(tmp_path):
    from slam.errors import OutputError
    from slam.files import AppendFile

    f = AppendFile(tmp_path / "t.csv", "w", "a,b\n")
    f.write("1,2\n")
    real = f._f

    class Partial:
        def write(self, data):
            real.write(data[:3])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, k):
            return getattr(real, k)

    f._f = Partial()
    with pytest.raises(OutputError, match="No space left"):
        f.write("3,4,5,6\n")
    f._f = real
    f.write("7,8\n")
    f.close()
    assert (tmp_path / "t.csv").read_text() == "a,b\n1,2\n7,8\n"


# ----------------------------------------------------------------- interrupted runs (subprocesses)
def _wait_for_frames(run_root: Path, n: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> Path:
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        for p in run_root.rglob("poses_tum.txt"):
            if len(p.read_text().splitlines()) > n:
                return p.parent
        if proc.poll() is not None:
            pytest.fail(f"the run ended early: {proc.communicate()}")
        time.sleep(0.1)
    proc.kill()
    pytest.fail("the run did not get going")


LONG_RUN = ["run", "synthetic", "--opt", "n_frames=2000", "--opt", "width=160", "--opt", "height=120", "--no-progress"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_signal_mid_run(tmp_path, capsys, sig):
    """Ctrl-C and SIGTERM stop after the current frame: exit 128+signal, one line, status interrupted,
    whole files. kill -9 cannot be caught: the files still parse and metrics.json says running with
    a dead pid, which ``read_status`` reports as killed; the map is at most status_every_s old."""
    from app.results import read_status

    cfg = write_yaml(tmp_path / "c.yaml", {**FAST, "output": {"status_every_s": 0.5}})
    proc = run_subprocess(*LONG_RUN, "-c", cfg, "-o", tmp_path / "out")
    run = _wait_for_frames(tmp_path / "out", 12, proc)
    time.sleep(1.0)  # past one status period
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    m = read_status(run)  # for a killed run, this also removes the temporary file of a write it was in
    assert_files_parse(tmp_path / "out")
    n_poses = len(read_tum(run / "poses_tum.txt")[0])
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
        assert m["status"] == "killed" and 0 < m["frames"] <= n_poses
        assert (run / "map_points.npz").is_file()
        e = run_cli(capsys, "eval", run)  # the figures of what it did, with a word on how it ended
        assert e.code == 0 and "the run's status is killed" in e.err, e.err
        return
    assert_one_error(Result(proc.returncode, out, err), f"interrupted by {signal.Signals(sig).name}", str(run),
                     prefix="semslam: interrupted")
    assert proc.returncode == 128 + sig
    assert (m["status"], m["signal"], m["frames"]) == ("interrupted", signal.Signals(sig).name, n_poses)
    assert len(read_kitti(run / "poses_kitti.txt")) == n_poses == len((run / "timings.csv").read_text().splitlines()) - 1


def test_file_size_limit_mid_run(tmp_path):
    """Real failing writes: RLIMIT_FSIZE (EFBIG once a file passes 64 KB) in a subprocess."""

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))

    proc = run_subprocess(*LONG_RUN, "-n", "300", "-c", write_yaml(tmp_path / "c.yaml", FAST),
                          "-o", tmp_path / "out", preexec_fn=limit)
    out, err = proc.communicate(timeout=300)
    line = assert_one_error(Result(proc.returncode, out, err), "cannot write", "File too large", "partial results in")
    assert proc.returncode == 2, line
    (run,) = assert_files_parse(tmp_path / "out")
    assert len(read_tum(run / "poses_tum.txt")[0]) > 0


# ----------------------------------------------------------------- parsers under hypothesis
_PARSE_SETTINGS = settings(max_examples=60, deadline=None, database=None, derandomize=True,
                           suppress_health_check=[HealthCheck.function_scoped_fixture])
_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                     st.sampled_from(["nan", "inf", "-0", "1e309", "abc", "", "0x10", "1,5"]))
_lines = st.lists(st.lists(_numbers, max_size=14).map(lambda vs: " ".join(map(str, vs))), max_size=6)
_texts = st.one_of(_lines.map("\n".join), st.text(max_size=200), st.binary(max_size=100))


def _put(tmp_path: Path, name: str, content) -> Path:
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8", "surrogatepass"))
    return p


@_PARSE_SETTINGS
@given(content=st.one_of(_texts, _lines.map(lambda ls: "".join(f"P{k % 4}: {line}\n" for k, line in enumerate(ls)))))
def test_calib_parser(tmp_path, content):
    try:
        calib = read_kitti_calib(_put(tmp_path, "calib.txt", content))
    except DatasetError:
        return
    assert all(v.shape == (3, 4) and np.all(np.isfinite(v)) for v in calib.values())


@_PARSE_SETTINGS
@given(content=_texts)
def test_times_parser(tmp_path, content):
    try:
        t = read_times(_put(tmp_path, "times.txt", content))
    except DatasetError:
        return
    assert t.dtype == np.float64


@_PARSE_SETTINGS
@given(content=st.one_of(_texts, st.lists(st.lists(st.floats(-2, 2), min_size=12, max_size=12), max_size=4)
                         .map(lambda rows: "".join(" ".join(map(str, r)) + "\n" for r in rows))))
def test_kitti_poses_parser(tmp_path, content):
    try:
        T = read_kitti_poses(_put(tmp_path, "00.txt", content))
    except DatasetError:
        return
    assert all(is_rotation(P[:3, :3]) and np.all(np.isfinite(P)) for P in T)


@_PARSE_SETTINGS
@given(content=st.one_of(_texts, _lines.map(lambda ls: "".join(f"{k} {line}\n" for k, line in enumerate(ls)))))
def test_tum_trajectory_and_list_parsers(tmp_path, content):
    p = _put(tmp_path, "groundtruth.txt", content)
    try:
        t, T = read_tum_trajectory(p)
        assert np.all(np.diff(t) > 0) and all(is_rotation(P[:3, :3]) for P in T)
    except DatasetError:
        pass
    try:
        t, names = read_tum_list(p)
        assert len(t) == len(names) and np.all(np.diff(t) > 0)
    except DatasetError:
        pass
    try:
        read_tum(p)
    except SemslamError:
        pass


_yaml_values = st.one_of(st.none(), st.booleans(), st.integers(-10**5, 10**5), st.floats(), st.text(max_size=8),
                         st.lists(st.floats(-1, 1), max_size=6))


@_PARSE_SETTINGS
@given(data=st.one_of(st.dictionaries(st.sampled_from([*CAM, "dist", "baseline_m", "skew"]), _yaml_values),
                      st.fixed_dictionaries({k: st.one_of(st.just(v), _yaml_values) for k, v in CAM.items()})),
       raw=st.one_of(st.none(), _texts))
def test_camera_yaml_parser(tmp_path, data, raw):
    p = _put(tmp_path, "cam.yaml", raw if raw is not None else yaml.safe_dump(data))
    try:
        cam = load_camera_yaml(p)
    except DatasetError:
        return
    assert cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0 and np.all(np.isfinite(cam.K))
    assert cam.baseline_m is None or cam.baseline_m > 0


_config_trees = st.recursive(_yaml_values, lambda inner: st.dictionaries(
    st.sampled_from(["dataset", "slam", "depth", "frontend", "output", "min_depth_m", "max_depth_m", "out_dir",
                     "n_frames", "start", "detector", "name", "loops", "encoder", "min_tracked_fraction", "typo"]), inner, max_size=4),
    max_leaves=8)


@_PARSE_SETTINGS
@given(data=_config_trees, raw=st.one_of(st.none(), _texts))
def test_config_parser(tmp_path, data, raw):
    p = _put(tmp_path, "run.yaml", raw if raw is not None else yaml.safe_dump(data))
    try:
        cfg = load_config(p)
    except ConfigError:
        return
    assert cfg.slam.depth.min_depth_m < cfg.slam.depth.max_depth_m


@settings(_PARSE_SETTINGS, max_examples=25)
@given(options=st.dictionaries(st.sampled_from(["n_frames", "width", "height", "seed", "trajectory", "depth_noise_m",
                                                "image_noise", "fps", "color"]), _yaml_values, max_size=3))
def test_loader_options(options):
    """Any option values: a built synthetic scene (not rendered) or a DatasetError, nothing else."""
    try:
        ds = build_dataset("synthetic", None, **options)
    except DatasetError:
        return
    assert len(ds) >= 2 and ds.camera.width >= 16
