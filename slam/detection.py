"""What the semantic map needs from an object detector: a small Protocol and its output type.

numpy only, so ``maps/`` and ``slam/`` use the type without torch; the networks live in ``nets/``
(``nets.build_detector``) and the ground-truth stand-in in ``maps.oracle``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from slam.labels import canonical_name
from slam.types import Frame


@dataclass
class Detections:
    """Detections on one image.

    boxes_xyxy: (K, 4) float32 pixels [x0, y0, x1, y1] of the image that was given to the
    detector. class_ids: (K,) int64 indices into ``class_names`` (the detector's label space,
    canonical names, see ``slam.labels``). scores: (K,) float32 in [0, 1]. masks: (K, H, W) bool
    instance masks, or None for box-only detectors.
    """

    boxes_xyxy: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray
    class_names: list[str]
    masks: np.ndarray | None = None
    source: str = ""
    """Which detector produced them (``oracle`` marks ground-truth stand-ins)."""
    extras: dict = field(default_factory=dict)
    """Detector-specific per-detection arrays (K,) (the oracle's ``instance_ids``), subset by ``select``."""

    def __post_init__(self) -> None:
        self.boxes_xyxy = np.asarray(self.boxes_xyxy, np.float32).reshape(-1, 4)
        self.class_ids = np.asarray(self.class_ids, np.int64).reshape(-1)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        k = len(self.boxes_xyxy)
        if len(self.class_ids) != k or len(self.scores) != k or (self.masks is not None and len(self.masks) != k):
            raise ValueError(f"detections: {k} boxes, {len(self.class_ids)} class ids, {len(self.scores)} scores"
                             + ("" if self.masks is None else f", {len(self.masks)} masks"))

    def __len__(self) -> int:
        return len(self.boxes_xyxy)

    @property
    def names(self) -> list[str]:
        """Class name of each detection (K,)."""
        return [self.class_names[i] for i in self.class_ids]

    @classmethod
    def empty(cls, class_names: list[str], source: str = "") -> "Detections":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32), list(class_names), source=source)

    def select(self, keep: np.ndarray) -> "Detections":
        """The subset ``keep`` ((K,) bool mask or index array)."""
        keep = np.asarray(keep)
        k = len(self)
        extras = {n: (v[keep] if isinstance(v, np.ndarray) and len(v) == k else v) for n, v in self.extras.items()}
        return Detections(self.boxes_xyxy[keep], self.class_ids[keep], self.scores[keep], self.class_names,
                          None if self.masks is None else self.masks[keep], self.source, extras)

    def filtered(self, score_floor: float = 0.0, classes: list[str] | None = None) -> "Detections":
        """Detections scoring at least ``score_floor`` whose class is in ``classes`` (canonical names; None = all)."""
        keep = self.scores >= score_floor
        if classes is not None:
            wanted = {canonical_name(c) for c in classes}
            keep &= np.array([canonical_name(n) in wanted for n in self.names], bool).reshape(-1)
        return self.select(keep)

    def to_json(self) -> list[dict]:
        """One dict per detection: class, score, box_xyxy (pixels)."""
        return [{"class": n, "score": round(float(s), 4), "box_xyxy": [round(float(v), 2) for v in b]}
                for n, s, b in zip(self.names, self.scores, self.boxes_xyxy)]


@runtime_checkable
class Detector(Protocol):
    """An object detector: an RGB image in, detections in its pixels out.

    ``class_names``: the label space of ``Detections.class_ids`` (canonical names).
    ``name``: a short identifier written into the results.
    """

    name: str
    class_names: list[str]

    def detect(self, rgb: np.ndarray) -> Detections:
        """rgb: (H, W, 3) uint8. Returns detections with boxes in the pixels of ``rgb``."""
        ...


def detect_frame(detector: Detector, frame: Frame) -> Detections:
    """Run ``detector`` on a frame: detectors that read more than pixels (the ground-truth oracle)
    implement ``detect_frame(frame)``; every other detector gets ``frame.rgb``."""
    fn = getattr(detector, "detect_frame", None)
    return fn(frame) if callable(fn) else detector.detect(frame.rgb)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of boxes a (N, 4) and b (M, 4), xyxy pixels (continuous edges) -> (N, M) float64."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
