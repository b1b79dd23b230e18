"""The ground-truth oracle: a stand-in detector that reads a synthetic frame's annotations.

It is NOT a detector. It returns the scene's true 2D boxes (and, optionally, true masks) with a
fixed score, so tests and the demo can exercise label fusion and object instances when no trained
detector is available. Everything it produces is marked ``source="oracle"`` and its ``name`` says
"oracle" wherever it is written (results, objects.json, logs).
"""

from __future__ import annotations

import numpy as np

from slam.detection import Detections
from slam.labels import COCO_CLASSES, canonical_name
from slam.types import Frame


class OracleDetector:
    """Ground-truth boxes of frames that carry ``annotations`` (the synthetic scene).

    score: the score given to every box. with_masks: also return the true instance masks.
    class_names: the label space (canonical names); annotation labels outside it are dropped.
    """

    name = "oracle (ground-truth boxes, not a detector)"
    is_oracle = True

    def __init__(self, score: float = 0.9, with_masks: bool = False, class_names: list[str] | None = None):
        self.score = float(score)
        self.with_masks = with_masks
        self.class_names = list(class_names) if class_names is not None else list(COCO_CLASSES)
        self._index = {n: i for i, n in enumerate(self.class_names)}

    def detect(self, rgb: np.ndarray) -> Detections:
        """Pixels alone carry no ground truth: the oracle needs ``detect_frame``."""
        raise TypeError("the oracle reads frame annotations; call detect_frame(frame) (slam.detection.detect_frame does)")

    def detect_frame(self, frame: Frame) -> Detections:
        """Boxes (K, 4) float32 pixels of the objects visible in ``frame``, score ``self.score``."""
        ann = frame.annotations or {}
        boxes = np.asarray(ann.get("boxes_xyxy", np.zeros((0, 4))), np.float32).reshape(-1, 4)
        labels = [canonical_name(n) for n in ann.get("labels", [])]
        keep = [i for i, n in enumerate(labels) if n in self._index]
        ids = np.array([self._index[labels[i]] for i in keep], np.int64)
        masks = None
        if self.with_masks and "instance_mask" in ann:
            inst = np.asarray(ann["instance_ids"])[keep]
            masks = np.stack([ann["instance_mask"] == k for k in inst]) if len(inst) else np.zeros((0, *ann["instance_mask"].shape), bool)
        return Detections(boxes[keep], ids, np.full(len(keep), self.score, np.float32), self.class_names, masks,
                          source="oracle", extras={"instance_ids": np.asarray(ann.get("instance_ids", []))[keep]})
