"""Trajectory files in the three formats evo reads, and evaluation of one file against another.

- ``tum``: ``timestamp tx ty tz qx qy qz qw`` per line (``slam.metrics.read_tum``),
- ``kitti``: 12 values per line, the first three rows of T_world_cam, no timestamps,
- ``euroc``: the ground-truth CSV of EuRoC (``state_groundtruth_estimate0/data.csv``):
  ``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...`` (extra columns ignored).

``read_trajectory`` detects the format from the file (``auto``). A KITTI file has no timestamps:
paired with a timed file of the same length it takes that file's stamps (evo pairs KITTI files by
index the same way); two KITTI files get the frame index as their time.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np

from slam.errors import DatasetError, EvaluationError
from slam.metrics import AlignMode, _rpe_errors, align, associate, ate, evaluate, read_kitti, read_tum

TrajectoryFormat = Literal["auto", "tum", "kitti", "euroc"]
FORMATS = ("tum", "kitti", "euroc")


def detect_format(path: str | os.PathLike) -> str:
    """'tum', 'kitti' or 'euroc' from the first data line of ``path`` (commas: euroc; 8 values: tum; 12: kitti)."""
    p = Path(path)
    if not p.is_file():
        raise EvaluationError(f"{p}: trajectory file not found")
    try:
        lines = p.read_text().splitlines()
    except UnicodeDecodeError:
        raise EvaluationError(f"{p}: not a text file; expected a TUM, KITTI or EuRoC trajectory") from None
    for line in lines:
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if "," in s:
            return "euroc"
        n = len(s.split())
        if n == 8:
            return "tum"
        if n == 12:
            return "kitti"
        raise EvaluationError(f"{p}: first data line has {n} values; expected 8 (TUM), 12 (KITTI) or a EuRoC CSV")
    raise EvaluationError(f"{p}: no poses in the file")


def read_euroc(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC CSV -> (timestamps_s (N,) float64, poses (N, 4, 4) float64 T_world_body): the EuRoC
    loader's reader (``read_asl_groundtruth``), its errors as ``EvaluationError``."""
    from slam.datasets.euroc import read_asl_groundtruth

    try:
        return read_asl_groundtruth(Path(path))
    except DatasetError as e:
        raise EvaluationError(str(e)) from None


def read_trajectory(path: str | os.PathLike, fmt: TrajectoryFormat = "auto") -> tuple[np.ndarray | None, np.ndarray, str]:
    """(timestamps_s (N,) float64 or None for KITTI, poses (N, 4, 4) float64, the format read)."""
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "tum":
        t, P = read_tum(path)
        return t, P, fmt
    if fmt == "kitti":
        return None, read_kitti(path), fmt
    if fmt == "euroc":
        t, P = read_euroc(path)
        return t, P, fmt
    raise EvaluationError(f"unknown trajectory format {fmt!r}; expected one of auto, {', '.join(FORMATS)}")


def _timed(t_est, P_est, t_ref, P_ref, est_name: str, ref_name: str):
    """Give a KITTI side the other side's stamps (equal lengths) or both the frame index."""
    if t_est is None and t_ref is None:
        if len(P_est) != len(P_ref):
            raise EvaluationError(f"{est_name} ({len(P_est)} poses) and {ref_name} ({len(P_ref)} poses): "
                                  "KITTI files are paired by line and need the same length")
        t = np.arange(len(P_est), dtype=np.float64)
        return t, t.copy()
    for t_missing, P_missing, name, t_other, P_other in ((t_est, P_est, est_name, t_ref, P_ref), (t_ref, P_ref, ref_name, t_est, P_est)):
        if t_missing is None and len(P_missing) != len(P_other):
            raise EvaluationError(f"{name}: a KITTI file has no timestamps and {len(P_missing)} poses against "
                                  f"{len(P_other)}; give a TUM or EuRoC file for one side")
    return (t_est if t_est is not None else t_ref.copy()), (t_ref if t_ref is not None else t_est.copy())


def evaluate_files(est: str | os.PathLike, ref: str | os.PathLike, est_format: TrajectoryFormat = "auto",
                   ref_format: TrajectoryFormat = "auto", align_mode: AlignMode = "se3", max_dt_s: float = 0.01) -> dict:
    """``slam.metrics.evaluate`` of an estimate file against a reference file, any two formats.

    Adds ``ate`` (the ATE under ``align_mode``, the headline figure, like ``evo_ape -a``/``-as``/none),
    ``align``, ``est``/``ref`` (paths) and ``est_format``/``ref_format``.
    """
    t_e, P_e, fe = read_trajectory(est, est_format)
    t_r, P_r, fr = read_trajectory(ref, ref_format)
    t_e, t_r = _timed(t_e, P_e, t_r, P_r, str(est), str(ref))
    m = evaluate(t_e, P_e, t_r, P_r, max_dt_s=max_dt_s)
    if align_mode not in ("se3", "sim3", "none"):
        raise EvaluationError(f"unknown alignment {align_mode!r}: use se3, sim3 or none")
    i_e, i_r = associate(t_e, t_r, max_dt_s)
    m["ate"] = m[f"ate_{align_mode}"] if align_mode != "none" else ate(P_e[i_e], P_r[i_r], "none")
    m.update(align=align_mode, est=str(est), ref=str(ref), est_format=fe, ref_format=fr)
    return m


def aligned_pair(est: str | os.PathLike, ref: str | os.PathLike, est_format: TrajectoryFormat = "auto",
                 ref_format: TrajectoryFormat = "auto", align_mode: AlignMode = "se3", max_dt_s: float = 0.01) -> dict:
    """The associated, aligned poses for plots.

    Returns ``t`` (K,) s (the estimate's stamps), ``est`` and ``ref`` (K, 4, 4) T_world_cam with the
    estimate aligned, ``ape_m`` (K,) position error after alignment, ``rpe_trans_m`` (K-1,) RPE over
    one frame on the unaligned estimate (the figure ``evaluate`` reports), ``T_align`` (4, 4) the
    similarity applied to the estimate, ``scale``, ``align``, ``t_unit`` ('s', or 'frame' when neither
    file has timestamps).
    """
    t_e, P_e, _ = read_trajectory(est, est_format)
    t_r, P_r, _ = read_trajectory(ref, ref_format)
    t_unit = "frame" if t_e is None and t_r is None else "s"
    t_e, t_r = _timed(t_e, P_e, t_r, P_r, str(est), str(ref))
    i_e, i_r = associate(t_e, t_r, max_dt_s)
    if len(i_e) < 3:
        raise EvaluationError(f"only {len(i_e)} poses matched in time: need at least 3")
    aligned, s, T = align(P_e[i_e], P_r[i_r], align_mode)
    ref_m = P_r[i_r]
    k = np.arange(len(i_e) - 1)
    rpe_t, _ = _rpe_errors(P_e[i_e], ref_m, k, k + 1)
    return {"t": t_e[i_e], "est": aligned, "ref": ref_m, "ape_m": np.linalg.norm(aligned[:, :3, 3] - ref_m[:, :3, 3], axis=1),
            "rpe_trans_m": rpe_t, "T_align": T, "scale": float(s), "align": align_mode, "t_unit": t_unit}
