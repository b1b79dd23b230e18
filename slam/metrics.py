"""Trajectory files and trajectory metrics: ATE, RPE, KITTI devkit drift.

Every pose is a 4x4 float64 ``T_world_cam`` and a trajectory is ``poses: (N, 4, 4) float64``
with ``timestamps_s: (N,) float64`` seconds. The definitions follow the tools whose numbers people
quote, so a figure from here can be checked with them on the same files:

- association, ATE, RPE: evo 1.38 (``evo_ape`` / ``evo_rpe``; ``sync.associate_trajectories``,
  ``geometry.umeyama_alignment``, ``metrics.APE`` / ``metrics.RPE``),
- drift: the KITTI odometry devkit (``evaluate_odometry.cpp``).

Only numpy and scipy are used; evo itself is needed by the tests only.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from slam.errors import EvaluationError
from slam.files import AppendFile, atomic_write_text

AlignMode = Literal["se3", "sim3", "none"]
DeltaUnit = Literal["frames", "m"]

KITTI_LENGTHS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
"""Segment lengths of the KITTI odometry benchmark (devkit ``lengths[]``)."""

SHORT_LENGTHS_M: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)
"""Shorter segments for sequences too short for the KITTI lengths (e.g. 60-90 m excerpts)."""

_TIME_FMT = "%.9f"
_VALUE_FMT = "%.9f"


def _as_poses(poses: np.ndarray | Sequence[np.ndarray], what: str = "poses") -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise EvaluationError(f"{what} must have shape (N, 4, 4), got {arr.shape}")
    return arr


def _tum_line(t: float, T: np.ndarray) -> str:
    quat_xyzw = Rotation.from_matrix(T[:3, :3]).as_quat()
    values = (*T[:3, 3], *quat_xyzw)
    return (_TIME_FMT % t) + " " + " ".join(_VALUE_FMT % v for v in values) + "\n"


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(_VALUE_FMT % v for v in T[:3, :4].reshape(-1)) + "\n"


def _atomic_write_text(path: Path, text: str) -> None:
    # Write next to the target and rename, so a reader never sees half a file.
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)


def _read_rows(path: Path, n_values: int, kind: str) -> tuple[np.ndarray, list[int]]:
    """The numbers of a whitespace-separated file, '#' lines skipped: (M, n_values), line numbers."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise EvaluationError(f"cannot read {kind} trajectory {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise EvaluationError(f"{path}: not a text file; expected a {kind} trajectory") from None
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        if len(fields) != n_values:
            raise EvaluationError(
                f"{path}:{number}: a {kind} line needs {n_values} numbers, found {len(fields)}"
            )
        try:
            values = [float(v) for v in fields]
        except ValueError as e:
            raise EvaluationError(f"{path}:{number}: not a number in {kind} line ({e})") from e
        if not all(math.isfinite(v) for v in values):
            raise EvaluationError(f"{path}:{number}: non-finite value in {kind} line")
        rows.append(values)
        line_numbers.append(number)
    return np.array(rows, dtype=np.float64).reshape(-1, n_values), line_numbers


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory ("t tx ty tz qx qy qz qw" per line, '#' comment lines).

    Returns ``timestamps_s: (N,) float64`` seconds and ``poses: (N, 4, 4) float64`` T_world_cam.
    Quaternions are normalised, as evo does. Raises EvaluationError naming the file and line for
    a missing file, a wrong number of fields, a non-number or a zero quaternion.
    """
    rows, line_numbers = _read_rows(Path(path), 8, "TUM")
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    bad = np.flatnonzero(norms < 1e-12)
    if bad.size:
        raise EvaluationError(f"{path}:{line_numbers[bad[0]]}: zero quaternion in TUM line")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
        poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), poses


def write_tum(path: str | os.PathLike, timestamps_s: np.ndarray, poses: np.ndarray) -> None:
    """Write a TUM trajectory atomically. timestamps_s: (N,) s; poses: (N, 4, 4) T_world_cam."""
    poses = _as_poses(poses)
    timestamps_s = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    if len(timestamps_s) != len(poses):
        raise EvaluationError(f"{len(timestamps_s)} timestamps for {len(poses)} poses")
    text = "# timestamp tx ty tz qx qy qz qw\n" + "".join(
        _tum_line(t, T) for t, T in zip(timestamps_s, poses)
    )
    _atomic_write_text(Path(path), text)


def read_kitti(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file (12 numbers per line: the top 3x4 of T_world_cam, row-major).

    Returns ``poses: (N, 4, 4) float64``. Raises EvaluationError naming the file and line.
    """
    rows, _ = _read_rows(Path(path), 12, "KITTI")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def write_kitti(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write a KITTI pose file atomically. poses: (N, 4, 4) T_world_cam."""
    poses = _as_poses(poses)
    _atomic_write_text(Path(path), "".join(_kitti_line(T) for T in poses))


class TrajectoryWriter:
    """Writes a growing trajectory to a TUM and a KITTI file as it is estimated.

    ``append`` writes and flushes one line to each file, so a crashed run still leaves readable
    files; ``rewrite`` replaces both atomically (e.g. after a loop closure moved past poses).
    Either path may be None to skip that format. Existing files are truncated on creation.
    """

    def __init__(self, path_tum: str | os.PathLike | None, path_kitti: str | os.PathLike | None):
        self.path_tum = Path(path_tum) if path_tum is not None else None
        self.path_kitti = Path(path_kitti) if path_kitti is not None else None
        self._tum: AppendFile | None = None
        self._kitti: AppendFile | None = None
        self.rewrite(np.zeros(0), np.zeros((0, 4, 4)))

    def append(self, t: float, T_world_cam: np.ndarray) -> None:
        """Add one pose. t: seconds; T_world_cam: (4, 4) float64."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise EvaluationError(f"pose must have shape (4, 4), got {T.shape}")
        if self._tum is not None:
            self._tum.write(_tum_line(float(t), T))
        if self._kitti is not None:
            self._kitti.write(_kitti_line(T))

    def rewrite(self, timestamps_s: np.ndarray, poses: np.ndarray) -> None:
        """Replace both files by this whole trajectory (atomic: tmp file + os.replace)."""
        self.close()
        if self.path_tum is not None:
            write_tum(self.path_tum, timestamps_s, poses)
            self._tum = AppendFile(self.path_tum, "a")
        if self.path_kitti is not None:
            write_kitti(self.path_kitti, poses)
            self._kitti = AppendFile(self.path_kitti, "a")

    def close(self) -> None:
        for f in (self._tum, self._kitti):
            if f is not None:
                f.close()
        self._tum = self._kitti = None

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _match_sorted_or_linear(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_dt_s: float
) -> tuple[list[int], list[int]]:
    """evo ``sync.matching_time_indices``: each stamp of 1 with its nearest of 2 within max_dt_s."""
    idx_1: list[int] = []
    idx_2: list[int] = []
    if len(stamps_2) == 0:
        return idx_1, idx_2
    if not np.all(np.diff(stamps_2) >= 0):
        # evo falls back to a linear search on unsorted stamps; the result is the same argmin.
        for i, stamp in enumerate(stamps_1):
            diffs = np.abs(stamps_2 - stamp)
            j = int(np.argmin(diffs))
            if diffs[j] <= max_dt_s:
                idx_1.append(i)
                idx_2.append(j)
        return idx_1, idx_2

    # Sorted: the neighbours of the insertion point; ties go to the earlier stamp, as in evo.
    n = len(stamps_2)
    upper = np.minimum(np.searchsorted(stamps_2, stamps_1, side="right"), n - 1)
    for i, (stamp, j) in enumerate(zip(stamps_1, upper)):
        if stamp < stamps_2[0] - max_dt_s or stamp > stamps_2[-1] + max_dt_s:
            continue
        diff_ub = stamps_2[j] - stamp
        diff_lb = stamp - stamps_2[j - 1] if j > 0 else math.inf
        if diff_ub <= max_dt_s and diff_ub < diff_lb:
            best = int(j)
        elif diff_lb <= max_dt_s and diff_lb <= diff_ub:
            best = int(j) - 1
        else:
            continue
        idx_1.append(i)
        idx_2.append(best)
    return idx_1, idx_2


def associate(
    t_est: np.ndarray, t_ref: np.ndarray, max_dt_s: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Pair poses by nearest timestamp, exactly as ``evo_ape``/``evo_rpe`` do.

    Same result as ``evo.core.sync.associate_trajectories(traj_ref, traj_est, max_diff=max_dt_s)``:
    every stamp of the trajectory with fewer poses (the estimate on a tie) is matched to the
    nearest stamp of the other one when they are at most ``max_dt_s`` apart. Like evo this does
    not forbid two stamps of the sparser trajectory sharing one partner (only possible when two of
    them lie within ``2 * max_dt_s`` of each other).

    t_est: (N,) float64 seconds; t_ref: (M,) float64 seconds.
    Returns ``idx_est, idx_ref: (K,) int64`` indices into t_est and t_ref, increasing in the
    sparser trajectory. Raises EvaluationError when nothing matches.
    """
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1)
    t_ref = np.asarray(t_ref, dtype=np.float64).reshape(-1)
    est_longer = len(t_est) > len(t_ref)
    if est_longer:
        idx_ref, idx_est = _match_sorted_or_linear(t_ref, t_est, max_dt_s)
    else:
        idx_est, idx_ref = _match_sorted_or_linear(t_est, t_ref, max_dt_s)
    if not idx_est:
        raise EvaluationError(
            f"no matching timestamps between the estimate ({len(t_est)} poses) and the reference "
            f"({len(t_ref)} poses) within {max_dt_s} s"
        )
    return np.asarray(idx_est, dtype=np.int64), np.asarray(idx_ref, dtype=np.int64)


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ~ s * R @ src + t`` (Umeyama, PAMI 1991).

    src, dst: (N, 3) float64 corresponding points (metres, any frames).
    Returns ``R: (3, 3)``, ``t: (3,)`` and ``s`` (1.0 unless with_scale).
    Raises EvaluationError when the points are degenerate (rank of the covariance < 2).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2:
        raise EvaluationError(f"point sets must be equal (N, m) arrays: {src.shape}, {dst.shape}")
    n, m = src.shape
    if n == 0:
        raise EvaluationError("cannot align empty point sets")

    # Means, variance of src and the cross-covariance (eqs. 34-38).
    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    src_c = src - mean_src
    dst_c = dst - mean_dst
    sigma_src = float(np.sum(src_c**2)) / n
    cov = dst_c.T @ src_c / n

    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise EvaluationError("degenerate point set (collinear or too few poses): cannot align")

    # Reflection guard (eq. 43), rotation (eq. 40), scale and translation (eqs. 42, 41).
    S = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        S[m - 1, m - 1] = -1.0
    R = u @ S @ vt
    s = float(np.trace(np.diag(d) @ S) / sigma_src) if with_scale else 1.0
    t = mean_dst - s * (R @ mean_src)
    return R, t, s


def align(
    poses_est: np.ndarray, poses_ref: np.ndarray, mode: AlignMode = "se3"
) -> tuple[np.ndarray, float, np.ndarray]:
    """Align an estimate to a reference by its positions, as ``traj.align`` of evo.

    poses_est, poses_ref: (N, 4, 4) float64 T_world_cam, already associated one to one.
    mode: 'se3' (rotation + translation), 'sim3' (and scale) or 'none'.
    Returns ``aligned: (N, 4, 4)`` with rotation ``R @ R_i`` and position ``s * R @ p_i + t``,
    the scale ``s`` and ``T: (4, 4)`` the similarity ``[[s R, t], [0, 1]]`` acting on positions.
    """
    poses_est = _as_poses(poses_est, "poses_est")
    poses_ref = _as_poses(poses_ref, "poses_ref")
    if len(poses_est) != len(poses_ref):
        raise EvaluationError(f"{len(poses_est)} estimated vs {len(poses_ref)} reference poses")
    if mode == "none":
        return poses_est.copy(), 1.0, np.eye(4)
    if mode not in ("se3", "sim3"):
        raise EvaluationError(f"unknown alignment {mode!r}: use 'se3', 'sim3' or 'none'")
    R, t, s = umeyama_alignment(poses_est[:, :3, 3], poses_ref[:, :3, 3], with_scale=mode == "sim3")
    aligned = poses_est.copy()
    aligned[:, :3, :3] = R @ poses_est[:, :3, :3]
    aligned[:, :3, 3] = s * poses_est[:, :3, 3] @ R.T + t
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return aligned, s, T


_align = align  # ate() has a parameter named like this function


def _stats(errors: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error vector (std is the population std, like np.std)."""
    e = np.asarray(errors, dtype=np.float64)
    return {
        "rmse": float(math.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
    }


def path_length(poses: np.ndarray) -> float:
    """Length of the polyline through the positions, metres. poses: (N, 4, 4) T_world_cam."""
    p = _as_poses(poses)[:, :3, 3]
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def ate(poses_est: np.ndarray, poses_ref: np.ndarray, align: AlignMode = "se3") -> dict[str, float]:
    """Absolute trajectory error of the positions (``evo_ape -r trans_part``, ``-a``/``-as``).

    poses_est, poses_ref: (N, 4, 4) float64 T_world_cam, associated one to one.
    Returns rmse, mean, median, std, min, max (metres) and the alignment ``scale``.
    """
    aligned, s, _ = _align(poses_est, poses_ref, align)
    errors = np.linalg.norm(aligned[:, :3, 3] - poses_ref[:, :3, 3], axis=1)
    return {**_stats(errors), "scale": float(s)}


def _pairs_by_index(n: int, delta: int, all_pairs: bool) -> list[tuple[int, int]]:
    # evo filters.filter_pairs_by_index
    if all_pairs:
        return [(i, i + delta) for i in range(n) if i + delta < n]
    ids = list(range(0, n, delta))
    return list(zip(ids, ids[1:]))


def _pairs_by_path(
    positions: np.ndarray, delta_m: float, tol_m: float, all_pairs: bool
) -> list[tuple[int, int]]:
    # evo filters.filter_pairs_by_path; the same accumulation order, for identical pairs.
    if all_pairs:
        steps = np.linalg.norm(positions[:-1] - positions[1:], axis=1)
        distances = np.concatenate(([0.0], np.cumsum(steps)))
        pairs = []
        for i in range(distances.size - 1):
            from_here = distances[i + 1 :] - distances[i]
            k = int(np.argmin(np.abs(from_here - delta_m)))
            if abs(from_here[k] - delta_m) <= tol_m:
                pairs.append((i, k + i + 1))
        return pairs
    steps = np.linalg.norm(positions[1:] - positions[:-1], axis=1).tolist()
    ids = [0]
    current = 0.0
    for i, step in enumerate(steps, start=1):
        current += step
        if current >= delta_m:
            ids.append(i)
            current = 0.0
    return list(zip(ids, ids[1:]))


def _relative(poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``inv(P_i) @ P_j`` for arrays of index pairs, with the rigid inverse."""
    Ri_T = np.transpose(poses[i, :3, :3], (0, 2, 1))
    rel = np.tile(np.eye(4), (len(i), 1, 1))
    rel[:, :3, :3] = Ri_T @ poses[j, :3, :3]
    rel[:, :3, 3] = np.einsum("nab,nb->na", Ri_T, poses[j, :3, 3] - poses[i, :3, 3])
    return rel


def _rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    # Rotation-vector norm: accurate at small angles, where arccos((tr - 1) / 2) is not.
    return np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=-1)


def _rpe_pairs(
    poses_est: np.ndarray,
    poses_ref: np.ndarray,
    delta: float,
    unit: DeltaUnit,
    all_pairs: bool,
    pairs_from_reference: bool,
    rel_delta_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    if delta <= 0:
        raise EvaluationError(f"RPE delta must be positive, got {delta}")
    if unit == "frames":
        if float(delta) != int(delta):
            raise EvaluationError(f"RPE delta in frames must be an integer, got {delta}")
        pairs = _pairs_by_index(len(poses_est), int(delta), all_pairs)
    elif unit == "m":
        basis = poses_ref if pairs_from_reference else poses_est
        tol_m = float(delta) * rel_delta_tol
        pairs = _pairs_by_path(basis[:, :3, 3], float(delta), tol_m, all_pairs)
    else:
        raise EvaluationError(f"unknown RPE delta unit {unit!r}: use 'frames' or 'm'")
    if not pairs:
        raise EvaluationError(f"RPE delta {delta} {unit} gives no pair on {len(poses_est)} poses")
    i, j = (np.asarray(a, dtype=np.int64) for a in zip(*pairs))
    return i, j


def _rpe_errors(
    poses_est: np.ndarray, poses_ref: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per pair |t(E)| (m) and angle of R(E) (deg) for E = inv(inv(Q_i) Q_j) @ inv(P_i) P_j."""
    n = len(i)
    rel = np.concatenate([_relative(poses_ref, i, j), _relative(poses_est, i, j)])
    E = _relative(rel, np.arange(n), np.arange(n, 2 * n))
    return np.linalg.norm(E[:, :3, 3], axis=1), np.degrees(_rotation_angle_rad(E[:, :3, :3]))


def rpe(
    poses_est: np.ndarray,
    poses_ref: np.ndarray,
    delta: float = 1,
    unit: DeltaUnit = "frames",
    *,
    all_pairs: bool = False,
    pairs_from_reference: bool = False,
    rel_delta_tol: float = 0.1,
) -> dict:
    """Relative pose error, as ``evo_rpe`` (``--delta D --delta_unit f|m``).

    For each pair (i, j) the error is ``E = inv(inv(Q_i) Q_j) @ inv(P_i) P_j`` (Q reference,
    P estimate); ``trans`` is ``|t(E)|`` in metres (``-r trans_part``) and ``rot`` the angle of
    ``R(E)`` in degrees (``-r angle_deg``). Pairs: with unit 'frames', (0, D), (D, 2D), ... (all
    (i, i+D) with all_pairs); with unit 'm', consecutive stretches of at least D metres of path
    (with all_pairs, every i with the pose closest to D metres further, within D*rel_delta_tol).
    The path is measured on the estimate, or on the reference with pairs_from_reference, as evo's
    ``--pairs_from_reference``.

    poses_est, poses_ref: (N, 4, 4) float64 T_world_cam, associated one to one.
    Returns ``{"trans": stats (m), "rot": stats (deg), "n_pairs": int}``; stats are rmse, mean,
    median, std, min, max. Raises EvaluationError when no pair exists.
    """
    poses_est = _as_poses(poses_est, "poses_est")
    poses_ref = _as_poses(poses_ref, "poses_ref")
    if len(poses_est) != len(poses_ref):
        raise EvaluationError(f"{len(poses_est)} estimated vs {len(poses_ref)} reference poses")
    i, j = _rpe_pairs(
        poses_est, poses_ref, delta, unit, all_pairs, pairs_from_reference, rel_delta_tol
    )
    trans, rot_deg = _rpe_errors(poses_est, poses_ref, i, j)
    return {"trans": _stats(trans), "rot": _stats(rot_deg), "n_pairs": int(len(i))}


def rpe_percent_over_distance(
    poses_est: np.ndarray, poses_ref: np.ndarray, delta_m: float = 10.0
) -> dict | None:
    """Relative translation error per distance travelled, percent.

    Pairs are consecutive stretches of at least ``delta_m`` of reference path (evo's
    ``filter_pairs_by_path`` on the reference, i.e. ``evo_rpe --delta 10 --delta_unit m
    --pairs_from_reference``); each error is that RPE's ``|t(E)|`` divided by the reference path
    length of its stretch (at least delta_m), times 100.
    Returns stats in percent (rmse, mean, median, std, min, max) and ``n_pairs``, or None when
    the reference path is shorter than delta_m.
    """
    poses_est = _as_poses(poses_est, "poses_est")
    poses_ref = _as_poses(poses_ref, "poses_ref")
    if len(poses_est) != len(poses_ref):
        raise EvaluationError(f"{len(poses_est)} estimated vs {len(poses_ref)} reference poses")
    if len(poses_ref) < 2 or path_length(poses_ref) < delta_m:
        return None
    i, j = _rpe_pairs(poses_est, poses_ref, delta_m, "m", False, True, 0.0)
    trans, _ = _rpe_errors(poses_est, poses_ref, i, j)
    dist = _trajectory_distances(poses_ref)
    percent = 100.0 * trans / (dist[j] - dist[i])
    return {**_stats(percent), "n_pairs": int(len(i))}


def _trajectory_distances(poses: np.ndarray) -> np.ndarray:
    # devkit trajectoryDistances: cumulative path length at each frame, metres.
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(steps)))


def kitti_drift(
    poses_est: np.ndarray,
    poses_ref: np.ndarray,
    lengths: Sequence[float] = KITTI_LENGTHS_M,
    step: int = 10,
) -> dict:
    """KITTI odometry devkit drift (``evaluate_odometry.cpp``, ``calcSequenceErrors``).

    From every ``step``-th frame and for each length L, the segment ends at the first frame whose
    reference path distance exceeds the start's by more than L. Its error is
    ``inv(inv(P_i) P_j) @ inv(Q_i) Q_j``; t_err = |t| / L, r_err = angle / L. Errors of all
    segments of all lengths are averaged, as the devkit's ``saveStats``.

    poses_est, poses_ref: (N, 4, 4) float64 T_world_cam, frame i of one matching frame i of the
    other (no alignment is needed: relative poses ignore the world frame).
    Returns ``t_rel_percent`` (mean t_err * 100), ``r_rel_deg_per_100m`` (mean r_err in deg/m
    * 100), ``n_segments`` and ``lengths_m``; the two errors are None when no segment fits.
    """
    poses_est = _as_poses(poses_est, "poses_est")
    poses_ref = _as_poses(poses_ref, "poses_ref")
    if len(poses_est) != len(poses_ref):
        raise EvaluationError(f"{len(poses_est)} estimated vs {len(poses_ref)} reference poses")
    if step < 1:
        raise EvaluationError(f"step must be at least 1 frame, got {step}")
    dist = _trajectory_distances(poses_ref)

    # lastFrameFromSegmentLength for every start and length at once: first j with dist > start + L.
    firsts = np.arange(0, len(poses_ref), step)
    starts, ends, seg_lengths = [], [], []
    for length in lengths:
        last = np.searchsorted(dist, dist[firsts] + length, side="right")
        ok = last < len(dist)
        starts.append(firsts[ok])
        ends.append(last[ok])
        seg_lengths.append(np.full(int(ok.sum()), float(length)))
    i = np.concatenate(starts).astype(np.int64)
    j = np.concatenate(ends).astype(np.int64)
    L = np.concatenate(seg_lengths)
    out = {"n_segments": int(len(i)), "lengths_m": [float(x) for x in lengths]}
    if len(i) == 0:
        return {"t_rel_percent": None, "r_rel_deg_per_100m": None, **out}

    # The devkit inverts with a general matrix inverse (Matrix::inv), not the rigid R^T: KITTI
    # files hold rotations orthonormal to ~1e-6 only, so this matters in the 8th digit.
    inv_ref, inv_est = np.linalg.inv(poses_ref), np.linalg.inv(poses_est)
    delta_ref = inv_ref[i] @ poses_ref[j]
    delta_est = inv_est[i] @ poses_est[j]
    err = np.linalg.inv(delta_est) @ delta_ref
    t_err = np.linalg.norm(err[:, :3, 3], axis=1) / L
    r_err = _rotation_angle_rad(err[:, :3, :3]) / L
    return {
        "t_rel_percent": float(np.mean(t_err) * 100.0),
        "r_rel_deg_per_100m": float(np.degrees(np.mean(r_err)) * 100.0),
        **out,
    }


def evaluate(
    t_est: np.ndarray,
    poses_est: np.ndarray,
    t_ref: np.ndarray,
    poses_ref: np.ndarray,
    max_dt_s: float = 0.01,
) -> dict:
    """Every trajectory figure of "How we measure", as a JSON-serialisable dict.

    t_est: (N,) s, poses_est: (N, 4, 4) T_world_cam estimate; t_ref: (M,) s, poses_ref: (M, 4, 4)
    reference. Poses are associated by timestamp (``associate``), then:

    - ``n_matched``, ``path_length_m`` (matched reference), ``path_length_est_m``,
    - ``ate_se3``, ``ate_sim3``: ATE stats in metres with ``scale`` (= ``evo_ape -a`` / ``-as``),
    - ``rpe_trans`` (m), ``rpe_rot`` (deg): RPE stats for delta 1 frame (= ``evo_rpe``), and
      ``rpe_n_pairs``,
    - ``rpe_trans_10m_percent``: ``rpe_percent_over_distance`` over 10 m, or None when shorter,
    - ``kitti_drift``: devkit drift over 100..800 m; ``kitti_drift_short``: over 10..50 m (values
      None when the path is too short; each says its ``lengths_m`` and ``n_segments``).

    RPE and drift use the estimate's own scale (no Sim(3) correction), like evo_rpe without -s
    and the devkit. Raises EvaluationError when fewer than 3 poses match.
    """
    poses_est = _as_poses(poses_est, "poses_est")
    poses_ref = _as_poses(poses_ref, "poses_ref")
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1)
    t_ref = np.asarray(t_ref, dtype=np.float64).reshape(-1)
    if len(t_est) != len(poses_est) or len(t_ref) != len(poses_ref):
        raise EvaluationError("each trajectory needs one timestamp per pose")
    idx_est, idx_ref = associate(t_est, t_ref, max_dt_s)
    if len(idx_est) < 3:
        raise EvaluationError(f"only {len(idx_est)} poses matched in time: need at least 3")
    est = poses_est[idx_est]
    ref = poses_ref[idx_ref]

    rpe_1 = rpe(est, ref, 1, "frames")
    return {
        "n_matched": int(len(idx_est)),
        "max_dt_s": float(max_dt_s),
        "path_length_m": path_length(ref),
        "path_length_est_m": path_length(est),
        "ate_se3": ate(est, ref, align="se3"),
        "ate_sim3": ate(est, ref, align="sim3"),
        "rpe_trans": rpe_1["trans"],
        "rpe_rot": rpe_1["rot"],
        "rpe_n_pairs": int(rpe_1["n_pairs"]),
        "rpe_trans_10m_percent": rpe_percent_over_distance(est, ref, 10.0),
        "kitti_drift": kitti_drift(est, ref, KITTI_LENGTHS_M),
        "kitti_drift_short": kitti_drift(est, ref, SHORT_LENGTHS_M),
    }
