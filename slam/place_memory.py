"""The place-recognition database of a map: every keyframe's place descriptor, kept for saving and relocalisation.

Loop closing stores each keyframe's descriptor in its ``PlaceEncoder`` (BoW vector, GeM vector,
MetricNet patch vectors); encoders keep them in their own index structures (an inverted file, a
matrix) that are not meant to be serialised. ``PlaceMemory`` wraps the encoder, forwards every
call and keeps a copy of what was added, so that a saved map carries its place database
(``maps.map_file``) and a loaded one refills a fresh encoder with ``restore`` without the images.
It also answers relocalisation's question, "which keyframes look like this image?"
(ORB-SLAM2's ``KeyFrameDatabase::DetectRelocalizationCandidates``), over all keyframes.
"""

from __future__ import annotations

import numpy as np


class PlaceMemory:
    """A ``PlaceEncoder`` (``slam.loop_closing``) that remembers what it stored.

    ``ids``: keyframe ids in insertion order; ``descriptors``: the matching arrays, each as the
    encoder's ``encode`` returned it.
    """

    def __init__(self, encoder) -> None:
        self.encoder = encoder
        self.ids: list[int] = []
        self.descriptors: list[np.ndarray] = []
        if hasattr(encoder, "min_score"):
            self.min_score = encoder.min_score

    @property
    def kind(self) -> str:
        """The wrapped encoder's class name (a saved database only fits the same kind)."""
        return type(self.encoder).__name__

    def __len__(self) -> int:
        return len(self.ids)

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        return self.encoder.encode(rgb)

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        self.encoder.add(kf_id, descriptor)
        self.ids.append(int(kf_id))
        self.descriptors.append(np.asarray(descriptor))

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.encoder.query(descriptor)

    def restore(self, ids: np.ndarray, descriptors: list[np.ndarray]) -> None:
        """Refill the encoder with a saved database: ids (P,) int64, one descriptor per id."""
        for k, d in zip(np.asarray(ids, np.int64).tolist(), descriptors):
            self.add(k, d)

    def candidates(self, rgb: np.ndarray, n: int, exclude: set[int] | None = None) -> list[int]:
        """The ``n`` best-scoring stored keyframes for image rgb (H, W, 3) uint8, best first."""
        if not self.ids:
            return []
        ids, scores = self.query(self.encode(rgb))
        ids, scores = np.asarray(ids, np.int64), np.asarray(scores, np.float64)
        order = np.argsort(-scores, kind="stable")
        out = [int(ids[i]) for i in order if not exclude or int(ids[i]) not in exclude]
        return out[:n]
