"""The covisibility graph: keyframes linked by the number of map points they both observe.

As in ORB-SLAM (Mur-Artal et al. 2015, Sec. III-D), an edge's weight is the number of shared map
points; the local map of tracking and the window of local bundle adjustment come from a
keyframe's strongest neighbours instead of "the last N keyframes". Connections are recomputed
from the points' observations whenever a keyframe gains or loses observations.
"""

from __future__ import annotations

from itertools import chain

import numpy as np

from slam.map import Keyframe, MapPoints


class CovisibilityGraph:
    """Symmetric keyframe graph: ``weight(i, j)`` = map points observed by both (module docstring)."""

    def __init__(self) -> None:
        self._w: dict[int, dict[int, int]] = {}

    def __contains__(self, kf_id: int) -> bool:
        return kf_id in self._w

    def __len__(self) -> int:
        return len(self._w)

    def weight(self, i: int, j: int) -> int:
        return self._w.get(i, {}).get(j, 0)

    def update(self, kf: Keyframe, points: MapPoints) -> None:
        """Recompute ``kf``'s edges from the observations of the points it observes."""
        ids = kf.point_ids[kf.point_ids >= 0]
        ids = ids[points.alive[ids]]
        obs = points.obs
        others = np.fromiter(chain.from_iterable(obs[p] for p in ids.tolist()), np.int64)  # keyframe ids
        counts = np.bincount(others)
        if kf.id < len(counts):
            counts[kf.id] = 0
        nz = np.nonzero(counts)[0]
        new = dict(zip(nz.tolist(), counts[nz].tolist()))
        for j in self._w.get(kf.id, {}):
            if j not in new and j in self._w:
                self._w[j].pop(kf.id, None)
        self._w[kf.id] = new
        for j, c in new.items():
            self._w.setdefault(j, {})[kf.id] = c

    def edges(self) -> np.ndarray:
        """Every edge once: (E, 3) int64 rows (i, j, weight) with i < j; keyframes without edges are listed as (i, i, 0)."""
        rows = [(i, j, c) for i, nb in self._w.items() for j, c in nb.items() if i < j]
        rows += [(i, i, 0) for i, nb in self._w.items() if not nb]
        return np.array(sorted(rows), np.int64).reshape(-1, 3)

    def set_edges(self, edges: np.ndarray) -> None:
        """Replace the graph by ``edges`` (E, 3) as ``edges()`` gives them (a loaded map)."""
        self._w = {}
        for i, j, c in np.asarray(edges, np.int64).tolist():
            self._w.setdefault(i, {})
            if i != j:
                self._w[i][j] = c
                self._w.setdefault(j, {})[i] = c

    def remove(self, kf_id: int) -> None:
        """Drop a keyframe and its edges (keyframe culling)."""
        for j in self._w.pop(kf_id, {}):
            self._w.get(j, {}).pop(kf_id, None)

    def neighbors(self, kf_id: int, min_weight: int = 1, n: int | None = None) -> list[int]:
        """Covisible keyframes of ``kf_id`` with weight >= ``min_weight``, strongest first (at most ``n``)."""
        items = [(c, j) for j, c in self._w.get(kf_id, {}).items() if c >= min_weight]
        items.sort(reverse=True)
        return [j for _, j in items[:n]]

    def local_window(self, kf_id: int, n_local: int, min_weight: int) -> list[int]:
        """``kf_id`` and its strongest covisible keyframes, then neighbours of neighbours, ``n_local`` in all.

        This is ORB-SLAM's local keyframe set (``UpdateLocalKeyFrames``): the current keyframe's
        neighbours first; when they do not fill the window, their own best neighbours.
        """
        out = [kf_id]
        seen = {kf_id}
        for j in self.neighbors(kf_id, min_weight):
            if len(out) >= n_local:
                return out
            out.append(j)
            seen.add(j)
        for j in list(out[1:]):
            for k in self.neighbors(j, min_weight, n=10):
                if len(out) >= n_local:
                    return out
                if k not in seen:
                    out.append(k)
                    seen.add(k)
        return out
