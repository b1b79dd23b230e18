"""Small COCO detectors in ONNX, run by onnxruntime: YOLOX-Nano and FastestDet.

Each model keeps its own pre- and post-processing (``../shared/weights/*/SOURCE.txt``):

- **YOLOX-Nano** (Megvii, Apache-2.0): input 1x3x416x416 float32 **BGR 0..255**, letterboxed
  (resize keeping aspect, image at the top-left, padding value 114). Output (1, 3549, 85) per
  anchor point of the stride 8/16/32 grids: (x, y) offsets in grid cells, log (w, h) in strides,
  objectness and 80 class probabilities (already sigmoided). Decode: ``xy = (xy + grid) * stride``,
  ``wh = exp(wh) * stride``; score = objectness x class probability.
- **FastestDet** (BSD-3): input 1x3x352x352 float32 **BGR / 255**, plain resize. Output
  (1, 85, 22, 22): objectness (sigmoid), (x, y) offsets (tanh, in cells), (w, h) (sigmoid, fraction
  of the image) and 80 class probabilities (softmax); score = obj^0.6 * cls^0.4 of the best class.

Both then keep detections above the score floor and run per-class NMS (IoU 0.45). The networks run
in onnxruntime (the depth network's runtime too), on one thread by default: beside the tracker that is
what a keyframe listener gets. On this 2-core CPU, one thread, a forward pass took 22.4 ms (YOLOX-Nano)
and 7.2 ms (FastestDet) against 31.9 and 13.4 ms in OpenCV's DNN module, outputs equal to 1e-4; with two
threads 18.7 / 4.9 against 22.8 / 7.8 ms.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from slam.detection import Detections
from slam.errors import DetectorError
from slam.labels import COCO_CLASSES, canonical_name

log = logging.getLogger(__name__)


def read_class_names(path: Path) -> list[str]:
    """Class names, one per line, in canonical spelling."""
    return [canonical_name(n) for n in path.read_text().splitlines() if n.strip()]


class OnnxDetector:
    """Common part: the network, class names, the score floor, class filter and NMS."""

    input_size = 416
    file_name = ""
    names_file = ""

    def __init__(self, weights: str | Path, score_floor: float = 0.05, classes: list[str] | None = None,
                 nms_iou: float = 0.45, max_detections: int = 100, num_threads: int = 1):
        path = Path(weights)
        if path.is_dir():
            path = path / self.file_name
        if not path.is_file():
            raise DetectorError(f"{self.name}: model file {path} not found (expected {self.file_name})")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = int(num_threads), 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 (onnxruntime raises its own types for a bad file)
            raise DetectorError(f"{self.name}: onnxruntime cannot read {path}: {str(e).strip().splitlines()[-1]}") from None
        self._input = self.session.get_inputs()[0].name
        names_path = path.parent / self.names_file
        self.class_names = read_class_names(names_path) if names_path.is_file() else list(COCO_CLASSES)
        if len(self.class_names) != 80:
            raise DetectorError(f"{names_path}: expected 80 class names, found {len(self.class_names)}")
        self.weights = path
        self.score_floor, self.nms_iou, self.max_detections = score_floor, nms_iou, max_detections
        self._wanted = None if classes is None else np.array([n in set(classes) for n in self.class_names])

    def _forward(self, blob: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self._input: blob})[0]

    def _finish(self, boxes: np.ndarray, scores: np.ndarray, cls: np.ndarray, w: int, h: int) -> Detections:
        """Clip, filter by floor and classes, per-class NMS. boxes (N, 4) xyxy pixels of the input image."""
        keep = scores >= self.score_floor
        if self._wanted is not None:
            keep &= self._wanted[cls]
        boxes, scores, cls = boxes[keep], scores[keep], cls[keep]
        boxes = np.clip(boxes, 0, [w, h, w, h]).astype(np.float32)
        ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        boxes, scores, cls = boxes[ok], scores[ok], cls[ok]
        if len(boxes):
            xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
            idx = cv2.dnn.NMSBoxesBatched(xywh.tolist(), scores.tolist(), cls.tolist(), self.score_floor, self.nms_iou)
            idx = np.asarray(idx, np.int64).reshape(-1)
            idx = idx[np.argsort(-scores[idx])][: self.max_detections]
            boxes, scores, cls = boxes[idx], scores[idx], cls[idx]
        return Detections(boxes, cls, scores, self.class_names, source=self.name)


class YoloxNano(OnnxDetector):
    """YOLOX-Nano, COCO (see the module docstring)."""

    name = "yolox_nano"
    input_size = 416
    file_name = "yolox_nano.onnx"
    names_file = "coco_classes.txt"
    strides = (8, 16, 32)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        grids, strides = [], []
        for s in self.strides:
            n = self.input_size // s
            yy, xx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
            grids.append(np.stack([xx, yy], axis=-1).reshape(-1, 2))
            strides.append(np.full((n * n, 1), s))
        self._grid = np.concatenate(grids).astype(np.float32)
        self._stride = np.concatenate(strides).astype(np.float32)

    def detect(self, rgb: np.ndarray) -> Detections:
        """rgb: (H, W, 3) uint8. Boxes in the pixels of ``rgb``."""
        h, w = rgb.shape[:2]
        s = self.input_size
        r = min(s / h, s / w)
        nh, nw = int(round(h * r)), int(round(w * r))
        canvas = np.full((s, s, 3), 114, np.uint8)
        canvas[:nh, :nw] = cv2.resize(rgb[:, :, ::-1], (nw, nh), interpolation=cv2.INTER_LINEAR)
        blob = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32)
        out = self._forward(blob).reshape(-1, 85)
        xy = (out[:, :2] + self._grid) * self._stride
        wh = np.exp(np.minimum(out[:, 2:4], 10.0)) * self._stride
        boxes = np.concatenate([xy - wh / 2, xy + wh / 2], axis=1) / r
        cls_scores = out[:, 4:5] * out[:, 5:]
        cls = np.argmax(cls_scores, axis=1)
        scores = cls_scores[np.arange(len(cls)), cls]
        return self._finish(boxes, scores.astype(np.float32), cls, w, h)


class FastestDet(OnnxDetector):
    """FastestDet, COCO (see the module docstring)."""

    name = "fastestdet"
    input_size = 352
    file_name = "FastestDet.onnx"
    names_file = "coco.names"

    def detect(self, rgb: np.ndarray) -> Detections:
        """rgb: (H, W, 3) uint8. Boxes in the pixels of ``rgb``."""
        h, w = rgb.shape[:2]
        s = self.input_size
        img = cv2.resize(rgb[:, :, ::-1], (s, s), interpolation=cv2.INTER_AREA)
        blob = np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
        fm = self._forward(blob)[0]  # (85, gh, gw)
        gh, gw = fm.shape[1:]
        fm = fm.reshape(85, -1).T
        obj, cls_p = fm[:, 0], fm[:, 5:]
        cls = np.argmax(cls_p, axis=1)
        scores = np.power(np.clip(obj, 0, 1), 0.6) * np.power(np.clip(cls_p[np.arange(len(cls)), cls], 0, 1), 0.4)
        gy, gx = np.divmod(np.arange(gh * gw), gw)
        cx = (gx + np.tanh(fm[:, 1])) / gw
        cy = (gy + np.tanh(fm[:, 2])) / gh
        bw, bh = _sigmoid(fm[:, 3]), _sigmoid(fm[:, 4])
        boxes = np.stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h], axis=1)
        return self._finish(boxes, scores.astype(np.float32), cls, w, h)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))
