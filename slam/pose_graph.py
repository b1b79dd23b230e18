"""The keyframe pose graph (GTSAM): odometry factors, robust loop factors, incremental solving.

Variables are keyframe poses: ``Pose3`` in SE(3) mode (metric depth: stereo, sensor) or
``Similarity3`` in Sim(3) mode (learned depth whose scale drifts). A prior holds the first
keyframe; each later keyframe is tied to the one before it by an odometry factor (the relative
pose that tracking measured) and may be tied to older keyframes by loop factors, which carry a
robust kernel (Cauchy or Huber). Keyframes are added to ISAM2 one at a time; a loop triggers a
full Levenberg-Marquardt re-solve of the whole graph, after which every loop whose residual fails
a chi-square test is removed, the worst first, and the graph is solved again.

This is the only module of semslam that imports gtsam. Poses are 4x4 float64: ``T_world_kf``
rigid (rotation, camera centre), and in Sim(3) mode ``S_world_kf = [[s R, t], [0, 1]]`` mapping a
keyframe's own (depth-scaled) camera coordinates into the world, ``p_world = s R p_kf + t``.
Relative measurements are ``T_i_j = T_world_i^-1 T_world_j`` (``S_i_j`` likewise). Tangent
vectors and information matrices follow GTSAM's order: rotation first (rad), then translation
(metres), then, in Sim(3), log scale.

g2o files (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``) are read and written here with our own parser:
g2o orders an edge's 21 upper-triangular information entries translation first, GTSAM rotation
first, and the two are permuted on the way in and out. (``gtsam.readG2o`` of GTSAM 4.3 permutes
them correctly too, off-diagonal blocks included, and the tests check that both agree; our parser
also keeps non-contiguous vertex ids, skips ``PARAMS_SE3OFFSET`` and tells odometry from loops.)
Like GTSAM and Ceres, the rotation block is taken as information on the rotation angle vector
(g2o itself applies it to the quaternion's vector part, about half the angle).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Literal, Sequence

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation
from scipy.stats import chi2 as _chi2

from slam.errors import PoseGraphError

log = logging.getLogger(__name__)

GraphMode = Literal["se3", "sim3"]


class PoseGraphConfig(BaseModel):
    """Noise, robust kernel, solver and loop-pruning settings of the pose graph."""

    model_config = ConfigDict(extra="forbid")

    mode: GraphMode = "se3"
    """se3: Pose3 variables (metric depth: stereo, sensor); sim3: Similarity3 variables (learned depth, scale drifts)."""
    odom_sigma_rot_rad: float = Field(0.005, gt=0)
    """Odometry factor: rotation noise per keyframe step, radians (each axis), plus the per-metre part.
    The loop gate trusts these sigmas: they must cover the real drift, systematic parts included."""
    odom_sigma_trans_m: float = Field(0.02, gt=0)
    """Odometry factor: translation noise per keyframe step, metres (each axis), plus the per-metre part."""
    odom_trans_fraction: float = Field(0.02, ge=0)
    """Odometry factor: translation noise added per metre travelled between the keyframes (0.02 = 2 %)."""
    odom_rot_rad_per_m: float = Field(3e-4, ge=0)
    """Odometry factor: rotation noise added per metre travelled, radians (3e-4 ~ 0.017 deg/m)."""
    odom_sigma_scale: float = Field(0.03, gt=0)
    """Odometry factor, sim3 mode: log-scale noise per keyframe step (0.03 = 3 %; learned depth drifts)."""
    loop_sigma_rot_rad: float = Field(0.01, gt=0)
    """Loop factor: rotation noise, radians (each axis)."""
    loop_sigma_trans_m: float = Field(0.05, gt=0)
    """Loop factor: translation noise, metres (each axis)."""
    loop_sigma_scale: float = Field(0.02, gt=0)
    """Loop factor, sim3 mode: log-scale noise."""
    prior_sigma: float = Field(1e-4, gt=0)
    """Prior on the first keyframe (every tangent dimension): it fixes the gauge (and, in sim3, the scale)."""
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    """M-estimator of the loop factors (odometry factors are plain Gaussian)."""
    robust_param: float = Field(3.0, gt=0)
    """Kernel width in units of the whitened residual norm (a loop at its sigmas has norm ~ sqrt(dof) ~ 2.5)."""
    loop_chi2_quantile: float = Field(0.999, gt=0, lt=1)
    """After optimisation a loop whose Gaussian chi-square exceeds this quantile (6 dof, 7 in sim3) is pruned."""
    prune_loops: bool = True
    """Remove inconsistent loops after each full solve (chi-square test above)."""
    graduated_widths: tuple[float, ...] = (1000.0, 100.0, 10.0)
    """Kernel-width multipliers of the warm-up solves when a new loop disagrees with the estimate (empty: none)."""
    max_prune_rounds: int = Field(20, ge=1)
    """At most this many remove-worst-and-re-solve rounds per optimisation; then all failing loops go at once."""
    lm_max_iterations: int = Field(100, ge=1)
    """Levenberg-Marquardt iteration cap of a full re-solve."""
    gate_max_iterations: int = Field(20, ge=1)
    """Iteration cap of the least-squares trial solve that gates a new loop (an unconverged trial
    overstates the chi-square rise, so it errs toward rejecting)."""
    lm_relative_error_tol: float = Field(1e-6, gt=0)
    """Levenberg-Marquardt stops when the error decreases by less than this fraction."""
    isam_relinearize_threshold: float = Field(0.01, gt=0)
    """ISAM2 relinearises a variable whose update exceeds this (tangent norm)."""

    @property
    def dof(self) -> int:
        """Tangent dimension of a variable: 6 (se3) or 7 (sim3)."""
        return 7 if self.mode == "sim3" else 6

    @property
    def loop_chi2_threshold(self) -> float:
        """Chi-square threshold of the loop pruning test."""
        return float(_chi2.ppf(self.loop_chi2_quantile, self.dof))


@dataclass
class Edge:
    """A relative-pose factor between keyframes ``i`` and ``j``.

    T_i_j: (4, 4) float64 measurement (``[[s R, t], [0, 1]]`` in sim3). sqrt_info: (d, d) upper
    triangular square-root information, GTSAM tangent order (chi2 = |sqrt_info @ e|^2). kind:
    "odometry" or "loop". For loops: active (False once pruned), chi2 after the last solve, and
    why it was pruned.
    """

    index: int
    i: int
    j: int
    T_i_j: np.ndarray
    sqrt_info: np.ndarray
    kind: str
    active: bool = True
    chi2: float = float("nan")
    pruned_reason: str | None = None
    factor: object = field(default=None, repr=False)


@dataclass
class OptimizeResult:
    """What one full re-solve did: errors (GTSAM's 0.5 sum of robust costs), LM iterations, pruned loop indices."""

    error_before: float
    error_after: float
    iterations: int
    time_ms: float
    pruned: list[int]
    n_active_loops: int


# ----------------------------------------------------------------- conversions


def _rigid_parts(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(R (3, 3), t (3,), s) of a 4x4 similarity ``[[s R, t], [0, 1]]`` (s = 1 for a rigid one)."""
    A = np.asarray(T, np.float64)[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    if not s > 0:
        raise PoseGraphError(f"pose has a non-positive determinant ({s ** 3:.3g}): not a rotation")
    return A / s, np.asarray(T, np.float64)[:3, 3].copy(), s


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def to_gtsam(T: np.ndarray, mode: GraphMode):
    """4x4 float64 pose or similarity -> ``gtsam.Pose3`` / ``gtsam.Similarity3``.

    GTSAM's ``Similarity3(R, t_g, s)`` maps p to ``s (R p + t_g)``, so ``t_g = t / s``.
    """
    R, t, s = _rigid_parts(T)
    R = _orthonormal(R)
    if mode == "se3":
        return gtsam.Pose3(gtsam.Rot3(R), t)
    return gtsam.Similarity3(gtsam.Rot3(R), t / s, s)


def from_gtsam(x) -> np.ndarray:
    """``gtsam.Pose3`` / ``gtsam.Similarity3`` -> 4x4 float64 (``[[s R, t], [0, 1]]`` for Sim(3))."""
    if isinstance(x, gtsam.Pose3):
        return np.asarray(x.matrix(), np.float64).copy()
    s = float(x.scale())
    T = np.eye(4)
    T[:3, :3] = s * np.asarray(x.rotation().matrix())
    T[:3, 3] = s * np.asarray(x.translation())
    return T


def rigid(S: np.ndarray) -> np.ndarray:
    """The rigid pose (rotation, position) of a similarity (4, 4): ``[[R, t], [0, 1]]``."""
    R, t, _ = _rigid_parts(S)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def similarity(T: np.ndarray, s: float) -> np.ndarray:
    """``[[s R, t], [0, 1]]`` from a rigid pose (4, 4) and a scale."""
    S = np.array(T, np.float64)
    S[:3, :3] *= s
    return S


def inv_sim(S: np.ndarray) -> np.ndarray:
    """Inverse of a similarity or rigid transform (4, 4)."""
    R, t, s = _rigid_parts(S)
    out = np.eye(4)
    out[:3, :3] = R.T / s
    out[:3, 3] = -(R.T @ t) / s
    return out


def _gaussian(sqrt_info: np.ndarray):
    if np.allclose(sqrt_info, np.diag(np.diag(sqrt_info))):
        return gtsam.noiseModel.Diagonal.Sigmas(1.0 / np.diag(sqrt_info))
    return gtsam.noiseModel.Gaussian.SqrtInformation(sqrt_info)


def sqrt_information(information: np.ndarray | None = None, sigmas: Sequence[float] | None = None) -> np.ndarray:
    """Upper-triangular square-root information (d, d) from an information matrix (d, d) or per-dimension sigmas (d,)."""
    if information is not None:
        info = np.asarray(information, np.float64)
        info = 0.5 * (info + info.T)
        try:
            return np.linalg.cholesky(info).T
        except np.linalg.LinAlgError:
            raise PoseGraphError("information matrix is not positive definite") from None
    if sigmas is None:
        raise PoseGraphError("give an information matrix or sigmas")
    sig = np.asarray(sigmas, np.float64)
    if np.any(~(sig > 0)):
        raise PoseGraphError(f"sigmas must be positive, got {sig}")
    return np.diag(1.0 / sig)


# ----------------------------------------------------------------- the graph


class PoseGraph:
    """Keyframe pose graph with ISAM2 increments and LM re-solves with loop pruning (module docstring).

    Keyframe ids are any distinct ints (they are the GTSAM keys). Typical use::

        graph = PoseGraph(PoseGraphConfig(mode="sim3"))
        graph.add_keyframe(0, T_world_kf0)                 # prior
        graph.add_keyframe(1, T_world_kf1, T_prev_kf=T_0_1)  # odometry, ISAM2 update
        graph.add_loop(0, 57, S_0_57)                      # LM re-solve + pruning
        graph.poses()                                      # {id: T_world_kf (4, 4)}
    """

    def __init__(self, cfg: PoseGraphConfig | None = None):
        self.cfg = cfg or PoseGraphConfig()
        self.mode: GraphMode = self.cfg.mode
        self.edges: list[Edge] = []
        self._ids: list[int] = []
        self._id_set: set[int] = set()
        self._priors: list[tuple[int, object]] = []
        self._values = gtsam.Values()
        self._isam: gtsam.ISAM2 | None = None
        self._isam_in_sync = False
        self._estimate_stale = False
        self._n_solved_edges = 0
        self.last_result: OptimizeResult | None = None

    # ------------------------------------------------------------- building
    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, kf_id: int) -> bool:
        return int(kf_id) in self._id_set

    @property
    def keyframe_ids(self) -> list[int]:
        return list(self._ids)

    @property
    def loops(self) -> list[Edge]:
        """All loop edges ever added, pruned ones included (``active`` False)."""
        return [e for e in self.edges if e.kind == "loop"]

    @property
    def active_loops(self) -> list[Edge]:
        return [e for e in self.edges if e.kind == "loop" and e.active]

    def add_keyframe(self, kf_id: int, T_world_kf: np.ndarray, T_prev_kf: np.ndarray | None = None,
                     prev_id: int | None = None, information: np.ndarray | None = None,
                     sigmas: Sequence[float] | None = None, anchor: bool = False) -> np.ndarray:
        """Add a keyframe; the first one gets the prior, later ones an odometry factor; ISAM2 update.

        T_world_kf: (4, 4) float64 initial guess (rigid, or a similarity in sim3 mode); used only
        for the first keyframe and when ``T_prev_kf`` is None. T_prev_kf: (4, 4) odometry
        measurement ``T_prev_kf = T_world_prev^-1 T_world_kf`` (a similarity in sim3, scale 1 when
        tracking keeps the scale); None derives it from the current estimate of the previous
        keyframe and ``T_world_kf``. prev_id: the keyframe it is measured from (default: the last
        added). information (d, d) or sigmas (d,) override the configured odometry noise.
        anchor: start a new connected component (a new map of an atlas) held by its own prior.
        Returns the keyframe's estimate (4, 4) after the update.
        """
        kf_id = int(kf_id)
        if kf_id in self._id_set:
            raise PoseGraphError(f"keyframe {kf_id} is already in the graph")
        T_world_kf = np.asarray(T_world_kf, np.float64)
        if not self._ids or anchor:
            self._add_prior(kf_id, T_world_kf)
            self._append_id(kf_id)
            self._incremental([self._priors[-1][1]], [(kf_id, T_world_kf)])
            return self.similarity(kf_id)
        prev = int(self._ids[-1] if prev_id is None else prev_id)
        if prev not in self._id_set:
            raise PoseGraphError(f"keyframe {kf_id}: previous keyframe {prev} is not in the graph")
        S_world_prev = self.similarity(prev)
        if T_prev_kf is None:
            T_prev_kf = inv_sim(S_world_prev) @ T_world_kf
        T_prev_kf = np.asarray(T_prev_kf, np.float64)
        if self.mode == "se3":
            T_prev_kf = rigid(T_prev_kf)
        init = S_world_prev @ T_prev_kf
        if sigmas is None and information is None:
            sigmas = self._odom_sigmas(float(np.linalg.norm(T_prev_kf[:3, 3])))
        edge = self._add_edge(prev, kf_id, T_prev_kf, sqrt_information(information, sigmas), "odometry")
        self._append_id(kf_id)
        self._incremental([edge.factor], [(kf_id, init)])
        return self.similarity(kf_id)

    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray | None = None,
                 sigmas: Sequence[float] | None = None, optimize: bool = True) -> Edge:
        """Add a robust loop factor ``T_i_j = T_world_i^-1 T_world_j`` and (by default) re-solve.

        T_i_j: (4, 4) float64 (a similarity in sim3 mode; the scale is dropped in se3 mode).
        information (d, d) GTSAM order or sigmas (d,) override the configured loop noise.
        Returns the loop's edge; after the re-solve ``edge.active`` says whether it survived pruning.
        """
        i, j = int(i), int(j)
        for k in (i, j):
            if k not in self._id_set:
                raise PoseGraphError(f"loop {i}-{j}: keyframe {k} is not in the graph")
        T_i_j = np.asarray(T_i_j, np.float64)
        if self.mode == "se3":
            T_i_j = rigid(T_i_j)
        if sigmas is None and information is None:
            sigmas = self._loop_sigmas()
        edge = self._add_edge(i, j, T_i_j, sqrt_information(information, sigmas), "loop")
        self._isam_in_sync = False
        if optimize:
            self.optimize()
        return edge

    def reset_odometry(self, S_world_kf: dict[int, np.ndarray]) -> None:
        """Re-measure every odometry factor between the given poses and start from them.

        S_world_kf: keyframe id -> (4, 4) pose (a similarity in sim3 mode) as the map now holds it
        (after local bundle adjustment). Loop factors are kept; the next solve starts from these
        poses, so a loop correction adds to the map's refinement instead of undoing it.
        """
        for e in self.edges:
            if e.kind != "odometry" or e.i not in S_world_kf or e.j not in S_world_kf:
                continue
            T = inv_sim(S_world_kf[e.i]) @ S_world_kf[e.j]
            if self.mode == "se3":
                T = rigid(T)
            e.T_i_j = T
            x = to_gtsam(T, self.mode)
            noise = _gaussian(e.sqrt_info)
            e.factor = (gtsam.BetweenFactorPose3(e.i, e.j, x, noise) if self.mode == "se3"
                        else gtsam.BetweenFactorSimilarity3(e.i, e.j, x, noise))
        self._refresh_estimate()
        values = gtsam.Values()
        for k in self._ids:
            values.insert(k, to_gtsam(S_world_kf[k] if k in S_world_kf else self._value(self._values, k), self.mode))
        self._values = values
        self._isam_in_sync = False

    # ------------------------------------------------------------- solving
    def optimize(self) -> OptimizeResult:
        """Full re-solve from the current estimate: gate the new loops, Levenberg-Marquardt, prune.

        1. Loops added since the last solve that disagree with the estimate (chi-square above
           the threshold, as after a long drift) are gated: a nearly least-squares solve
           (kernels ``graduated_widths[0]`` times wider) with them, kept if they raise the
           graph's chi-square by less than the threshold for their degrees of freedom (the
           innovation test of the loops against the graph's own prediction; it needs odometry
           sigmas that cover the real drift). The new loops are tried together first; when that
           fails, the loop with the largest residual is set aside, and so on, and the loops set
           aside are then tried one at a time. A loop that fails alone is pruned and the
           estimate reverts.
        2. Levenberg-Marquardt with the loop kernels narrowing through ``graduated_widths`` to the
           configured width (a graduated non-convexity in the spirit of GNC), so a loop that
           pulled the trajectory in is not dismissed by the kernel on the way.
        3. Each round then removes the active loop with the largest chi-square above the
           threshold and solves again, until all pass (after ``max_prune_rounds`` all failing
           loops go at once).
        """
        t0 = time.perf_counter()
        if not self._ids:
            raise PoseGraphError("cannot optimise an empty pose graph")
        self._refresh_estimate()
        cfg = self.cfg
        thr = cfg.loop_chi2_threshold
        values = self._values
        new = [e for e in self.edges[self._n_solved_edges:] if e.kind == "loop" and e.active]
        err0 = self._graph().error(values)
        pruned: list[int] = []
        iters = 0
        wide = cfg.graduated_widths[0] if cfg.graduated_widths else 1.0

        def prune(e: Edge, reason: str) -> None:
            e.active = False
            e.pruned_reason = reason
            pruned.append(e.index)
            log.info("pose graph: pruned loop %d-%d (%s)", e.i, e.j, reason)

        # 1. Innovation gate of the new loops that the estimate does not already satisfy: all of
        # them together first (one trial solve when they agree), then one by one the loops
        # that spoiled the joint test.
        far = [e for e in new if self._loop_chi2(e, values) > thr]
        for e in far:
            e.active = False
        pending, suspects = list(far), []
        while pending:
            base = 2.0 * self._graph(wide).error(values)
            for e in pending:
                e.active = True
            trial, it = self._lm(self._graph(wide), values, cfg.gate_max_iterations)
            iters += it
            delta = 2.0 * self._graph(wide).error(trial) - base
            chi = {e.index: self._loop_chi2(e, trial) for e in pending}
            worst = max(pending, key=lambda e: chi[e.index])
            joint_thr = float(_chi2.ppf(cfg.loop_chi2_quantile, cfg.dof * len(pending)))
            if not cfg.prune_loops or (delta <= joint_thr and (len(pending) == 1 or chi[worst.index] <= thr)):
                values = trial
                break
            for e in pending:
                e.active = False
            if len(pending) == 1:
                worst.chi2 = self._loop_chi2(worst, values)
                prune(worst, f"raises the graph chi2 by {delta:.1f} > {thr:.1f}")
                break
            pending.remove(worst)
            suspects.append(worst)
        for e in suspects:
            base = 2.0 * self._graph(wide).error(values)
            e.active = True
            trial, it = self._lm(self._graph(wide), values, cfg.gate_max_iterations)
            iters += it
            delta = 2.0 * self._graph(wide).error(trial) - base
            if delta > thr:
                e.active = False
                e.chi2 = self._loop_chi2(e, values)
                prune(e, f"raises the graph chi2 by {delta:.1f} > {thr:.1f}")
            else:
                values = trial
        far = bool(far)

        # 2. Graduated solve, 3. chi-square pruning.
        widths = (list(cfg.graduated_widths) if far else []) + [1.0]
        for rnd in range(cfg.max_prune_rounds + 2):
            for w in widths:
                values, it = self._lm(self._graph(w), values)
                iters += it
            failing = [e for e in self._update_chi2(values) if e.chi2 > thr]
            if not cfg.prune_loops or not failing or rnd > cfg.max_prune_rounds:
                break
            drop = failing if rnd == cfg.max_prune_rounds else [max(failing, key=lambda e: e.chi2)]
            for e in drop:
                prune(e, f"chi2 {e.chi2:.1f} > {thr:.1f} after optimisation")
            widths = [1.0]
        self._update_chi2(values)
        self._values = values
        self._n_solved_edges = len(self.edges)
        self._isam_in_sync = False
        self._estimate_stale = False
        res = OptimizeResult(float(err0), float(self._graph().error(values)), iters,
                             (time.perf_counter() - t0) * 1000.0, pruned, len(self.active_loops))
        self.last_result = res
        log.debug("pose graph: LM %d it, error %.3g -> %.3g, %d loops active, %.1f ms",
                  iters, res.error_before, res.error_after, res.n_active_loops, res.time_ms)
        return res

    def loop_chi2(self) -> dict[int, float]:
        """Gaussian chi-square of every active loop at the current estimate (edge index -> chi2)."""
        self._refresh_estimate()
        return {e.index: e.chi2 for e in self._update_chi2(self._values)}

    # ------------------------------------------------------------- results
    def similarity(self, kf_id: int) -> np.ndarray:
        """Current estimate of one keyframe, 4x4 (``[[s R, t], [0, 1]]`` in sim3)."""
        kf_id = int(kf_id)
        if not self._estimate_stale:
            return self._value(self._values, kf_id)
        if self.mode == "se3":
            return from_gtsam(self._isam.calculateEstimatePose3(kf_id))
        return from_gtsam(self._isam.calculateEstimateSimilarity3(kf_id))

    def poses(self) -> dict[int, np.ndarray]:
        """Rigid ``T_world_kf`` (4, 4) float64 of every keyframe (rotation and camera centre)."""
        return {k: rigid(S) for k, S in self.similarities().items()}

    def similarities(self) -> dict[int, np.ndarray]:
        """``S_world_kf`` (4, 4) of every keyframe (equal to ``poses()`` in se3 mode)."""
        self._refresh_estimate()
        return {k: self._value(self._values, k) for k in self._ids}

    def scales(self) -> dict[int, float]:
        """Scale of every keyframe's coordinates in the world (all 1.0 in se3 mode)."""
        return {k: _rigid_parts(S)[2] for k, S in self.similarities().items()}

    def error(self) -> float:
        """GTSAM's total error (0.5 sum of robust costs) of the active graph at the current estimate."""
        self._refresh_estimate()
        return float(self._graph().error(self._values))

    def reanchor(self, kf_ids: Iterable[int], S_world_kf: dict[int, np.ndarray]) -> None:
        """Move the priors of ``kf_ids`` (component anchors) to the poses ``S_world_kf`` (a map being merged)."""
        ids = set(int(k) for k in kf_ids)
        moved = [k for k, _ in self._priors if k in ids]
        self._priors = [(k, f) for k, f in self._priors if k not in ids]
        for k in moved:
            self._add_prior(k, S_world_kf[k])
        self._isam_in_sync = False

    def drop_priors(self, kf_ids: Iterable[int]) -> None:
        """Remove the priors of ``kf_ids``: after a merge the merged map is held through its loop factor.
        The graph's first prior always stays (the gauge)."""
        ids = set(int(k) for k in kf_ids)
        self._priors = self._priors[:1] + [(k, f) for k, f in self._priors[1:] if k not in ids]
        self._isam_in_sync = False

    # ------------------------------------------------------------- saving and loading
    def state(self) -> dict:
        """The whole graph as plain arrays (a saved map, ``maps.map_file``): ids (K,) int64, values
        (K, 4, 4) current estimates, prior_ids (P,) and priors (P, 4, 4) their means, and per edge
        ij (E, 2) int64, T (E, 4, 4), sqrt_info (E, d, d), kind (E,) 0 odometry / 1 loop,
        active (E,) bool, chi2 (E,)."""
        self._refresh_estimate()
        d = self.cfg.dof
        E = self.edges
        return {
            "ids": np.asarray(self._ids, np.int64),
            "values": np.array([self._value(self._values, k) for k in self._ids]).reshape(-1, 4, 4),
            "prior_ids": np.asarray([k for k, _ in self._priors], np.int64),
            "priors": np.array([from_gtsam(f.prior()) for _, f in self._priors]).reshape(-1, 4, 4),
            "ij": np.array([(e.i, e.j) for e in E], np.int64).reshape(-1, 2),
            "T": np.array([e.T_i_j for e in E]).reshape(-1, 4, 4),
            "sqrt_info": np.array([e.sqrt_info for e in E]).reshape(-1, d, d),
            "kind": np.array([e.kind == "loop" for e in E], np.int8),
            "active": np.array([e.active for e in E], bool),
            "chi2": np.array([e.chi2 for e in E], np.float64),
        }

    @classmethod
    def from_state(cls, state: dict, cfg: PoseGraphConfig | None = None) -> "PoseGraph":
        """Rebuild a graph saved by ``state`` (same mode): its estimate, priors, odometry and loops,
        pruned loops kept as pruned. The next keyframe restarts ISAM2 from the saved estimate."""
        graph = cls(cfg)
        for k, S in zip(state["ids"].tolist(), state["values"]):
            graph._values.insert(k, to_gtsam(S, graph.mode))
            graph._append_id(k)
        for k, S in zip(state["prior_ids"].tolist(), state["priors"]):
            graph._add_prior(k, S)
        for (i, j), T, R, kind, active, chi2 in zip(state["ij"].tolist(), state["T"], state["sqrt_info"],
                                                    state["kind"].tolist(), state["active"].tolist(), state["chi2"]):
            e = graph._add_edge(i, j, T, R, "loop" if kind else "odometry")
            e.active, e.chi2 = bool(active), float(chi2)
            if not e.active:
                e.pruned_reason = "pruned before the map was saved"
        graph._n_solved_edges = len(graph.edges)
        graph._isam_in_sync = False
        return graph

    # ------------------------------------------------------------- g2o
    def write_g2o(self, path: str | Path) -> None:
        """Write the current estimate, the odometry and the active loops as a g2o SE(3) graph (se3 mode only)."""
        if self.mode != "se3":
            raise PoseGraphError("g2o export is for SE(3) graphs; this graph is in sim3 mode")
        edges = [(e.i, e.j, e.T_i_j, e.sqrt_info.T @ e.sqrt_info) for e in self.edges if e.kind == "odometry" or e.active]
        write_g2o(path, self.poses(), edges)

    @classmethod
    def from_g2o(cls, path: str | Path, cfg: PoseGraphConfig | None = None) -> "PoseGraph":
        """Build an SE(3) graph from a g2o file with the file's information matrices.

        Vertices are taken in id order. The first edge from a vertex to the next one in that order
        is odometry (Gaussian); every other edge is a loop (robust, prunable). The first vertex of
        each connected component gets the prior, so vertices no edge reaches stay where they are.
        """
        cfg = (cfg or PoseGraphConfig()).model_copy(update={"mode": "se3"})
        data = read_g2o(path)
        graph = cls(cfg)
        ids = sorted(data.vertices)
        nxt = {a: b for a, b in zip(ids, ids[1:])}
        parent = {k: k for k in ids}

        def root(k: int) -> int:
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        for k in ids:
            graph._values.insert(k, to_gtsam(data.vertices[k], "se3"))
            graph._append_id(k)
        odom_seen: set[int] = set()
        for e in data.edges:
            is_odom = nxt.get(e.i) == e.j and e.i not in odom_seen
            if is_odom:
                odom_seen.add(e.i)
            graph._add_edge(e.i, e.j, e.T_i_j, sqrt_information(e.information), "odometry" if is_odom else "loop")
            parent[root(e.i)] = root(e.j)
        anchored: set[int] = set()
        for k in ids:
            r = root(k)
            if r not in anchored:
                anchored.add(r)
                graph._add_prior(k, data.vertices[k])
        graph._isam_in_sync = False
        return graph

    # ------------------------------------------------------------- internals
    def _append_id(self, kf_id: int) -> None:
        self._ids.append(kf_id)
        self._id_set.add(kf_id)

    def _odom_sigmas(self, dist_m: float) -> list[float]:
        c = self.cfg
        s = [c.odom_sigma_rot_rad + c.odom_rot_rad_per_m * dist_m] * 3 + [c.odom_sigma_trans_m + c.odom_trans_fraction * dist_m] * 3
        return s + [c.odom_sigma_scale] if self.mode == "sim3" else s

    def _loop_sigmas(self) -> list[float]:
        c = self.cfg
        s = [c.loop_sigma_rot_rad] * 3 + [c.loop_sigma_trans_m] * 3
        return s + [c.loop_sigma_scale] if self.mode == "sim3" else s

    def _value(self, values: gtsam.Values, kf_id: int) -> np.ndarray:
        if self.mode == "se3":
            return from_gtsam(values.atPose3(kf_id))
        return from_gtsam(values.atSimilarity3(kf_id))

    def _add_prior(self, kf_id: int, T: np.ndarray) -> None:
        noise = gtsam.noiseModel.Isotropic.Sigma(self.cfg.dof, self.cfg.prior_sigma)
        x = to_gtsam(T, self.mode)
        f = gtsam.PriorFactorPose3(kf_id, x, noise) if self.mode == "se3" else gtsam.PriorFactorSimilarity3(kf_id, x, noise)
        self._priors.append((kf_id, f))

    def _add_edge(self, i: int, j: int, T_i_j: np.ndarray, sqrt_info: np.ndarray, kind: str) -> Edge:
        d = self.cfg.dof
        if sqrt_info.shape != (d, d):
            raise PoseGraphError(f"{kind} {i}-{j}: information must be {d}x{d} in {self.mode} mode, got {sqrt_info.shape}")
        base = _gaussian(sqrt_info)
        noise = base if kind == "odometry" else self._loop_noise(sqrt_info)
        x = to_gtsam(T_i_j, self.mode)
        factor = (gtsam.BetweenFactorPose3(i, j, x, noise) if self.mode == "se3"
                  else gtsam.BetweenFactorSimilarity3(i, j, x, noise))
        edge = Edge(len(self.edges), i, j, np.array(T_i_j, np.float64), np.array(sqrt_info, np.float64), kind, factor=factor)
        self.edges.append(edge)
        return edge

    def _loop_noise(self, sqrt_info: np.ndarray, kernel_width: float = 1.0):
        """Gaussian noise of ``sqrt_info`` under the configured robust kernel, ``kernel_width`` times as wide."""
        c = self.cfg
        base = _gaussian(sqrt_info)
        if c.robust_kernel == "none":
            return base
        est = gtsam.noiseModel.mEstimator
        k = c.robust_param * kernel_width
        kernel = est.Cauchy.Create(k) if c.robust_kernel == "cauchy" else est.Huber.Create(k)
        return gtsam.noiseModel.Robust.Create(kernel, base)

    def _graph(self, kernel_width: float = 1.0) -> gtsam.NonlinearFactorGraph:
        """Priors, odometry and active loops; loop kernels ``kernel_width`` times the configured width."""
        g = gtsam.NonlinearFactorGraph()
        for _, f in self._priors:
            g.add(f)
        for e in self.edges:
            if e.kind == "odometry" or (e.active and kernel_width == 1.0):
                g.add(e.factor)
            elif e.active:
                g.add(e.factor.cloneWithNewNoiseModel(self._loop_noise(e.sqrt_info, kernel_width)))
        return g

    def _lm(self, graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values,
            max_iterations: int | None = None) -> tuple[gtsam.Values, int]:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations or self.cfg.lm_max_iterations)
        params.setRelativeErrorTol(self.cfg.lm_relative_error_tol)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        try:
            values = opt.optimize()
        except RuntimeError as e:
            raise PoseGraphError(f"pose graph optimisation failed: {e}") from e
        return values, int(opt.iterations())

    @staticmethod
    def _loop_chi2(e: Edge, values: gtsam.Values) -> float:
        r = e.sqrt_info @ np.asarray(e.factor.unwhitenedError(values))
        return float(r @ r)

    def _update_chi2(self, values: gtsam.Values) -> list[Edge]:
        loops = self.active_loops
        for e in loops:
            e.chi2 = self._loop_chi2(e, values)
        return loops

    def _incremental(self, factors: list, new_values: list[tuple[int, np.ndarray]]) -> None:
        """ISAM2 step for a new keyframe; after a full re-solve ISAM2 restarts from the LM solution."""
        if not self._isam_in_sync:
            self._refresh_estimate()
            for k, T in new_values:
                if not self._values.exists(k):
                    self._values.insert(k, to_gtsam(T, self.mode))
            p = gtsam.ISAM2Params()
            p.setRelinearizeThreshold(self.cfg.isam_relinearize_threshold)
            self._isam = gtsam.ISAM2(p)
            try:
                self._isam.update(self._graph(), self._values)
            except RuntimeError as e:
                raise PoseGraphError(f"ISAM2 update failed (ill-conditioned graph? check the sigmas): {e}") from e
            self._isam_in_sync = True
            self._estimate_stale = True
            return
        g = gtsam.NonlinearFactorGraph()
        for f in factors:
            g.add(f)
        v = gtsam.Values()
        for k, T in new_values:
            v.insert(k, to_gtsam(T, self.mode))
        try:
            self._isam.update(g, v)
        except RuntimeError as e:
            raise PoseGraphError(f"ISAM2 update failed (ill-conditioned graph? check the sigmas): {e}") from e
        self._estimate_stale = True

    def _refresh_estimate(self) -> None:
        if self._estimate_stale:
            self._values = self._isam.calculateEstimate()
            self._estimate_stale = False


# ----------------------------------------------------------------- g2o files

# g2o orders a 6-vector (tx, ty, tz, rx, ry, rz); GTSAM's Pose3 tangent is (rx, ry, rz, tx, ty, tz).
_G2O_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


@dataclass
class G2oEdge:
    """One ``EDGE_SE3:QUAT``: T_i_j (4, 4) float64 and information (6, 6) in GTSAM order (rotation first)."""

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray


@dataclass
class G2oGraph:
    """The SE(3) content of a g2o file: vertex id -> T_world_v (4, 4) float64, and the edges in file order."""

    vertices: dict[int, np.ndarray]
    edges: list[G2oEdge]


def _pose_from_quat(vals: Sequence[float]) -> np.ndarray:
    x, y, z, qx, qy, qz, qw = vals
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def _quat_line(T: np.ndarray) -> str:
    q = Rotation.from_matrix(_orthonormal(T[:3, :3])).as_quat()  # x y z w
    if q[3] < 0:
        q = -q
    return " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q))


def read_g2o(path: str | Path) -> G2oGraph:
    """Parse ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` and ``EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 .. I66``.

    The 21 information entries are g2o's upper triangle, row by row, translation first; they come
    back as a full symmetric (6, 6) matrix in GTSAM order. ``PARAMS_SE3OFFSET`` must be the
    identity (it is in every RTAB-Map export) and is skipped; ``FIX`` lines are ignored (the
    graph fixes its first vertex itself). Any other tag is an error.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise PoseGraphError(f"cannot read g2o file {path}: {e.strerror or e}") from e
    vertices: dict[int, np.ndarray] = {}
    edges: list[G2oEdge] = []
    iu = np.triu_indices(6)
    for n, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        tag = tok[0]
        try:
            if tag == "VERTEX_SE3:QUAT":
                vertices[int(tok[1])] = _pose_from_quat([float(v) for v in tok[2:9]])
            elif tag == "EDGE_SE3:QUAT":
                i, j = int(tok[1]), int(tok[2])
                T = _pose_from_quat([float(v) for v in tok[3:10]])
                upper = np.array([float(v) for v in tok[10:31]])
                if len(upper) != 21:
                    raise ValueError("expected 21 information entries")
                info = np.zeros((6, 6))
                info[iu] = upper
                info = info + np.triu(info, 1).T
                info = info[np.ix_(_G2O_TO_GTSAM, _G2O_TO_GTSAM)]
                edges.append(G2oEdge(i, j, T, info))
            elif tag == "PARAMS_SE3OFFSET":
                off = _pose_from_quat([float(v) for v in tok[2:9]])
                if not np.allclose(off, np.eye(4), atol=1e-9):
                    raise ValueError("only an identity sensor offset is supported")
            elif tag == "FIX":
                continue
            else:
                raise ValueError(f"unsupported tag {tag}")
        except (ValueError, IndexError) as e:
            raise PoseGraphError(f"{path}:{n}: {e}") from None
    for e in edges:
        for k in (e.i, e.j):
            if k not in vertices:
                raise PoseGraphError(f"{path}: edge {e.i}-{e.j} refers to vertex {k}, which the file does not define")
    return G2oGraph(vertices, edges)


def write_g2o(path: str | Path, poses: dict[int, np.ndarray],
              edges: Iterable[tuple[int, int, np.ndarray, np.ndarray]]) -> None:
    """Write vertices (id -> T_world_v (4, 4)) and edges (i, j, T_i_j (4, 4), information (6, 6) GTSAM order) as g2o."""
    back = np.argsort(_G2O_TO_GTSAM)
    iu = np.triu_indices(6)
    lines = []
    for k in sorted(poses):
        lines.append(f"VERTEX_SE3:QUAT {k} {_quat_line(poses[k])}")
    for i, j, T, info in edges:
        g = np.asarray(info, np.float64)[np.ix_(back, back)]
        lines.append(f"EDGE_SE3:QUAT {i} {j} {_quat_line(T)} " + " ".join(f"{v:.6f}" for v in g[iu]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
