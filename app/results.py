"""The results folder of one run, written as the run goes.

``<out_dir>/<dataset>-<sequence>/<YYYY-mm-dd_HH-MM-SS>/`` with a ``latest`` link beside it:

- ``config.yaml``        resolved configuration
- ``poses_tum.txt``      every frame, TUM format (timestamp tx ty tz qx qy qz qw), appended per frame
- ``poses_kitti.txt``    every frame, KITTI format (3x4 row-major), appended per frame
- ``gt_tum.txt`` / ``gt_kitti.txt``  ground truth of the processed frames, when the dataset has it
- ``keyframes.csv``      keyframe id, frame index, timestamp, pose (tx ty tz qx qy qz qw)
- ``timings.csv``        per frame: state, matches, inliers, keyframe id, milliseconds per module
- ``map_points.npz``     xyz (M, 3) float64 world metres, rgb (M, 3) uint8, ref_kf (M,), rewritten periodically
- ``loops.csv``          every loop proposal and its fate (accepted, or rejected with reason and figures)
- ``metrics.json``       evaluation against ground truth, at the end
- ``semslam.log``        the log
After loop closures the pose files are rewritten with the corrected poses at the end of the run.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam.metrics import TrajectoryWriter, write_kitti, write_tum

KEYFRAME_COLUMNS = ["kf_id", "frame_index", "timestamp_s", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
TIMING_COLUMNS = ["depth", "features", "matching", "pnp", "refine", "relocalize", "mapping"]


def make_run_dir(out_root: str | Path, dataset: str, sequence: str | None) -> Path:
    """Create a fresh timestamped run folder and point ``latest`` at it."""
    name = f"{dataset}-{sequence}" if sequence else dataset
    parent = Path(out_root) / name.replace("/", "_")
    stamp = dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    run = parent / stamp
    k = 1
    while run.exists():
        run = parent / f"{stamp}_{k}"
        k += 1
    run.mkdir(parents=True)
    latest = parent / "latest"
    if latest.is_symlink() or latest.exists():
        latest.unlink()
    latest.symlink_to(run.name)
    return run


def pose_to_tum_fields(T: np.ndarray) -> list[float]:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
    return [*T[:3, 3].tolist(), *q.tolist()]


def _keyframe_row(kf) -> list:
    return [kf.id, kf.frame_index, f"{kf.timestamp_s:.9f}", *[f"{v:.9f}" for v in pose_to_tum_fields(kf.T_world_cam)]]


class ResultsWriter:
    """Appends per-frame results to the run folder and flushes them, so a crash leaves readable files."""

    def __init__(self, run_dir: Path):
        self.dir = Path(run_dir)
        self.poses = TrajectoryWriter(self.dir / "poses_tum.txt", self.dir / "poses_kitti.txt")
        self._kf_file = open(self.dir / "keyframes.csv", "w", newline="")
        self._kf = csv.writer(self._kf_file)
        self._kf.writerow(KEYFRAME_COLUMNS)
        self._t_file = open(self.dir / "timings.csv", "w", newline="")
        self._t = csv.writer(self._t_file)
        self._t.writerow(["frame_index", "state", "n_matches", "n_inliers", "keyframe_id", *[f"{c}_ms" for c in TIMING_COLUMNS], "other_ms", "total_ms"])
        self._loops = None
        self._loops_file = None
        self._log_handler = logging.FileHandler(self.dir / "semslam.log")
        self._log_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logging.getLogger().addHandler(self._log_handler)
        self._log_handler.setLevel(logging.INFO)
        if logging.getLogger().getEffectiveLevel() > logging.INFO:
            logging.getLogger().setLevel(logging.INFO)

    def write_config(self, text: str) -> None:
        (self.dir / "config.yaml").write_text(text)

    def write_gt(self, timestamps_s: np.ndarray, poses: np.ndarray) -> None:
        write_tum(self.dir / "gt_tum.txt", timestamps_s, poses)
        write_kitti(self.dir / "gt_kitti.txt", poses)

    def frame(self, result, total_ms: float) -> None:
        self.poses.append(result.timestamp_s, result.T_world_cam)
        t = result.timings_ms
        known = [t.get(c, 0.0) for c in TIMING_COLUMNS]
        other = sum(v for k, v in t.items() if k not in TIMING_COLUMNS)
        self._t.writerow([result.index, result.state, result.n_matches, result.n_inliers,
                          "" if result.keyframe_id is None else result.keyframe_id,
                          *[f"{v:.3f}" for v in known], f"{other:.3f}", f"{total_ms:.3f}"])
        self._t_file.flush()

    def keyframe(self, kf) -> None:
        self._kf.writerow(_keyframe_row(kf))
        self._kf_file.flush()

    def rewrite_keyframes(self, keyframes) -> None:
        tmp = self.dir / "keyframes.csv.tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(KEYFRAME_COLUMNS)
            w.writerows(_keyframe_row(kf) for kf in keyframes)
        self._kf_file.close()
        os.replace(tmp, self.dir / "keyframes.csv")
        self._kf_file = open(self.dir / "keyframes.csv", "a", newline="")
        self._kf = csv.writer(self._kf_file)

    def map_points(self, mp) -> None:
        """Atomically (re)write the live map points."""
        alive = mp.alive
        tmp = self.dir / "map_points.tmp.npz"
        np.savez(tmp, xyz=mp.xyz[alive], rgb=mp.color[alive], ref_kf=mp.ref_kf[alive], point_id=np.nonzero(alive)[0])
        os.replace(tmp, self.dir / "map_points.npz")

    def loop(self, row: dict) -> None:
        """Append one loop proposal and its fate to ``loops.csv``."""
        from slam.loop_closing import LOOP_RECORD_FIELDS

        if self._loops is None:
            self._loops_file = open(self.dir / "loops.csv", "w", newline="")
            self._loops = csv.DictWriter(self._loops_file, fieldnames=list(LOOP_RECORD_FIELDS), extrasaction="ignore")
            self._loops.writeheader()
        self._loops.writerow(row)
        self._loops_file.flush()

    def metrics(self, metrics: dict) -> None:
        tmp = self.dir / "metrics.json.tmp"
        tmp.write_text(json.dumps(metrics, indent=2))
        os.replace(tmp, self.dir / "metrics.json")

    def close(self) -> None:
        self.poses.close()
        self._kf_file.close()
        self._t_file.close()
        if self._loops_file is not None:
            self._loops_file.close()
        logging.getLogger().removeHandler(self._log_handler)
        self._log_handler.close()
