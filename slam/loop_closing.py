"""Loop closing: place-recognition proposals, consistency, geometric verification.

For each new keyframe (ORB-SLAM2's ``LoopClosing`` in our terms):

1. **Query** the place database (a ``PlaceEncoder``: a descriptor per image; one call scores a
   query against every stored keyframe), then store the keyframe.
2. **Filter**: skip the recent window (``exclude_recent_kfs``, within the query's map) and keyframes that share map points
   with the query (they are neighbours, not loops); keep candidates scoring above the threshold,
   the larger of ``min_score`` and (ORB-SLAM2's rule) the lowest score of the query's covisible
   neighbours.
3. **Consistency**: a candidate counts once its neighbourhood (ids within
   ``consistency_radius_kfs``) has been proposed by ``min_consistent`` consecutive keyframes; a
   candidate in another map of the atlas goes to verification at once (a merge).
4. **Verification** (``verify``): ORB matches between the two keyframes' descriptors; SE(3) mode:
   PnP + RANSAC of the candidate's depth points against the query's keypoints; Sim(3) mode:
   3D-3D Umeyama + RANSAC with scale; then guided matching by projection, refinement on
   reprojection error, at least ``min_inliers`` inliers (ORB-SLAM2: 40) within a reprojection
   RMSE of ``max_reproj_rmse_px``; optionally ICP on the two keyframes' depth clouds.

Every proposal and its fate becomes a row of ``loop_records`` (and is handed to ``on_record``, so
the results folder can append ``loops.csv`` as it happens). A verified loop is returned to the
caller (``slam.backend.Backend``), which adds it to the pose graph and applies the correction.
"""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Callable, ContextManager, Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam.frontend import Keyframe
from slam.registration import (
    depth_cloud, guided_matches, invert_similarity, match_descriptors, pnp_ransac, refine_icp,
    refine_similarity, reprojection_errors, sim3_ransac,
)
from slam.types import Camera

log = logging.getLogger(__name__)

LOOP_RECORD_FIELDS = (
    "query_kf", "match_kf", "query_frame", "match_frame", "score", "threshold", "consistency",
    "status", "reason", "detail", "n_matches", "n_ransac_inliers", "n_inliers", "reproj_rmse_px", "scale",
    "translation_m", "rotation_deg", "icp_fitness", "icp_correction_m", "chi2", "verify_ms",
)
"""Columns of a loop record (``loops.csv``); missing figures are NaN. ``status``: accepted or
rejected; ``reason``: a short code (``REJECT_REASONS``, or "accepted"); ``detail``: the figures in words."""

REJECT_REASONS = (
    "not_consistent", "cooldown", "too_recent", "covisible", "few_matches", "ransac_failed",
    "few_ransac_inliers", "few_guided_matches", "few_inliers", "reprojection_error",
    "icp_no_clouds", "icp_low_fitness", "icp_disagrees", "pruned_by_graph",
)
"""Why a proposal was rejected, in the order the checks run."""


@runtime_checkable
class PlaceEncoder(Protocol):
    """Place recognition as loop closing sees it (MetricNet, GeM, an oracle in tests).

    ``encode(rgb)``: rgb (H, W, 3) uint8 -> a descriptor (any array shape the encoder likes, e.g.
    (D,) global or (P, D) patch vectors). ``add(kf_id, descriptor)`` stores a keyframe.
    ``query(descriptor)`` scores it against every stored keyframe in one call and returns
    ``kf_ids (N,) int64`` and ``scores (N,) float`` (higher = more likely the same place).
    An encoder may carry a ``min_score`` attribute: the score floor loop closing uses for it unless
    ``LoopClosingConfig.min_score`` is set.
    """

    def encode(self, rgb: np.ndarray) -> np.ndarray: ...

    def add(self, kf_id: int, descriptor: np.ndarray) -> None: ...

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class GlobalDescriptorIndex:
    """Store for one-vector descriptors: rows L2-normalised, a query is one matrix product (cosine scores).

    For encoders whose ``encode`` gives a (D,) vector; they delegate ``add``/``query`` here.
    """

    def __init__(self) -> None:
        self._rows = np.zeros((0, 0), np.float32)
        self._ids = np.zeros(0, np.int64)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        """descriptor: (D,) float."""
        v = np.asarray(descriptor, np.float32).reshape(-1)
        v = v / max(float(np.linalg.norm(v)), 1e-12)
        if self._n and len(v) != self._rows.shape[1]:
            raise ValueError(f"descriptor has {len(v)} values, the stored ones {self._rows.shape[1]}")
        if self._n == len(self._rows):
            grown = np.zeros((max(64, 2 * len(self._rows)), len(v)), np.float32)
            if self._n:
                grown[: self._n] = self._rows[: self._n]
            self._rows = grown
            self._ids = np.concatenate([self._ids, np.zeros(len(grown) - len(self._ids), np.int64)])
        self._rows[self._n] = v
        self._ids[self._n] = kf_id
        self._n += 1

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cosine similarity of descriptor (D,) with every stored row: (kf_ids (N,) int64, scores (N,) float32)."""
        if self._n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        v = np.asarray(descriptor, np.float32).reshape(-1)
        v = v / max(float(np.linalg.norm(v)), 1e-12)
        return self._ids[: self._n].copy(), self._rows[: self._n] @ v


class LoopClosingConfig(BaseModel):
    """Proposal filtering, consistency and geometric verification of loop closures."""

    model_config = ConfigDict(extra="forbid")

    min_score: float | None = None
    """Absolute floor of the place-recognition score (the encoder's own units); None = the encoder's
    own floor (its ``min_score`` attribute, 0 when it has none)."""
    relative_to_covisible: bool = True
    """Also require a score above the lowest score of the query's covisible keyframes (ORB-SLAM2)."""
    exclude_recent_kfs: int = Field(20, ge=1)
    """Candidates must be at least this many keyframes older than the query."""
    covisible_min_shared: int = Field(15, ge=1)
    """Keyframes sharing at least this many map points with the query are its neighbours, never loops."""
    max_candidates: int = Field(3, ge=1)
    """Best-scoring candidates kept per query keyframe."""
    min_consistent: int = Field(3, ge=1)
    """Consecutive query keyframes that must propose the same neighbourhood (ORB-SLAM2: 3)."""
    consistency_radius_kfs: int = Field(3, ge=0)
    """Candidates within this many keyframe ids of each other form one neighbourhood."""
    cooldown_kfs: int = Field(2, ge=0)
    """After an accepted loop, this many keyframes propose nothing (the graph is settling)."""
    matcher: Literal["lsh", "bf"] = "lsh"
    """Descriptor matching between the two keyframes: FLANN LSH (fast) or exact brute force."""
    match_ratio: float = Field(0.8, gt=0, le=1)
    """Lowe ratio of the brute-force ORB matching between the two keyframes."""
    max_hamming: int = Field(64, ge=1, le=256)
    """Largest accepted ORB descriptor distance."""
    min_matches: int = Field(20, ge=3)
    """Fewer descriptor matches (with depth) than this rejects a candidate before RANSAC."""
    ransac_reproj_px: float = Field(4.0, gt=0)
    """RANSAC inlier threshold on reprojection error (scaled by the keypoint's pyramid level)."""
    ransac_iterations: int = Field(200, ge=10)
    """RANSAC hypotheses."""
    min_ransac_inliers: int = Field(15, ge=6)
    """RANSAC consensus needed before guided matching."""
    guided_radius_px: float = Field(8.0, gt=0)
    """Search radius of guided matching by projection."""
    min_inliers: int = Field(40, ge=6)
    """Inliers after guided matching and refinement needed to accept (ORB-SLAM2: 40)."""
    max_reproj_rmse_px: float = Field(2.0, gt=0)
    """Largest accepted RMS reprojection error of the final inliers, pixels."""
    icp_refine: bool = False
    """Refine the relative pose by ICP on the two keyframes' depth clouds."""
    icp_backend: Literal["kiss_icp", "open3d"] = "kiss_icp"
    """ICP implementation (both imported only when used)."""
    icp_voxel_m: float = Field(0.05, gt=0)
    """Voxel size of the depth clouds and of kiss-icp's map."""
    icp_stride_px: int = Field(4, ge=1)
    """Depth pixels sampled for the clouds (every n-th row and column)."""
    icp_max_depth_m: float = Field(10.0, gt=0)
    """Depths beyond this are left out of the clouds."""
    icp_max_correspondence_m: float = Field(0.05, gt=0)
    """ICP correspondence distance: tight, the visual pose is already good (wider lets
    point-to-point ICP slide along walls on partial overlap)."""
    icp_min_fitness: float = Field(0.5, ge=0, le=1)
    """Fraction of the candidate's cloud that must find a partner after ICP."""
    icp_max_correction_m: float = Field(0.1, gt=0)
    """ICP may move the verified pose at most this far; more means the two disagree."""


@dataclass
class LoopCandidate:
    """A verified loop for the pose graph: ``S_match_query`` (4, 4) maps query-keyframe coordinates into the match keyframe's."""

    query_kf: int
    match_kf: int
    S_match_query: np.ndarray
    row: dict = field(default_factory=dict)


@dataclass
class Verification:
    """Outcome of ``LoopCloser.verify``: ``ok``, a reason code and detail, the figures, and ``S_query_match`` (4, 4)."""

    ok: bool
    reason: str
    detail: str = ""
    n_matches: int = 0
    n_ransac_inliers: int = 0
    n_inliers: int = 0
    reproj_rmse_px: float = float("nan")
    scale: float = float("nan")
    S_query_match: np.ndarray | None = None
    icp_fitness: float = float("nan")
    icp_correction_m: float = float("nan")
    time_ms: float = 0.0


class LoopCloser:
    """Proposes, filters and verifies loops for each new keyframe (module docstring); no graph, no I/O.

    Args:
        cfg: settings. camera: the keyframes' camera (intrinsics for PnP and projection).
        encoder: the place encoder (None: only ``propose`` works, e.g. for external proposals).
        mode: "se3" (PnP, metric depth) or "sim3" (3D-3D with scale, learned depth).
        on_record: called with every finished loop record (a dict with ``LOOP_RECORD_FIELDS``).
    """

    def __init__(self, cfg: LoopClosingConfig, camera: Camera, encoder: PlaceEncoder | None = None,
                 mode: Literal["se3", "sim3"] = "se3", on_record: Callable[[dict], None] | None = None, seed: int = 0):
        self.cfg, self.camera, self.encoder, self.mode = cfg, camera, encoder, mode
        self.K = camera.K.astype(np.float64)
        self.on_record = on_record
        self.loop_records: list[dict] = []
        self._rng = np.random.default_rng(seed)
        self._groups: list[tuple[set[int], int]] = []
        self._last_loop_kf = -10 ** 9
        self._clouds: dict[int, np.ndarray] = {}
        self._point_sets: dict[int, np.ndarray] = {}
        self.unlocked: Callable[[], ContextManager] = nullcontext
        """A context in which ``verify`` does its geometry (matching, RANSAC, refinement, ICP): the
        concurrent back end gives the map lock up for it (``MapLock.released``); nothing by default."""
        self.map_points = None
        """The frontend's ``MapPoints``: keypoints without a measured depth take their map point's
        position for verification (monocular keyframes have no depth at all; ORB-SLAM's monocular
        loop closing computes its Sim(3) on map points the same way). None: measured depth only."""

    # ------------------------------------------------------------- per keyframe
    def encode(self, rgb: np.ndarray) -> np.ndarray | None:
        """The place descriptor of a keyframe's image (None without an encoder). It reads no map, so the
        concurrent system computes it before taking the map lock (``Backend.prepare``)."""
        return None if self.encoder is None else self.encoder.encode(rgb)

    def process(self, kf: Keyframe, rgb: np.ndarray, keyframes: list[Keyframe],
                depth_m: np.ndarray | None = None, desc: np.ndarray | None = None) -> list[LoopCandidate]:
        """Query, filter, check consistency and verify loops for a new keyframe.

        kf: the new keyframe; rgb: (H, W, 3) uint8 its image; keyframes: all keyframes by id
        (``keyframes[i].id == i``); depth_m: (H, W) float32 metres in the keyframe's coordinates
        (needed only for ICP refinement); desc: ``encode(rgb)`` if computed already. Returns the
        verified loops (at most one per keyframe).
        """
        cfg = self.cfg
        self.remember(kf)
        if cfg.icp_refine and depth_m is not None:
            self._clouds[kf.id] = depth_cloud(depth_m, self.K, cfg.icp_stride_px, cfg.icp_voxel_m, cfg.icp_max_depth_m)
        if self.encoder is None:
            return []
        if desc is None:
            desc = self.encoder.encode(rgb)
        ids, scores = self.encoder.query(desc)
        self.encoder.add(kf.id, desc)
        ids, scores = np.asarray(ids, np.int64), np.asarray(scores, np.float64)
        if len(ids) == 0:
            return []

        # Covisible neighbours (looked for among the recent keyframes) set the relative threshold.
        # Recency is within a map: a keyframe of another map of the atlas is never a neighbour, and
        # finding it right after a tracking loss is what merges the two maps (ORB-SLAM3's merge detection).
        same_map = np.array([keyframes[i].map_id == kf.map_id for i in ids.tolist()], bool)
        recent = (ids > kf.id - cfg.exclude_recent_kfs) & same_map
        near = np.nonzero(ids > kf.id - 2 * cfg.exclude_recent_kfs)[0]
        covisible = [j for j in near if self._shared_points(kf.id, int(ids[j])) >= cfg.covisible_min_shared]
        thr = cfg.min_score if cfg.min_score is not None else float(getattr(self.encoder, "min_score", 0.0))
        if cfg.relative_to_covisible and covisible:
            thr = max(thr, float(scores[covisible].min()))
        # The best older keyframes above it that share no map points with the query.
        older = np.nonzero(~recent & (scores > thr))[0]
        older = older[np.argsort(-scores[older])]
        chosen = [j for j in older[: 4 * cfg.max_candidates]
                  if self._shared_points(kf.id, int(ids[j])) < cfg.covisible_min_shared][: cfg.max_candidates]
        cand_ids, cand_scores = ids[chosen], scores[chosen]

        counts = self._update_consistency(cand_ids)
        if kf.id - self._last_loop_kf <= cfg.cooldown_kfs:
            for c, s, n in zip(cand_ids, cand_scores, counts):
                self.record(self._row(kf, keyframes[c], s, thr, n, "rejected", "cooldown", f"{cfg.cooldown_kfs} keyframes after a loop"))
            return []
        for c, s, n in zip(cand_ids, cand_scores, counts):
            row = self._row(kf, keyframes[c], s, thr, n, "rejected", "")
            # A candidate in another map (a merge) is verified at once: a map begun after a tracking
            # loss has no earlier keyframes to have proposed it (ORB-SLAM3, Sec. VI-A, also verifies
            # merges geometrically instead of waiting for consecutive detections).
            if n < cfg.min_consistent and keyframes[c].map_id == kf.map_id:
                row["reason"], row["detail"] = "not_consistent", f"{n} of {cfg.min_consistent} consecutive detections"
                self.record(row)
                continue
            found = self._verify_row(kf, keyframes[c], row)
            if found is not None:
                return [found]
        return []

    def remember(self, kf: Keyframe) -> None:
        """Note which map points ``kf`` observes (neighbours share points; they are never loops)."""
        self._point_sets[kf.id] = np.unique(kf.point_ids[kf.point_ids >= 0])

    def propose(self, query: Keyframe, match: Keyframe, score: float = float("nan")) -> LoopCandidate | None:
        """Check one externally proposed pair (window, covisibility, verification, no consistency).

        A rejection is recorded; a verified loop is returned with its row for the caller to
        settle (``Backend.close_loop`` adds it to the graph and records the outcome).
        """
        row = self._row(query, match, score, float("nan"), 0, "rejected", "")
        if match.id > query.id - self.cfg.exclude_recent_kfs and match.map_id == query.map_id:
            row["reason"] = "too_recent"
            row["detail"] = f"{query.id - match.id} keyframes apart, fewer than {self.cfg.exclude_recent_kfs}"
            self.record(row)
            return None
        shared = self._shared_points(query.id, match.id)
        if shared >= self.cfg.covisible_min_shared:
            row["reason"], row["detail"] = "covisible", f"{shared} shared map points"
            self.record(row)
            return None
        return self._verify_row(query, match, row)

    def record(self, row: dict) -> None:
        """Finish a loop record: keep it and hand it to ``on_record``."""
        self.loop_records.append(row)
        log.debug("loop %s-%s: %s %s", row["query_kf"], row["match_kf"], row["status"], row["reason"])
        if self.on_record is not None:
            self.on_record(row)

    def mark_accepted(self, query_kf: int) -> None:
        """Start the cool-down after the caller accepted a loop at ``query_kf``."""
        self._last_loop_kf = query_kf

    # ------------------------------------------------------------- verification
    def verify(self, query: Keyframe, match: Keyframe) -> Verification:
        """Geometric verification of a loop between two keyframes (module docstring, step 4).

        Uses the keyframes' features: uv (N, 2) pixels, desc (N, 32), octave (N,), and their 3D
        keypoints in metres in each keyframe's own coordinates (``_keyframe_xyz``: measured depth,
        else the map point). On success ``S_query_match``
        maps match-keyframe coordinates into the query's (scale 1 in se3 mode).
        """
        t0 = time.perf_counter()
        xq, xm = self._keyframe_xyz(query), self._keyframe_xyz(match)
        # The rest reads no map (the keyframes' features, these copies of their keypoints' 3D
        # positions, the depth clouds): the concurrent back end lets the map lock go meanwhile.
        with self.unlocked():
            return self._verify_geometry(query, match, xq, xm, t0)

    def _verify_geometry(self, query: Keyframe, match: Keyframe, xq: np.ndarray, xm: np.ndarray, t0: float) -> Verification:
        """``verify`` from the keypoints' 3D positions xq (Nq, 3), xm (Nm, 3) in each keyframe's frame."""
        cfg, K, cam = self.cfg, self.K, self.camera
        fq, fm = query.features, match.features
        scale = 1.2

        def done(v: Verification) -> Verification:
            v.time_ms = (time.perf_counter() - t0) * 1000.0
            return v

        iq, im = match_descriptors(fq.desc, fm.desc, cfg.match_ratio, cfg.max_hamming, cfg.matcher)
        usable = np.all(np.isfinite(xm[im]), axis=1)
        if self.mode == "sim3":
            usable &= np.all(np.isfinite(xq[iq]), axis=1)
        iq, im = iq[usable], im[usable]
        n_matches = len(iq)
        if n_matches < cfg.min_matches:
            return done(Verification(False, "few_matches", f"{n_matches} < {cfg.min_matches}", n_matches))

        # Hypothesis: PnP (metric depth) or 3D-3D Sim(3) (drifting depth scale).
        thr = cfg.ransac_reproj_px * scale ** fq.octave[iq]
        if self.mode == "se3":
            res = pnp_ransac(xm[im], fq.uv[iq], K, cfg.ransac_reproj_px, cfg.ransac_iterations)
        else:
            thr2 = np.maximum(thr, cfg.ransac_reproj_px * scale ** fm.octave[im])
            res = sim3_ransac(xm[im], xq[iq], fq.uv[iq], fm.uv[im], K, thr2,
                              cfg.ransac_iterations, True, self._rng)
        if res is None:
            return done(Verification(False, "ransac_failed", "no pose hypothesis", n_matches))
        S, mask = res
        n_ransac = int(mask.sum())
        if n_ransac < cfg.min_ransac_inliers:
            return done(Verification(False, "few_ransac_inliers", f"{n_ransac} < {cfg.min_ransac_inliers}", n_matches, n_ransac))

        # Guided matching with the hypothesis, then refinement on all of its matches.
        gq, gm = guided_matches(S, xm, fm.desc, fq.uv, fq.desc, K, cam.width, cam.height,
                                cfg.guided_radius_px, cfg.max_hamming, cfg.match_ratio)
        if len(gq) < 6:
            return done(Verification(False, "few_guided_matches", f"{len(gq)} < 6", n_matches, n_ransac))
        S, inl = refine_similarity(S, xm[gm], fq.uv[gq], K, scale ** fq.octave[gq])
        n_inl = int(inl.sum())
        err = reprojection_errors(S, xm[gm][inl], fq.uv[gq][inl], K)
        rmse = float(np.sqrt(np.mean(err ** 2))) if n_inl else float("inf")
        s = float(np.cbrt(np.linalg.det(S[:3, :3])))
        v = Verification(False, "", "", n_matches, n_ransac, n_inl, rmse, s, S)
        if n_inl < cfg.min_inliers:
            v.reason, v.detail = "few_inliers", f"{n_inl} < {cfg.min_inliers}"
            return done(v)
        if not rmse <= cfg.max_reproj_rmse_px:
            v.reason, v.detail = "reprojection_error", f"RMSE {rmse:.2f} > {cfg.max_reproj_rmse_px} px"
            return done(v)

        if cfg.icp_refine and self._clouds:
            # (Without any depth cloud, monocular, there is nothing to refine against.)
            cq, cm = self._clouds.get(query.id), self._clouds.get(match.id)
            if cq is None or cm is None or len(cq) < 10 or len(cm) < 10:
                v.reason, v.detail = "icp_no_clouds", "a keyframe has no depth cloud"
                return done(v)
            A = S[:3, :3] / s
            T0 = np.eye(4)
            T0[:3, :3], T0[:3, 3] = A, S[:3, 3]
            icp = refine_icp(s * cm.astype(np.float64), cq, T0, cfg.icp_voxel_m, cfg.icp_max_correspondence_m, cfg.icp_backend)
            v.icp_fitness = icp.fitness
            v.icp_correction_m = float(np.linalg.norm(icp.T_a_b[:3, 3] - T0[:3, 3]))
            if icp.fitness < cfg.icp_min_fitness:
                v.reason, v.detail = "icp_low_fitness", f"{icp.fitness:.2f} < {cfg.icp_min_fitness}"
                return done(v)
            if v.icp_correction_m > cfg.icp_max_correction_m:
                v.reason, v.detail = "icp_disagrees", f"ICP moved the pose {v.icp_correction_m:.2f} m > {cfg.icp_max_correction_m} m"
                return done(v)
            S = icp.T_a_b.copy()
            S[:3, :3] *= s
            v.S_query_match = S
        v.ok, v.reason, v.detail = True, "verified", f"{n_inl} inliers, RMSE {rmse:.2f} px"
        return done(v)

    # ------------------------------------------------------------- internals
    def _keyframe_xyz(self, kf: Keyframe) -> np.ndarray:
        """(N, 3) float64 keypoints in the keyframe's camera frame: measured depth, else the map point's position; NaN rows: neither."""
        xyz = kf.features.xyz_cam.copy()
        mp = self.map_points
        if mp is None:
            return xyz
        miss = ~np.all(np.isfinite(xyz), axis=1) & (kf.point_ids >= 0)
        k = np.nonzero(miss)[0]
        k = k[mp.alive[kf.point_ids[k]]]
        if len(k):
            T = np.linalg.inv(kf.T_world_cam)
            xyz[k] = mp.xyz[kf.point_ids[k]] @ T[:3, :3].T + T[:3, 3]
        return xyz

    def _verify_row(self, query: Keyframe, match: Keyframe, row: dict) -> LoopCandidate | None:
        v = self.verify(query, match)
        row.update(n_matches=v.n_matches, n_ransac_inliers=v.n_ransac_inliers, n_inliers=v.n_inliers,
                   reproj_rmse_px=v.reproj_rmse_px, scale=v.scale, icp_fitness=v.icp_fitness,
                   icp_correction_m=v.icp_correction_m, verify_ms=v.time_ms)
        if v.S_query_match is not None:
            S = v.S_query_match
            s = float(np.cbrt(np.linalg.det(S[:3, :3])))
            row["translation_m"] = float(np.linalg.norm(S[:3, 3]))
            row["rotation_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(S[:3, :3] / s) - 1) / 2, -1, 1))))
        row["reason"], row["detail"] = v.reason, v.detail
        if not v.ok:
            self.record(row)
            return None
        row["status"] = "verified"
        return LoopCandidate(query.id, match.id, invert_similarity(v.S_query_match), row)

    def _shared_points(self, a: int, b: int) -> int:
        pa, pb = self._point_sets.get(a), self._point_sets.get(b)
        if pa is None or pb is None:
            return 0
        return int(np.intersect1d(pa, pb, assume_unique=True).size)

    def _update_consistency(self, cand_ids: np.ndarray) -> list[int]:
        """Consecutive-detection counts of the candidates' neighbourhoods (ORB-SLAM2's consistent groups)."""
        r = self.cfg.consistency_radius_kfs
        new_groups: list[tuple[set[int], int]] = []
        counts = []
        for c in cand_ids:
            group = set(range(int(c) - r, int(c) + r + 1))
            prev = [n for g, n in self._groups if g & group]
            n = (max(prev) if prev else 0) + 1
            counts.append(n)
            new_groups.append((group, n))
        self._groups = new_groups
        return counts

    def _row(self, query: Keyframe, match: Keyframe, score: float, thr: float, consistency: int, status: str,
             reason: str, detail: str = "") -> dict:
        row = {k: float("nan") for k in LOOP_RECORD_FIELDS}
        row.update(query_kf=query.id, match_kf=match.id, query_frame=query.frame_index, match_frame=match.frame_index,
                   score=float(score), threshold=float(thr), consistency=int(consistency), status=status,
                   reason=reason, detail=detail)
        return row


def loop_summary(records: list[dict]) -> dict:
    """Counts for ``metrics.json``: proposals, accepted, rejected, and rejections by reason code."""
    by_reason: dict[str, int] = {}
    for r in records:
        if r["status"] == "rejected":
            by_reason[r["reason"]] = by_reason.get(r["reason"], 0) + 1
    return {
        "loops_proposed": len(records),
        "loops_accepted": sum(1 for r in records if r["status"] == "accepted"),
        "loops_rejected": sum(1 for r in records if r["status"] == "rejected"),
        "rejected_by_reason": by_reason,
    }
