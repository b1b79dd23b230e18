"""Local mapping: what happens to the map on every new keyframe (ORB-SLAM's LocalMapping thread).

Mur-Artal et al. 2015 (ORB-SLAM, Sec. VI), in the same order:

1. the keyframe's observations enter the points and the covisibility graph;
2. recent map points are culled: found in under ``cull_min_found_ratio`` of the frames that
   should see them, or observed by too few keyframes two keyframes after their creation (an
   observation with depth counts twice, as in ORB-SLAM2);
3. new points are triangulated between the keyframe and its covisible keyframes from keypoints
   that still have no point: epipolar-constrained descriptor matching, then parallax,
   positive-depth, reprojection and scale-consistency checks;
4. duplicates are fused: the keyframe's points are projected into its neighbours and theirs into
   it; a match to a keypoint that already has a point merges the two, otherwise it becomes a new
   observation; descriptors and normals follow the observations;
5. local bundle adjustment (``slam.bundle_adjustment``) over the keyframe's covisibility window,
   with the next ring of keyframes fixed; outlier observations are erased;
6. keyframe culling: a window keyframe whose points are 90 % seen by at least three other
   keyframes at the same or finer scale is removed (it stays listed and follows its parent).

No I/O; ``LocalMapper.process`` runs on the keyframe path only, never per frame.
"""

from __future__ import annotations

import logging
import time
from typing import Literal, NamedTuple

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from slam.bundle_adjustment import CHI2_MONO, WIDE_WINDOW_KEYFRAMES, BAProblem, BundleAdjustmentConfig, bundle_adjust
from slam.covisibility import CovisibilityGraph
from slam.features import KeypointTrees, hamming, select_matches
from slam.geometry import inv_se3, project, transform
from slam.map import Keyframe, MapPoints
from slam.types import Camera

log = logging.getLogger(__name__)

DepthKind = Literal["stereo", "sensor", "net", "none"]

class KindDefaults(NamedTuple):
    """The values of settings left unset (None), for one depth kind; their docstrings give the measurements."""

    ba_window: int
    """Local-BA window in keyframes (``BundleAdjustmentConfig.window_keyframes``)."""
    pose_depth_baselines: float
    """Depth range of pose refinement in baselines (``FrontendConfig.depth_residual_max_baselines``)."""


KIND_DEFAULTS: dict[DepthKind, KindDefaults] = {
    "stereo": KindDefaults(5, 10.0), "sensor": KindDefaults(5, 40.0), "net": KindDefaults(5, 10.0),
    "none": KindDefaults(WIDE_WINDOW_KEYFRAMES, 10.0)}


class LocalMappingConfig(BaseModel):
    """Point creation, fusion, culling and local bundle adjustment on each keyframe."""

    model_config = ConfigDict(extra="forbid")

    ba: BundleAdjustmentConfig = BundleAdjustmentConfig()
    """Local bundle adjustment."""
    triangulate: bool = True
    """Triangulate new points between covisible keyframes from keypoints without a point."""
    triangulation_neighbors: int = Field(5, ge=1)
    """Covisible keyframes to triangulate with (ORB-SLAM: 10 stereo, 20 monocular). KITTI 07 ``--depth
    mono`` (starts 0-4): 20 was worse than 5 with OpenCV's extractor (0.430 / 0.396 / 0.393 against 0.341 /
    0.332 / 0.364 m ATE Sim(3) at starts 0-2) and a little better with ORB-SLAM's (median 0.316 against
    0.325 m, ratio 0.6), so ``configs/kitti_mono_triangulation.yaml`` sets 20."""
    triangulation_ratio: float = Field(0.9, gt=0, le=1)
    """Best / second-best descriptor distance ratio of triangulation's matches (ORB-SLAM2's
    ``CreateNewMapPoints``: 0.6). KITTI 07 ``--depth mono``, starts 0-4, ATE Sim(3): with OpenCV's
    extractor 0.338 0.282 0.367 1.910 0.364 m at 0.9 against 0.297 0.268 2.499 0.511 0.350 at 0.6 (two
    starts lose tracking in the first turn); with ORB-SLAM's (``FeatureConfig.extractor``) 0.364 0.335
    0.308 0.306 0.312 against 0.328 0.325 0.318 0.323 0.326."""
    min_parallax_deg: float = Field(1.0, gt=0)
    """Triangulated points need at least this ray angle."""
    max_hamming: int = Field(50, ge=1, le=256)
    """Largest descriptor distance for triangulation and fusion matches (ORB-SLAM's TH_LOW)."""
    fuse_neighbors: int = Field(10, ge=0)
    """Covisible keyframes whose points are fused with the new keyframe's (0 turns fusion off)."""
    fuse_radius_px: float = Field(3.0, gt=0)
    """Fusion search radius, times scale_factor ** octave."""
    min_observation_count: int = Field(1, ge=1)
    """Two keyframes after its creation a point needs more than this many observations (with depth: 2
    each). ORB-SLAM2 uses 3, which culls every depth point seen by one keyframe only; with a depth
    source those are measured points, and the semantic map measured 20 % fewer labelled object
    points with 3, so 1 keeps them (triangulated points have two views by construction)."""
    cull_min_found_ratio: float = Field(0.25, ge=0, le=1)
    """Points found in fewer than this fraction of the frames they should be visible in are culled."""
    cull_min_visible: int = Field(8, ge=1)
    """A point's found ratio is judged only after this many predicted visibilities."""
    keyframe_culling: bool = True
    """Remove redundant keyframes from the covisibility graph and the BA window."""
    kf_redundancy: float = Field(0.9, gt=0, le=1)
    """A keyframe is redundant when this fraction of its points is seen by enough other keyframes."""
    kf_redundant_observers: int = Field(3, ge=1)
    """... that many other keyframes, at the same or a finer scale."""
    stereo_disparity_sigma: float = Field(1.0, gt=0)
    """Stereo depth: disparity sigma as a multiple of the keypoint's sigma (ORB-SLAM2: 1)."""
    net_depth_max_m: float | None = Field(None, gt=0)
    """Network depth counts as a measurement (BA's depth term, pose refinement, observation counts)
    closer than this; None: the RGB-D rule of ``depth_max_baselines`` virtual baselines (3.2 m at
    0.08 m). On KITTI 07 with the shipped net, 40 m gave ATE Sim(3) 0.392 m at scale 0.90 against
    0.595 m at 1.36; on the synthetic room with drifting depth it loses BA's gain (0.024 -> 0.059 m),
    so only the KITTI mono preset sets it."""
    depth_sigma_rel: float | None = Field(None, ge=0)
    """Learned depth: relative depth sigma (sigma_z = this * z) of BA's depth term. None: the network's
    own value (``nets.depth.PredictorConfig.ba_depth_sigma_rel``, stored in its checkpoint), else
    ``NET_DEPTH_SIGMA_REL``. The sigma belongs to the network: the shipped one carries 1.2 (KITTI 07,
    five starts, ATE Sim(3) median 0.154 m against 0.239 at 2.0), a network fine-tuned by
    ``train depth --from-run`` 0.5 (0.111 m against 0.181 at 1.2); measured with the gtsam BA solver,
    benchmarks/NOTES.md."""


NET_DEPTH_SIGMA_REL = 2.0
"""BA's relative sigma of network depth when neither the config nor the network sets one. A network's
errors are not independent per frame (its scale drifts), so its depth should seed points and give the
scale on average while triangulation decides: on the synthetic loop with learned-like drifting depth
(noise 0.01 z^2, scale 1 -> 1.3, 150 frames; ``semslam bench mapping``) the Sim(3) ATE was 0.077 /
0.066 / 0.059 / 0.053 / 0.024 / 0.044 m at 0.1 / 0.3 / 0.5 / 1 / 2 / 5 (0.069 m without BA)."""


def depth_range_m(cfg: LocalMappingConfig, depth_kind: DepthKind, baselines: float, baseline_m: float) -> float:
    """How far a keypoint's depth counts as a measurement: ``baselines`` (real or virtual) baselines
    of ``baseline_m``, except network depth with ``cfg.net_depth_max_m`` set: a network has no
    baseline to be close in. BA's depth term and pose refinement each pass their own count."""
    if depth_kind == "net" and cfg.net_depth_max_m:
        return cfg.net_depth_max_m
    return baselines * baseline_m


class LocalMapper:
    """Keeps the map of a ``Frontend`` (its ``map`` and ``keyframes``) refined; module docstring.

    depth_kind: where keypoint depth comes from, for the noise of BA's depth term: "stereo"
    (disparity noise, sigma in pixels = keypoint sigma), "sensor" (sigma_z = depth_sigma_per_m2 *
    z^2), "net" (sigma_z = depth_sigma_rel * z), "none" (no depth term).
    """

    def __init__(self, cfg: LocalMappingConfig, camera: Camera, points: MapPoints, keyframes: list[Keyframe],
                 scale_factor: float, depth_kind: DepthKind = "sensor", depth_sigma_per_m2: float = 0.01,
                 virtual_baseline_m: float = 0.08):
        self.cfg, self.camera, self.map, self.keyframes = cfg, camera, points, keyframes
        self.K = camera.K.astype(np.float64)
        self.scale_factor = scale_factor
        self._octave_scale = scale_factor ** np.arange(32)
        """scale_factor ** octave, by octave (a lookup instead of a power per keypoint)."""
        self.depth_kind = depth_kind
        self.depth_sigma_per_m2 = depth_sigma_per_m2
        self.depth_sigma_rel = cfg.depth_sigma_rel if cfg.depth_sigma_rel is not None else NET_DEPTH_SIGMA_REL
        """Network depth: BA's sigma_z / z (``LocalMappingConfig.depth_sigma_rel``)."""
        self.baseline_m = camera.baseline_m or virtual_baseline_m
        self.bf = camera.fx * self.baseline_m
        self.depth_max_m = depth_range_m(cfg, depth_kind, cfg.ba.depth_max_baselines, self.baseline_m)
        """Keypoint depth counts as a measurement closer than this (ORB-SLAM2's close points)."""
        self.ba_window = cfg.ba.window_keyframes or KIND_DEFAULTS[depth_kind].ba_window
        """Keyframes of the BA window (``BundleAdjustmentConfig.window_keyframes``; None picks by depth kind)."""
        self.covis = CovisibilityGraph()
        self._kp_trees = KeypointTrees(64)
        """Keypoint trees of the keyframes fusion searched last (a keyframe's window and neighbours)."""
        self._recent: list[tuple[int, int]] = []
        self.last_stats: dict = {}
        self.ba_ms: list[float] = []
        """Wall-clock ms of each local BA."""
        self.ba_cpu_ms: list[float] = []
        """CPU ms of each local BA on this thread (the figure to read on a busy machine)."""
        self.n_culled_keyframes = 0
        self.solve = bundle_adjust
        """The BA solver (``bundle_adjust``'s signature); the concurrent system solves in a child
        process with the map lock released (``slam.concurrency``)."""
        self.epoch = 0
        """Counts corrections of the map from outside (a loop closure): a BA solved across one is discarded."""
        self.n_ba_discarded = 0

    # ------------------------------------------------------------- the keyframe path
    def process(self, kf: Keyframe, rgb: np.ndarray | None = None, ba_iterations: int | None = None) -> dict[int, np.ndarray]:
        """Run the local-mapping steps for the newly inserted ``kf`` (rgb: (H, W, 3) uint8, colours new points).

        Returns keyframe id -> new T_world_cam (4, 4) of every keyframe whose pose changed (BA,
        and culled keyframes following their parents). ``last_stats`` has the step timings.
        ``ba_iterations`` overrides the BA's iterations (the monocular initialisation's global BA:
        ORB-SLAM runs 20 on its first two keyframes).
        """
        cfg, mp = self.cfg, self.map
        st: dict = {}
        t = time.perf_counter()
        kp = np.nonzero(kf.point_ids >= 0)[0]
        mp.add_observations(kf, kp)
        created = kp[mp.ref_kf[kf.point_ids[kp]] == kf.id]
        self._recent.extend((int(p), kf.id) for p in kf.point_ids[created].tolist())
        self.covis.update(kf, mp)
        self._cull_points(kf.id)
        st["cull_ms"] = _ms(t)

        t = time.perf_counter()
        touched = set(kf.point_ids[kf.point_ids >= 0].tolist())
        if cfg.triangulate:
            new = self._triangulate(kf, rgb)
            touched.update(new)
            st["triangulated"] = len(new)
        st["triangulate_ms"] = _ms(t)
        t = time.perf_counter()
        if cfg.fuse_neighbors:
            st["fused"] = self._fuse(kf, touched)
        mp.update_descriptors_and_normals(np.fromiter(touched, np.int64, len(touched)), self.keyframes)
        st["fuse_ms"] = _ms(t)

        moved: dict[int, np.ndarray] = {}
        if cfg.ba.enabled and len(self.keyframes) > 1:
            t, c = time.perf_counter(), time.thread_time()
            moved = self._local_ba(kf, st, ba_iterations)
            st["ba_ms"] = _ms(t)
            self.ba_ms.append(st["ba_ms"])
            self.ba_cpu_ms.append((time.thread_time() - c) * 1000.0)
        if cfg.keyframe_culling:
            t = time.perf_counter()
            self._cull_keyframes(kf)
            st["kf_cull_ms"] = _ms(t)
        moved.update(self._follow_parents(moved))
        self.last_stats = st
        return moved

    def summary(self) -> dict:
        """Local mapping figures for ``metrics.json``: BA cost, culled keyframes, multi-view points."""
        alive = np.nonzero(self.map.alive)[0]
        n_obs = self.map.n_obs(alive)
        ba = np.asarray(self.ba_ms) if self.ba_ms else np.zeros(0)
        return {"local_ba": self.cfg.ba.enabled, "ba_runs": int(len(ba)),
                "ba_ms_median": float(np.median(ba)) if len(ba) else None,
                "ba_ms_max": float(ba.max()) if len(ba) else None, "ba_discarded": self.n_ba_discarded,
                "ba_cpu_ms_median": float(np.median(self.ba_cpu_ms)) if self.ba_cpu_ms else None,
                "keyframes_culled": self.n_culled_keyframes,
                "net_depth_sigma_rel": self.depth_sigma_rel if self.depth_kind == "net" else None,
                "points_seen_by_3_or_more_keyframes": int((n_obs >= 3).sum()),
                "mean_observations_per_point": float(n_obs.mean()) if len(n_obs) else 0.0}

    # ------------------------------------------------------------- culling of points
    def _cull_points(self, kf_id: int) -> None:
        cfg, mp = self.cfg, self.map
        judged = mp.alive & (mp.n_visible >= cfg.cull_min_visible)
        bad = np.nonzero(judged & (mp.n_found < cfg.cull_min_found_ratio * mp.n_visible))[0]
        for p in bad.tolist():
            mp.kill(p, self.keyframes)
        keep = []
        for p, born in self._recent:
            if not mp.alive[p]:
                continue
            age = kf_id - born
            if age >= 2 and self._obs_count(p) <= cfg.min_observation_count:
                mp.kill(p, self.keyframes)
            elif age < 3:
                keep.append((p, born))
        self._recent = keep

    def _obs_count(self, p: int) -> int:
        """ORB-SLAM2's observation count: 2 for an observation with depth, 1 without."""
        n = 0
        for kf_id, k in self.map.obs[p].items():
            n += 2 if self._has_depth(self.keyframes[kf_id], k) else 1
        return n

    def _has_depth(self, kf: Keyframe, k: int) -> bool:
        d = kf.features.depth_m[k]
        return self.depth_kind != "none" and 0 < d < self.depth_max_m

    # ------------------------------------------------------------- triangulation
    def _triangulate(self, kf: Keyframe, rgb: np.ndarray | None) -> list[int]:
        """New points from unmatched keypoints of ``kf`` and each of its best covisible keyframes."""
        cfg, mp, K = self.cfg, self.map, self.K
        Kinv = np.linalg.inv(K)
        sf = self.scale_factor
        new_ids: list[int] = []
        C1 = kf.T_world_cam[:3, 3]
        for j in self.covis.neighbors(kf.id, 1, cfg.triangulation_neighbors):
            kf2 = self.keyframes[j]
            if kf2.culled:
                continue
            baseline = np.linalg.norm(kf2.T_world_cam[:3, 3] - C1)
            if self.camera.baseline_m and baseline < self.camera.baseline_m:
                continue
            i1 = np.nonzero(kf.point_ids < 0)[0]
            i2 = np.nonzero(kf2.point_ids < 0)[0]
            if len(i1) == 0 or len(i2) == 0:
                continue
            if not self.camera.baseline_m:
                pts2 = kf2.point_ids[kf2.point_ids >= 0]
                z2 = transform(inv_se3(kf2.T_world_cam), mp.xyz[pts2])[:, 2] if len(pts2) else np.ones(1)
                if baseline / max(np.median(z2), 1e-6) < 0.01:
                    continue
            f1, f2 = kf.features, kf2.features
            # Fundamental matrix of the pair: x2^T F x1 = 0.
            T21 = inv_se3(kf2.T_world_cam) @ kf.T_world_cam
            t = T21[:3, 3]
            E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T21[:3, :3]
            F = Kinv.T @ E @ Kinv
            x1 = np.c_[f1.uv[i1], np.ones(len(i1))]
            lines = x1 @ F.T  # (n1, 3) epipolar lines in image 2
            x2 = np.c_[f2.uv[i2], np.ones(len(i2))]
            num = np.abs(lines @ x2.T)
            den = np.sqrt(lines[:, 0] ** 2 + lines[:, 1] ** 2)[:, None]
            sig2 = (sf ** f2.octave[i2]).astype(np.float64)[None, :]
            mask = (num / np.maximum(den, 1e-12) < np.sqrt(3.84) * sig2).astype(np.uint8)
            if not mask.any():
                continue
            knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(f1.desc[i1], f2.desc[i2], k=2, mask=mask)
            q, tr, dist = [], [], []
            for m in knn:
                if not m or m[0].distance > cfg.max_hamming:
                    continue
                if len(m) == 2 and m[0].distance >= cfg.triangulation_ratio * m[1].distance:
                    continue
                q.append(m[0].queryIdx)
                tr.append(m[0].trainIdx)
                dist.append(m[0].distance)
            if not q:
                continue
            q, tr = select_matches(np.array(q), np.array(tr), np.array(dist, np.int32), cfg.max_hamming, 1.0)
            a, b = i1[q], i2[tr]
            X = _triangulate_dlt(self.K, inv_se3(kf.T_world_cam), inv_se3(kf2.T_world_cam), f1.uv[a], f2.uv[b])
            ok = self._check_triangulated(X, kf, a, kf2, b)
            if not ok.any():
                continue
            a, b, X = a[ok], b[ok], X[ok]
            color = np.full((len(a), 3), 128, np.uint8)
            if rgb is not None:
                uvr = np.rint(f1.uv_raw[a]).astype(int)
                color = rgb[np.clip(uvr[:, 1], 0, rgb.shape[0] - 1), np.clip(uvr[:, 0], 0, rgb.shape[1] - 1)]
            ids = mp.add(X, f1.desc[a], np.zeros(len(a)), kf.id, color)
            kf.point_ids[a] = ids
            kf2.point_ids[b] = ids
            mp.add_observations(kf, a)
            mp.add_observations(kf2, b)
            self._recent.extend((int(p), kf.id) for p in ids.tolist())
            new_ids.extend(ids.tolist())
        if new_ids:
            for j in {o for p in new_ids for o in mp.obs[p]}:
                self.covis.update(self.keyframes[j], mp)
        return new_ids

    def _check_triangulated(self, X: np.ndarray, kf1: Keyframe, a: np.ndarray, kf2: Keyframe, b: np.ndarray) -> np.ndarray:
        """Positive depth, parallax, reprojection (chi-square 5.991) and scale consistency, per point."""
        sf = self.scale_factor
        ok = np.all(np.isfinite(X), axis=1)
        rays = []
        for kf_, idx in ((kf1, a), (kf2, b)):
            uv, z = project(self.K, inv_se3(kf_.T_world_cam), X)
            s2 = (sf ** kf_.features.octave[idx]) ** 2
            err = np.sum((uv - kf_.features.uv[idx]) ** 2, axis=1)
            ok &= (z > 0) & (err < CHI2_MONO * s2)
            rays.append(X - kf_.T_world_cam[:3, 3])
        d1, d2 = np.linalg.norm(rays[0], axis=1), np.linalg.norm(rays[1], axis=1)
        cos = np.sum(rays[0] * rays[1], axis=1) / np.maximum(d1 * d2, 1e-12)
        ok &= cos < np.cos(np.radians(self.cfg.min_parallax_deg))
        # Distance ratio must agree with the pyramid levels' ratio (ORB-SLAM: factor 1.5).
        ratio_dist = d2 / np.maximum(d1, 1e-12)
        ratio_oct = sf ** (kf1.features.octave[a] - kf2.features.octave[b]).astype(np.float64)
        ok &= (ratio_dist * 1.5 > ratio_oct) & (ratio_dist < ratio_oct * 1.5)
        return ok

    # ------------------------------------------------------------- fusion
    def _fuse(self, kf: Keyframe, touched: set[int]) -> int:
        """Fuse ``kf``'s points into its neighbours and the neighbours' points into ``kf``; returns merges + new observations."""
        mp = self.map
        neigh = [j for j in self.covis.neighbors(kf.id, 1, self.cfg.fuse_neighbors) if not self.keyframes[j].culled]
        n = 0
        changed = {kf.id}
        for j in neigh:
            n += self._fuse_into(self.keyframes[j], [kf.point_ids], touched, changed)
        n += self._fuse_into(kf, [self.keyframes[j].point_ids for j in neigh], touched, changed)
        for j in changed:
            self.covis.update(self.keyframes[j], mp)
        return n

    def _fuse_into(self, kf: Keyframe, point_ids: list[np.ndarray], touched: set[int], changed: set[int]) -> int:
        """Project the points of the keypoint -> point tables ``point_ids`` into ``kf``: merge with the
        keypoint's point or add an observation (ORB-SLAM's Fuse)."""
        mp, cam, sf = self.map, self.camera, self.scale_factor
        ids = mp.live_ids(point_ids, exclude=kf.point_ids)  # those kf does not observe yet (kf.point_ids mirrors mp.obs)
        if len(ids) == 0:
            return 0
        T_cw = inv_se3(kf.T_world_cam)
        uv, z = project(self.K, T_cw, mp.xyz[ids])
        inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        # Viewing angle within 60 degrees of the point's mean viewing direction.
        ray = mp.xyz[ids] - kf.T_world_cam[:3, 3]
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
        nrm = mp.normal[ids]
        inside &= (np.linalg.norm(nrm, axis=1) == 0) | (np.sum(ray * nrm, axis=1) > 0.5)
        ids, uv = ids[inside], uv[inside]
        if len(ids) == 0:
            return 0
        f = kf.features
        r = self.cfg.fuse_radius_px * sf ** (f.octave.max(initial=0))
        pairs = cKDTree(uv).sparse_distance_matrix(self._kp_trees.get(kf.id, f), r, output_type="ndarray")
        if len(pairs) == 0:
            return 0
        pi, ki = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        # The radius and the reprojection gate scale with the keypoint's pyramid level.
        s = self._octave_scale[f.octave[ki]]
        near = (pairs["v"] < self.cfg.fuse_radius_px * s)
        pi, ki, s = pi[near], ki[near], s[near]
        dist = hamming(mp.desc[ids[pi]], f.desc[ki])
        pi, ki = select_matches(pi, ki, dist, self.cfg.max_hamming, 1.0)
        # The matches are one-to-one, their points p are not kf's and their keypoints' points q are,
        # so no merge or new observation changes another match's case: each is decided up front.
        obs = mp.obs
        pp, kk = ids[pi], ki
        ok = mp.alive[pp] & ~np.fromiter((kf.id in obs[p] for p in pp.tolist()), bool, len(pp))
        pp, kk = pp[ok], kk[ok]
        if len(pp) == 0:
            return 0
        qq = kf.point_ids[kk]
        merge = (qq >= 0) & mp.alive[np.maximum(qq, 0)]
        # A keypoint without a live point observes p.
        p_add, k_add = pp[~merge], kk[~merge]
        kf.point_ids[k_add] = p_add
        for p, k in zip(p_add.tolist(), k_add.tolist()):
            obs[p][kf.id] = k
        touched.update(p_add.tolist())
        # Two points for one keypoint: the one with fewer observations is fused into the other.
        for p, q in zip(pp[merge].tolist(), qq[merge].tolist()):
            keep, drop = (p, q) if len(obs[p]) >= len(obs[q]) else (q, p)
            changed.update(obs[drop].keys())
            mp.replace(drop, keep, self.keyframes)
            touched.add(keep)
        changed.add(kf.id)
        return len(pp)

    # ------------------------------------------------------------- bundle adjustment
    def _local_ba(self, kf: Keyframe, st: dict, iterations: int | None = None) -> dict[int, np.ndarray]:
        cfg, mp = self.cfg, self.map
        window = [j for j in self.covis.local_window(kf.id, self.ba_window, cfg.ba.min_covisibility)
                  if not self.keyframes[j].culled]
        wset = set(window)
        pts = mp.live_ids(self.keyframes[j].point_ids for j in window)
        if len(pts) == 0:
            return {}
        # Fixed keyframes: outside the window, observing the window's points (so among the window's
        # covisible keyframes); most shared first.
        cand = {o for j in window for o in self.covis.neighbors(j)} - wset
        in_window = np.zeros(len(mp) + 1, bool)  # the last entry stands for "no point" (-1)
        in_window[pts] = True
        counts = {o: int(in_window[self.keyframes[o].point_ids].sum()) for o in cand if not self.keyframes[o].culled}
        fixed = [o for o in sorted(counts, key=lambda o: -counts[o]) if counts[o] > 0][: cfg.ba.max_fixed_keyframes]
        if 0 in wset or not fixed:
            # The gauge: the map's first keyframe, else the window's oldest, never moves.
            anchor = 0 if 0 in wset else min(window)
            if anchor == kf.id and len(window) > 1:
                anchor = min(j for j in window if j != kf.id)
            window = [j for j in window if j != anchor]
            fixed = [anchor] + fixed
        if self.depth_kind == "none" and len(fixed) < 2 and len(window) > 1:
            # Without depth the scale is free too: a second keyframe holds it.
            second = min(j for j in window if j != kf.id)
            window = [j for j in window if j != second]
            fixed.append(second)
        members = window + fixed
        # Observations from the members' keypoint -> point tables (kept equal to the points' own).
        parts = []
        for o in members:
            f, ids = self.keyframes[o].features, self.keyframes[o].point_ids
            k = np.nonzero(in_window[ids])[0]
            parts.append((np.full(len(k), o), np.searchsorted(pts, ids[k]), k, f.uv[k], f.octave[k], f.depth_m[k]))
        kf_obs, pt_obs, kp_obs = (np.concatenate([p[i] for p in parts]).astype(np.int64) for i in range(3))
        uv = np.concatenate([p[3] for p in parts]).reshape(-1, 2)
        octave = np.concatenate([p[4] for p in parts]).astype(np.int64)
        depth = np.concatenate([p[5] for p in parts]).astype(np.float64)
        sigma = self.scale_factor ** octave.astype(np.float64)
        use_d = (self.depth_kind != "none") & (depth > 0) & (depth < self.depth_max_m)
        u_right = np.where(use_d, uv[:, 0] - self.bf / np.where(depth > 0, depth, 1.0), np.nan)
        sigma_d = self._disparity_sigma(sigma, depth)
        # A point seen by one keyframe of the problem carries no information on the poses (it can
        # always meet its one observation): it is left out of the solve, which about halves the
        # problem, and afterwards moves rigidly with its keyframe, exactly where the solve would put it.
        good_pt = np.bincount(pt_obs, minlength=len(pts)) >= 2
        keep = good_pt[pt_obs]
        remap = np.cumsum(good_pt) - 1
        pb = BAProblem({o: self.keyframes[o].T_world_cam for o in members}, set(fixed), mp.xyz[pts[good_pt]],
                       kf_obs[keep], remap[pt_obs[keep]], uv[keep], sigma[keep], u_right[keep], sigma_d[keep])
        ba_cfg = cfg.ba if iterations is None else cfg.ba.model_copy(update={"iterations": iterations, "refine_iterations": iterations})
        epoch = self.epoch
        res = self.solve(pb, self.K, self.baseline_m, ba_cfg)
        st.update({f"ba_{k}": v for k, v in res.stats.items()})
        if res.stats.get("failed"):
            log.warning("keyframe %d: local BA failed, map left unchanged", kf.id)
            return {}
        if epoch != self.epoch:
            # A loop correction moved the map while the problem was solved elsewhere: its result is stale.
            self.n_ba_discarded += 1
            log.info("keyframe %d: local BA discarded (the map was corrected meanwhile)", kf.id)
            return {}
        # Write back (points erased meanwhile stay erased), erase outlier observations.
        ids = pts[good_pt]
        live = mp.alive[ids]
        mp.xyz[ids[live]] = res.points[live]
        single = ~good_pt[pt_obs]
        for o, T in res.poses.items():
            sel = single & (kf_obs == o)
            if sel.any():
                p_single = pts[pt_obs[sel]]
                mp.xyz[p_single] = transform(T @ inv_se3(self.keyframes[o].T_world_cam), mp.xyz[p_single])
            self.keyframes[o].T_world_cam = T
        out_kf, out_kp = pb.obs_kf[~res.inlier], kp_obs[keep][~res.inlier]
        changed = set()
        for o, k in zip(out_kf.tolist(), out_kp.tolist()):
            kfo = self.keyframes[o]
            p = int(kfo.point_ids[k])
            if p >= 0 and mp.alive[p]:
                mp.erase_observation(kfo, p)
                changed.add(o)
        for o in changed:
            self.covis.update(self.keyframes[o], mp)
        return {o: T.copy() for o, T in res.poses.items()}

    def _disparity_sigma(self, sigma: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Sigma (px) of the disparity bf / z from the depth source's noise model.

        sigma: (O,) keypoint sigma (px); depth: (O,) metres. Stereo matching errs by about the
        keypoint's own sigma (ORB-SLAM2); metric sources by sigma_z: bf sigma_z / z^2.
        """
        if self.depth_kind == "stereo":
            return sigma * self.cfg.stereo_disparity_sigma
        z = np.where(depth > 0, depth, 1.0)
        if self.depth_kind == "net":
            sz = self.depth_sigma_rel * z
        else:
            sz = self.depth_sigma_per_m2 * z ** 2
        return np.maximum(self.bf * sz / z ** 2, 1e-3)

    # ------------------------------------------------------------- keyframe culling
    def _cull_keyframes(self, kf: Keyframe) -> None:
        """Check the new keyframe's strongest covisible keyframes (the BA window's) for redundancy."""
        cfg, mp = self.cfg, self.map
        for j in self.covis.neighbors(kf.id, 1, self.ba_window * 2):
            kfj = self.keyframes[j]
            if j == 0 or kfj.culled or j == kf.id:
                continue
            ids = kfj.point_ids
            kp = np.nonzero(ids >= 0)[0]
            kp = kp[mp.alive[ids[kp]]]
            if self.depth_kind != "none":
                # RGB-D / stereo: only close points count (ORB-SLAM2).
                d = kfj.features.depth_m[kp]
                kp = kp[(d > 0) & (d < self.depth_max_m)]
            total = len(kp)
            if total == 0:
                continue
            # Stop as soon as too many points are not redundant: most keyframes are kept.
            allowed = (1.0 - cfg.kf_redundancy) * total
            not_redundant = 0
            for k, p in zip(kp.tolist(), ids[kp].tolist()):
                octave = kfj.features.octave[k]
                n = 0
                for o, ko in mp.obs[p].items():
                    if o != j and self.keyframes[o].features.octave[ko] <= octave + 1:
                        n += 1
                        if n >= cfg.kf_redundant_observers:
                            break
                if n < cfg.kf_redundant_observers:
                    not_redundant += 1
                    if not_redundant >= allowed:
                        break
            else:
                self._remove_keyframe(kfj)

    def _remove_keyframe(self, kfj: Keyframe) -> None:
        mp = self.map
        neigh = [n for n in self.covis.neighbors(kfj.id, 1) if not self.keyframes[n].culled]
        parent = neigh[0] if neigh else kfj.id - 1
        kfj.culled, kfj.parent = True, parent
        kfj.T_parent_kf = inv_se3(self.keyframes[parent].T_world_cam) @ kfj.T_world_cam
        for p in np.unique(kfj.point_ids[kfj.point_ids >= 0]).tolist():
            mp.erase_observation(kfj, p)
        self.covis.remove(kfj.id)
        for n in neigh:
            self.covis.update(self.keyframes[n], mp)
        self.n_culled_keyframes += 1
        log.debug("keyframe %d culled (parent %d)", kfj.id, parent)

    def _follow_parents(self, moved: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Culled keyframes take their parents' motion; returns their new poses."""
        out: dict[int, np.ndarray] = {}
        for kfc in self.keyframes:
            if kfc.culled and (kfc.parent in moved or kfc.parent in out):
                kfc.T_world_cam = self.keyframes[kfc.parent].T_world_cam @ kfc.T_parent_kf
                out[kfc.id] = kfc.T_world_cam.copy()
        return out


def _triangulate_dlt(K: np.ndarray, T1_cw: np.ndarray, T2_cw: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of N correspondences -> (N, 3) float64 world points (Hartley-Zisserman 12.2)."""
    P1, P2 = K @ T1_cw[:3], K @ T2_cw[:3]
    A = np.stack([uv1[:, :1] * P1[2] - P1[0], uv1[:, 1:] * P1[2] - P1[1],
                  uv2[:, :1] * P2[2] - P2[0], uv2[:, 1:] * P2[2] - P2[1]], axis=1)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:]


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
