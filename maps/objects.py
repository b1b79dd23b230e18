"""Object instances: labelled map points of one class clustered in 3D, with an oriented box.

Points of a class are linked when they are closer than ``cluster_radius_m`` and (optionally) were
co-observed: both fell inside the same detection of some keyframe. The connected components with
enough points are the instances. Clustering is redone from the current point positions whenever
labels change or poses are corrected, and instance ids are kept across reclusterings by point
overlap, so an object seen again keeps its id and two instances that grow together merge (the
older id survives). Boxes are computed from the current positions each time they are asked for,
so they follow pose-graph corrections.

Support completion: an object whose bottom was cut by the image's lower border in every detection
(a crate on the floor seen from standing height) has an unobserved lower part, and its box would
float above the floor. When "up" is known, its top was seen and background points below its
footprint form a supporting surface (the floor, a table top) within ``support_max_gap_m``, the box
is extended down to that surface (the prior that objects rest on something, as in CubeSLAM's
ground-plane objects). The record says by how much (``support_extension_m``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)


class ObjectsConfig(BaseModel):
    """Instance clustering and boxes."""

    model_config = ConfigDict(extra="forbid")

    cluster_radius_m: float = Field(0.2, gt=0)
    """Two labelled points of a class are neighbours closer than this."""
    require_coobservation: bool = True
    """Neighbours are linked only if they fell inside the same detection of at least one keyframe."""
    min_points: int = Field(25, ge=1)
    """Components with fewer points are not instances."""
    box_quantile: float = Field(0.02, ge=0, lt=0.5)
    """Box extents along the principal axes span these quantiles of the points (0 = min/max)."""
    min_keyframes: int = Field(2, ge=1)
    """An instance needs detections of its class from at least this many keyframes."""
    merge_fraction: float = Field(0.2, gt=0, le=1)
    """Two components of a class merge (the same object seen again without shared detections, e.g.
    after a loop) when this fraction of the smaller one lies within ``cluster_radius_m`` of the other."""
    merge_shared_keyframes: int = Field(2, ge=1)
    """Two components of a class merge when they passed the same detections' depth gates in this many
    keyframes and lie within ``merge_gap_m``: one box, one object (parts split by an untextured area)."""
    merge_gap_m: float = Field(0.5, gt=0)
    """The largest gap between two components merged for sharing detections."""
    upright_axis: tuple[float, float, float] | None = None
    """World direction of "up" when known: boxes rotate about it only (yaw)."""
    upright_from_cameras: bool = True
    """Without ``upright_axis``, take "up" as the mean of the keyframes' camera up axes (-y) when they
    agree (cameras held upright), refined to the floor plane's normal when a floor is found below
    the cameras (``estimate_floor``); otherwise boxes follow the points' principal axes."""
    support_completion: bool = True
    """Extend bottom-cut objects down to the supporting surface below them (see the module docstring)."""
    support_max_gap_m: float = Field(1.0, gt=0)
    """The supporting surface must lie at most this far below the lowest observed point."""
    support_margin_m: float = Field(0.25, ge=0)
    """Background points within this horizontal margin of the box's footprint may support it."""
    support_min_points: int = Field(10, ge=1)
    """A supporting surface needs this many background points in its 3 cm height bin."""
    keep_overlap: float = Field(0.3, gt=0, le=1)
    """A new component keeps an old instance's id when at least this fraction of the smaller of the
    two is shared."""


@dataclass
class ObjectInstance:
    """One object of the map.

    center_world: (3,) float64 metres. size_m: (3,) float64 box extents along the columns of
    R_world_obj (3, 3) float64. point_ids: (N,) int64 map points. keyframe_ids: keyframes whose
    detections of this class contain its points. score: mean score of those detections;
    label_confidence: mean fused probability of the class over its points.
    """

    instance_id: int
    class_name: str
    score: float
    label_confidence: float
    center_world: np.ndarray
    size_m: np.ndarray
    R_world_obj: np.ndarray
    point_ids: np.ndarray
    keyframe_ids: list[int] = field(default_factory=list)
    support_extension_m: float = 0.0
    """How far the box was extended below the observed points to its supporting surface (0 = not)."""

    @property
    def n_points(self) -> int:
        return len(self.point_ids)

    def to_json(self) -> dict:
        """The ``objects.json`` record (see ``maps.export.ObjectRecord``)."""
        return {
            "instance_id": int(self.instance_id),
            "class": self.class_name,
            "score": round(float(self.score), 4),
            "label_confidence": round(float(self.label_confidence), 4),
            "center_world": [float(v) for v in self.center_world],
            "size_m": [float(v) for v in self.size_m],
            "R_world_obj": [[float(v) for v in row] for row in self.R_world_obj],
            "n_points": int(self.n_points),
            "keyframes": [int(k) for k in self.keyframe_ids],
            "support_extension_m": round(float(self.support_extension_m), 4),
        }


def _detection_sets(obs_point: np.ndarray, obs_det: np.ndarray, det_of_class: np.ndarray, det_kf: np.ndarray):
    """det_sets(points) -> {detection id: keyframe id} of the class's detections whose gate the points passed."""
    def det_sets(group: np.ndarray) -> dict[int, int]:
        d = obs_det[np.isin(obs_point, group)]
        d = np.unique(d[det_of_class[d]])
        return {int(k): int(det_kf[k]) for k in d}
    return det_sets


def oriented_box(xyz: np.ndarray, quantile: float = 0.0, up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented box of a point set by principal axes.

    xyz: (N, 3) float64 metres. quantile: extents span [q, 1 - q] quantiles along each axis (robust
    to a few stray points). up: (3,) unit vector; when given the box is upright (one axis along
    ``up``, the others by PCA in the plane orthogonal to it). Returns center (3,), size (3,) and
    R (3, 3) whose columns are the box axes (right-handed, sorted by decreasing spread when free).
    """
    xyz = np.asarray(xyz, np.float64)
    mean = xyz.mean(axis=0)
    d = xyz - mean
    if up is not None:
        u = np.asarray(up, np.float64) / np.linalg.norm(up)
        flat = d - np.outer(d @ u, u)
        w, V = np.linalg.eigh(flat.T @ flat)
        a = V[:, np.argmax(w)]
        a = a - (a @ u) * u
        a /= np.linalg.norm(a)
        R = np.stack([a, np.cross(u, a), u], axis=1)
    else:
        w, V = np.linalg.eigh(d.T @ d)
        R = V[:, ::-1].copy()
        if np.linalg.det(R) < 0:
            R[:, 2] *= -1
    local = d @ R
    lo = np.quantile(local, quantile, axis=0) if quantile > 0 else local.min(axis=0)
    hi = np.quantile(local, 1 - quantile, axis=0) if quantile > 0 else local.max(axis=0)
    return mean + R @ ((lo + hi) / 2), hi - lo, R


def estimate_floor(xyz: np.ndarray, up: np.ndarray, camera_heights: np.ndarray, max_tilt_deg: float = 25.0,
                   inlier_m: float = 0.03, min_points: int = 50, iterations: int = 200,
                   seed: int = 0) -> tuple[np.ndarray, float] | None:
    """The floor (or road) plane among background points: RANSAC over the points below every camera
    (along the prior ``up``), planes within ``max_tilt_deg`` of it, then a least-squares refit.

    xyz: (N, 3) float64 world points labelled background. up: (3,) unit prior (the cameras' mean up,
    which a camera pitched down on a straight path tilts). camera_heights: (K,) keyframe centres
    along ``up``. Returns (normal (3,) unit, pointing like ``up``; height = normal . x on the plane),
    or None when fewer than ``min_points`` support a plane.
    """
    if len(camera_heights) == 0:
        return None
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    pts = xyz[xyz @ up < np.min(camera_heights) - 0.2]
    if len(pts) < min_points:
        return None
    rng = np.random.default_rng(seed)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    full = pts
    if len(pts) > 5000:  # hypotheses are scored on a sample; the refit uses every point
        pts = pts[rng.choice(len(pts), 5000, replace=False)]
    best, best_n = None, 0
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        inl = np.abs((pts - a) @ n) < inlier_m
        k = int(inl.sum())
        if k > best_n:
            best, best_n = inl, k
    if best is None or best_n < min_points * len(pts) / len(full):
        return None
    a = pts[best].mean(axis=0)
    n0 = np.linalg.svd(pts[best] - a, full_matrices=False)[2][-1]
    q = full[np.abs((full - a) @ n0) < inlier_m]
    centroid = q.mean(axis=0)
    n = np.linalg.svd(q - centroid, full_matrices=False)[2][-1]
    n = n if n @ up > 0 else -n
    return n, float(n @ centroid)


def estimate_up(R_world_cams: np.ndarray, min_agreement: float = 0.8) -> np.ndarray | None:
    """World "up" as the mean camera up axis (-y of OpenCV cameras), or None when they disagree.

    R_world_cams: (K, 3, 3) float64 keyframe rotations. The mean of K unit vectors has norm 1 when
    they all agree; below ``min_agreement`` the cameras were not held upright and None is returned.
    """
    if len(R_world_cams) == 0:
        return None
    m = -np.asarray(R_world_cams)[:, :, 1].mean(axis=0)
    n = np.linalg.norm(m)
    return m / n if n >= min_agreement else None


class ObjectMap:
    """Instances over the labelled points of a ``SemanticMap`` (which calls ``recluster``)."""

    def __init__(self, cfg: ObjectsConfig):
        self.cfg = cfg
        self._members: dict[int, np.ndarray] = {}  # instance id -> point ids
        self._class: dict[int, str] = {}
        self._next_id = 1
        self.merged: list[tuple[int, int]] = []
        """(absorbed id, surviving id) pairs, in the order the merges happened."""

    @property
    def instance_ids(self) -> list[int]:
        return sorted(self._members)

    def point_instance(self, n_points: int) -> np.ndarray:
        """(n_points,) int64 instance id of every map point, -1 for none."""
        out = np.full(n_points, -1, np.int64)
        for k, pts in self._members.items():
            out[pts[pts < n_points]] = k
        return out

    def recluster(self, xyz: np.ndarray, labels: np.ndarray, label_names: list[str], usable: np.ndarray,
                  obs_point: np.ndarray, obs_det: np.ndarray, det_label: np.ndarray, det_kf: np.ndarray) -> None:
        """Cluster labelled points per class and carry instance ids over by overlap.

        xyz: (M, 3) float64 world metres of every map point. labels: (M,) int64 index into
        ``label_names`` (0 = background). usable: (M,) bool points that may join an instance (alive).
        obs_point, obs_det: (P,) int64 pairs "point fell inside detection" (global detection ids);
        det_label, det_kf: (D,) int64 label index and keyframe id of each detection.
        """
        cfg = self.cfg
        old = self.point_instance(len(xyz))
        new_members: dict[int, np.ndarray] = {}
        new_class: dict[int, str] = {}
        for c in np.unique(labels[usable & (labels > 0)]):
            pts = np.nonzero(usable & (labels == c))[0]
            if len(pts) < cfg.min_points:
                continue
            comps = self._components(xyz[pts], pts, obs_point, obs_det, det_label == c)
            det_sets = _detection_sets(obs_point, obs_det, det_label == c, det_kf)
            groups = self._merge_overlapping([pts[comps == k] for k in np.unique(comps)], xyz, det_sets)
            groups = [g for g in groups if len(g) >= cfg.min_points and len(set(det_sets(g).values())) >= cfg.min_keyframes]
            for g in sorted(groups, key=len, reverse=True):
                k = self._inherit_id(g, old, new_members, label_names[c])
                new_members[k] = g
                new_class[k] = label_names[c]
        self._members, self._class = new_members, new_class

    def _components(self, xyz: np.ndarray, pts: np.ndarray, obs_point, obs_det, det_of_class) -> np.ndarray:
        n = len(pts)
        pairs = cKDTree(xyz).query_pairs(self.cfg.cluster_radius_m, output_type="ndarray")
        if len(pairs) and self.cfg.require_coobservation:
            # Point x detection incidence of this class; neighbours must share a detection.
            local = np.full(int(pts.max()) + 1, -1, np.int64)
            local[pts] = np.arange(n)
            sel = (obs_point <= pts.max()) & (local[np.minimum(obs_point, pts.max())] >= 0) & det_of_class[obs_det]
            rows, cols = local[obs_point[sel]], obs_det[sel]
            A = csr_matrix((np.ones(len(rows), np.float32), (rows, cols)), shape=(n, len(det_of_class)))
            A.data[:] = 1.0
            shared = np.asarray(A[pairs[:, 0]].multiply(A[pairs[:, 1]]).sum(axis=1)).reshape(-1) > 0
            pairs = pairs[shared]
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else coo_matrix((n, n))
        return connected_components(g, directed=False)[1]

    def _merge_overlapping(self, groups: list[np.ndarray], xyz: np.ndarray, det_sets: callable) -> list[np.ndarray]:
        """Union groups (point id arrays) of which ``merge_fraction`` of the smaller lies within the
        radius of the larger, or that passed the same detections' depth gates in at least
        ``merge_shared_keyframes`` keyframes and lie within ``merge_gap_m`` of each other (parts of
        one object split by an untextured stretch). det_sets(points) -> {detection id: keyframe id}."""
        cfg = self.cfg
        r, groups = cfg.cluster_radius_m, sorted(groups, key=len, reverse=True)
        parent = list(range(len(groups)))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        dets: dict[int, dict[int, int]] = {}

        def det_of(i: int) -> dict[int, int]:
            if i not in dets:
                dets[i] = det_sets(groups[i])
            return dets[i]

        reach = max(r, cfg.merge_gap_m)
        if not groups:
            return []
        # Each pair's decision depends on the two groups alone, so the union (the connected groups)
        # does not depend on the order: all candidates of a group are measured in one query.
        for i, js in _overlapping_boxes(groups, xyz, reach):
            js = [j for j in js if find(i) != find(j)]
            if not js:
                continue
            members, starts, sizes = _concatenated([groups[j] for j in js])
            dist, _ = cKDTree(xyz[groups[i]]).query(xyz[members], distance_upper_bound=reach)
            within = np.add.reduceat((dist <= r).astype(np.int64), starts) / sizes
            seen = np.add.reduceat(np.isfinite(dist).astype(np.int64), starts) > 0
            for j, w, s_ in zip(js, within.tolist(), seen.tolist()):
                if w >= cfg.merge_fraction:
                    parent[find(j)] = find(i)
                elif s_:
                    di, dj = det_of(i), det_of(j)
                    if len({di[d] for d in di.keys() & dj.keys()}) >= cfg.merge_shared_keyframes:
                        parent[find(j)] = find(i)
        merged: dict[int, list[np.ndarray]] = {}
        for i, g in enumerate(groups):
            merged.setdefault(find(i), []).append(g)
        return [np.sort(np.concatenate(v)) for v in merged.values()]

    def _inherit_id(self, group: np.ndarray, old: np.ndarray, taken: dict, class_name: str) -> int:
        prev = old[group]
        prev = prev[prev >= 0]
        cands = []
        if len(prev):
            ids, counts = np.unique(prev, return_counts=True)
            for k, cnt in zip(ids, counts):
                k = int(k)
                if self._class.get(k) == class_name and cnt >= self.cfg.keep_overlap * min(len(group), len(self._members[k])):
                    cands.append(k)
        free = sorted(k for k in cands if k not in taken)
        if free:
            keep = free[0]  # the oldest id survives a merge
            for k in free[1:]:
                self.merged.append((k, keep))
                log.info("object %d (%s) merged into %d", k, class_name, keep)
            return keep
        k = self._next_id
        self._next_id += 1
        return k

    def instances(self, xyz: np.ndarray, probs_of: callable, det_info: callable, up: np.ndarray | None = None,
                  background: np.ndarray | None = None, floor_height: float | None = None) -> list[ObjectInstance]:
        """Instances with boxes from the current positions ``xyz`` (M, 3).

        probs_of(point_ids, class_name) -> (N,) fused probabilities; det_info(point_ids, class_name)
        -> (mean detection score, keyframe ids, bottom cut in every detection, top cut in every
        detection). up: (3,) world up for upright boxes, or None. background: (B, 3) world points
        labelled background, for support completion (None = no completion). floor_height: height
        (along ``up``) of the map's floor, the support used where none is found under an object.
        """
        cfg = self.cfg
        out = []
        for k in self.instance_ids:
            pts = self._members[k]
            name = self._class[k]
            center, size, R = oriented_box(xyz[pts], cfg.box_quantile, up)
            score, kfs, bottom_cut, top_cut = det_info(pts, name)
            ext = 0.0
            if cfg.support_completion and up is not None and background is not None and bottom_cut and not top_cut:
                center, size, ext = self._complete_to_support(center, size, R, background, floor_height)
            out.append(ObjectInstance(k, name, score, float(np.mean(probs_of(pts, name))), center, size, R, pts.copy(), kfs, ext))
        return out

    def _complete_to_support(self, center: np.ndarray, size: np.ndarray, R: np.ndarray, background: np.ndarray,
                             floor_height: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """Extend an upright box (R[:, 2] = up) down to the supporting surface below it.

        The surface is the densest 3 cm height bin of the background points under the footprint (plus
        a margin), between the box bottom and ``support_max_gap_m`` below; it needs
        ``support_min_points`` points and half of those below the box (a level surface, not the
        object's own unlabelled sides). Without one, the floor (``floor_height`` along R[:, 2]) if it
        lies in that range. Returns the new centre, size and the extension in metres (0 when no surface is found).
        """
        cfg = self.cfg
        local = (background - center) @ R
        half = size / 2
        bottom = -half[2]
        sel = ((np.abs(local[:, 0]) <= half[0] + cfg.support_margin_m) & (np.abs(local[:, 1]) <= half[1] + cfg.support_margin_m)
               & (local[:, 2] < bottom - 0.03) & (local[:, 2] >= bottom - cfg.support_max_gap_m))
        surface = None
        if sel.sum() >= cfg.support_min_points:
            h = local[sel, 2]
            bins = np.floor((h - bottom) / 0.03).astype(np.int64)  # negative: below the box
            ids, counts = np.unique(bins, return_counts=True)
            if counts.max() >= max(cfg.support_min_points, 0.5 * len(h)):  # one level, not a vertical side
                surface = float(np.median(h[bins == ids[np.argmax(counts)]]))
        if surface is None and floor_height is not None:
            floor_local = floor_height - float(center @ R[:, 2])
            if bottom - cfg.support_max_gap_m <= floor_local < bottom - 0.03:
                surface = floor_local
        if surface is None:
            return center, size, 0.0
        ext = bottom - surface
        new_size = size.copy()
        new_size[2] += ext
        return center - R[:, 2] * (ext / 2), new_size, float(ext)


def _overlapping_boxes(groups: list[np.ndarray], xyz: np.ndarray, reach: float, block: int = 256) -> list[tuple[int, list[int]]]:
    """For each group i (non-empty point id arrays) with any, the later groups j > i whose bounding
    boxes, each grown by ``reach``, overlap its box: the candidates for merging, in order.

    Boxes by one ``reduceat`` over the concatenated groups and the overlaps by blocks of rows
    against all groups, instead of two reductions and a vector test per group (a recluster of
    KITTI 07's final map has about 2900 groups, and that loop was a third of its time)."""
    members, starts, _ = _concatenated(groups)
    pts = xyz[members]
    lo = np.minimum.reduceat(pts, starts, axis=0) - reach
    hi = np.maximum.reduceat(pts, starts, axis=0) + reach
    out: list[tuple[int, list[int]]] = []
    n = len(groups)
    for b in range(0, n, block):
        rows = np.arange(b, min(b + block, n))
        near = np.all(lo[rows, None] <= hi[None], axis=2) & np.all(lo[None] <= hi[rows, None], axis=2)
        near &= np.arange(n)[None] > rows[:, None]
        for r, row in zip(rows.tolist(), near):
            js = np.flatnonzero(row)
            if len(js):
                out.append((r, js.tolist()))
    return out


def _concatenated(groups: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The non-empty arrays ``groups`` end to end, with each one's start and size there (for ``reduceat``)."""
    sizes = np.fromiter((len(g) for g in groups), np.int64, len(groups))
    return np.concatenate(groups), np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes
