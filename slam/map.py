"""The map's data: keyframes and multi-view map points with their observations.

A map point is observed by several keyframes: ``MapPoints.obs[p]`` maps keyframe id -> keypoint
index, and each keyframe's ``point_ids[k]`` is the map point its keypoint ``k`` observes (-1 for
none). The two views are kept consistent by ``add_observation`` / ``erase_observation`` /
``replace``, the only places that change them. No I/O here.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from itertools import chain

import numpy as np

from slam.features import Features, hamming


@dataclass
class Keyframe:
    """A keyframe: its pose, features and which map point each keypoint observes.

    T_world_cam: (4, 4) float64. point_ids: (N,) int64 map point per keypoint, -1 for none.
    culled: removed by keyframe culling; it stays listed (results, pose graph) and its pose
    follows ``parent`` through ``T_parent_kf`` (4, 4) float64. map_id: the map of the atlas it
    belongs to (a new map starts after tracking loss; a merge relabels the merged map's keyframes).
    """

    id: int
    frame_index: int
    timestamp_s: float
    T_world_cam: np.ndarray
    features: Features
    point_ids: np.ndarray
    culled: bool = False
    parent: int | None = None
    T_parent_kf: np.ndarray | None = None
    map_id: int = 0


_FIELDS = ("xyz", "desc", "normal", "weight", "ref_kf", "last_kf", "n_visible", "n_found", "alive", "color")


class MapPoints:
    """Struct of arrays for all map points; grows at keyframes, never shrinks (dead points are flagged).

    xyz: (M, 3) float64 world metres. desc: (M, 32) uint8 representative descriptor (ORB-SLAM's
    distinctive descriptor: the observation with the least median distance to the others).
    normal: (M, 3) float64 unit mean viewing direction (world). weight: (M,) fused inverse
    variance of the depth measurements. ref_kf: (M,) keyframe the point moves with under pose
    corrections (its first observer). last_kf: (M,) last keyframe that observed it. n_visible /
    n_found: (M,) predicted visibilities and successful matches. alive: (M,) bool. color: (M, 3)
    uint8 RGB. obs: per point, keyframe id -> keypoint index.
    """

    def __init__(self) -> None:
        self.xyz = np.zeros((0, 3))
        self.desc = np.zeros((0, 32), np.uint8)
        self.normal = np.zeros((0, 3))
        self.weight = np.zeros(0)
        self.ref_kf = np.zeros(0, np.int64)
        self.last_kf = np.zeros(0, np.int64)
        self.n_visible = np.zeros(0, np.int64)
        self.n_found = np.zeros(0, np.int64)
        self.alive = np.zeros(0, bool)
        self.color = np.zeros((0, 3), np.uint8)
        self.obs: list[dict[int, int]] = []

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def n_alive(self) -> int:
        return int(self.alive.sum())

    def live_ids(self, point_ids: Iterable[np.ndarray], exclude: np.ndarray | None = None) -> np.ndarray:
        """The sorted unique ids of the live points in the arrays ``point_ids`` (keyframes' keypoint ->
        point tables, -1 = none), less those in ``exclude``: a mask over the map, not a sort of the ids
        (a frame's local map and every fusion search ask for one)."""
        pick = np.zeros(len(self) + 1, bool)  # the last entry takes the -1s
        for ids in point_ids:
            pick[ids] = True
        if exclude is not None:
            pick[exclude] = False
        return np.flatnonzero(pick[:-1] & self.alive)

    def add(self, xyz: np.ndarray, desc: np.ndarray, weight: np.ndarray, kf_id: int, color: np.ndarray) -> np.ndarray:
        """Append points (without observations: see ``add_observation``); returns their ids (K,) int64.

        The arrays are views of buffers that grow by doubling, so adding a keyframe's points costs
        what they are, not a copy of the whole map (a long run adds ~1000 points to ~10^5 per keyframe).
        """
        k = len(xyz)
        n = len(self)
        ids = np.arange(n, n + k, dtype=np.int64)
        new = {"xyz": xyz, "desc": desc, "normal": 0.0, "weight": weight, "ref_kf": kf_id, "last_kf": kf_id,
               "n_visible": 1, "n_found": 1, "alive": True, "color": color}
        buf = grow_views(self, _FIELDS, n + k)
        for f in _FIELDS:
            buf[f][n:n + k] = new[f]
        self.obs.extend({} for _ in range(k))
        return ids

    # ------------------------------------------------------------- observations
    def add_observations(self, kf: Keyframe, kp: np.ndarray) -> None:
        """Record that keyframe ``kf`` observes ``kf.point_ids[kp]`` at keypoints ``kp`` (K,) int64."""
        for k, p in zip(kp.tolist(), kf.point_ids[kp].tolist()):
            self.obs[p][kf.id] = k
        self.last_kf[kf.point_ids[kp]] = np.maximum(self.last_kf[kf.point_ids[kp]], kf.id)

    def erase_observation(self, kf: Keyframe, p: int) -> None:
        """Keyframe ``kf`` no longer observes point ``p``; a point left with no observation dies."""
        k = self.obs[p].pop(kf.id, None)
        if k is not None and kf.point_ids[k] == p:
            kf.point_ids[k] = -1
        if not self.obs[p]:
            self.alive[p] = False

    def kill(self, p: int, keyframes: list[Keyframe]) -> None:
        """Remove point ``p`` and all its observations."""
        for kf_id, k in self.obs[p].items():
            if keyframes[kf_id].point_ids[k] == p:
                keyframes[kf_id].point_ids[k] = -1
        self.obs[p] = {}
        self.alive[p] = False

    def replace(self, p_old: int, p_new: int, keyframes: list[Keyframe]) -> None:
        """Fuse duplicate ``p_old`` into ``p_new``: its observations move over unless the keyframe
        already observes ``p_new``; ``p_old`` dies (ORB-SLAM's ``MapPoint::Replace``)."""
        if p_old == p_new:
            return
        for kf_id, k in self.obs[p_old].items():
            kf = keyframes[kf_id]
            if kf_id in self.obs[p_new]:
                if kf.point_ids[k] == p_old:
                    kf.point_ids[k] = -1
            else:
                kf.point_ids[k] = p_new
                self.obs[p_new][kf_id] = k
        self.n_visible[p_new] += self.n_visible[p_old]
        self.n_found[p_new] += self.n_found[p_old]
        self.last_kf[p_new] = max(self.last_kf[p_new], self.last_kf[p_old])
        self.obs[p_old] = {}
        self.alive[p_old] = False

    def n_obs(self, ids: np.ndarray) -> np.ndarray:
        """Number of observing keyframes of each point ``ids`` (K,) -> (K,) int64."""
        return np.fromiter((len(self.obs[p]) for p in ids.tolist()), np.int64, len(ids))

    def update_descriptors_and_normals(self, ids: np.ndarray, keyframes: list[Keyframe], max_obs: int = 8) -> None:
        """Recompute the representative descriptor and the mean viewing direction of points ``ids``
        from their (up to ``max_obs`` latest) observations (ORB-SLAM's ComputeDistinctiveDescriptors
        and UpdateNormalAndDepth), vectorised over points."""
        ids = np.unique(ids)
        ids = ids[self.alive[ids]]
        obs = self.obs
        n_obs = np.fromiter((len(obs[p]) for p in ids.tolist()), np.int64, len(ids))
        ids, n_obs = ids[n_obs > 0], n_obs[n_obs > 0]
        if len(ids) == 0:
            return
        D = np.zeros((len(ids), max_obs, 32), np.uint8)
        C = np.zeros((len(ids), max_obs, 3))
        valid = np.zeros((len(ids), max_obs), bool)
        # Every observation (point row, keyframe, keypoint) flat; per point its latest max_obs by
        # keyframe id, in ascending order (slots 0..).
        m = int(n_obs.sum())
        kf_all = np.fromiter(chain.from_iterable(obs[p].keys() for p in ids.tolist()), np.int64, m)
        kp_all = np.fromiter(chain.from_iterable(obs[p].values() for p in ids.tolist()), np.int64, m)
        row_all = np.repeat(np.arange(len(ids)), n_obs)
        order = np.lexsort((kf_all, row_all))
        kf_all, kp_all = kf_all[order], kp_all[order]
        ends = np.cumsum(n_obs)
        from_end = np.repeat(ends, n_obs) - np.arange(m)  # 1 for a point's last observation
        keep = from_end <= max_obs
        rows, kf_of, kp_of = row_all[keep], kf_all[keep], kp_all[keep]
        slots = np.minimum(n_obs, max_obs)[rows] - from_end[keep]
        # Gathered one keyframe at a time: a few dozen array copies instead of one per observation.
        order = np.argsort(kf_of, kind="stable")
        starts = np.flatnonzero(np.r_[True, kf_of[order][1:] != kf_of[order][:-1]])
        for sel in np.split(order, starts[1:]):
            kf = keyframes[int(kf_of[sel[0]])]
            D[rows[sel], slots[sel]] = kf.features.desc[kp_of[sel]]
            C[rows[sel], slots[sel]] = kf.T_world_cam[:3, 3]
        valid[rows, slots] = True
        # Pairwise Hamming distances within each point's observations; the median over valid ones.
        a = D[:, :, None, :].repeat(max_obs, 2).reshape(-1, 32)
        b = D[:, None, :, :].repeat(max_obs, 1).reshape(-1, 32)
        d = hamming(a, b).reshape(len(ids), max_obs, max_obs)
        pair_ok = valid[:, :, None] & valid[:, None, :]
        # Median over the valid entries of each row: unused slots sort last.
        d = np.sort(np.where(pair_ok, d, 10_000), axis=2)
        n_valid = valid.sum(1)
        med = np.take_along_axis(d, ((n_valid - 1) // 2)[:, None, None].repeat(max_obs, 1), axis=2)[:, :, 0].astype(np.float64)
        med[~valid] = np.inf
        best = np.argmin(med, axis=1)
        self.desc[ids] = D[np.arange(len(ids)), best]
        rays = self.xyz[ids][:, None, :] - C
        rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
        n = (rays * valid[:, :, None]).sum(1)
        self.normal[ids] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def grow_views(owner, names: tuple[str, ...], n: int) -> dict[str, np.ndarray]:
    """Lengthen ``owner``'s arrays ``names`` (all of one length) to ``n`` rows, the new rows zero.

    The arrays are views of buffers (``owner._buf``) that grow by doubling, so growing by k rows
    costs k rows, not a copy of every array (a map grows by ~1000 points a keyframe to ~10^5).
    Returns the buffers.
    """
    m = len(getattr(owner, names[0]))
    buf = getattr(owner, "_buf", None)
    if buf is None or n > len(buf[names[0]]) or any(getattr(owner, f).base is not buf[f] for f in names if m):
        cap = max(1024, 2 * n)
        buf = {f: np.zeros((cap,) + getattr(owner, f).shape[1:], getattr(owner, f).dtype) for f in names}
        for f in names:
            buf[f][:m] = getattr(owner, f)
        owner._buf = buf
    for f in names:
        buf[f][m:n] = 0
        setattr(owner, f, buf[f][:n])
    return buf
