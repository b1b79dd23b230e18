"""Building detectors by name: a registry (duplicate names refused), a config, ``build_detector``.

Names: ``fasterrcnn_resnet50_fpn_v2``, ``fasterrcnn_mobilenet_v3_large_fpn``,
``fasterrcnn_mobilenet_v3_large_320_fpn`` (torchvision, COCO weights from a local file or the
torch hub cache), ``yolox_nano`` and ``fastestdet`` (ONNX, run by OpenCV). The ground-truth
oracle of the synthetic scene is not a network and lives in ``maps.oracle``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from pydantic import BaseModel, ConfigDict, Field

from slam.detection import Detector
from slam.errors import DetectorError
from slam.labels import resolve_classes
from slam.paths import shared_dir

_REGISTRY: dict[str, Callable[..., Detector]] = {}


def register_detector(name: str) -> Callable:
    """Decorator registering a detector factory ``fn(weights, score_floor, classes, **options)``."""

    def deco(fn):
        if name in _REGISTRY:
            raise ValueError(f"detector {name!r} is already registered")
        _REGISTRY[name] = fn
        return fn

    return deco


def available_detectors() -> list[str]:
    return sorted(_REGISTRY)


class DetectorConfig(BaseModel):
    """Which detector runs on keyframes."""

    model_config = ConfigDict(extra="forbid")

    name: str = "yolox_nano"
    """Detector name (``available_detectors()``)."""
    weights: str | None = None
    """Checkpoint or model file/folder; None searches the default places (``default_weight_dirs``)."""
    score_floor: float = Field(0.05, ge=0, le=1)
    """Keep detections at least this confident (kept as soft evidence, not hard decisions)."""
    classes: list[str] | str | None = None
    """Class filter: names and presets (``coco``, ``voc``, ``indoor5``) in any known spelling; None = all."""
    options: dict = Field(default_factory=dict)
    """Detector-specific options (``min_size`` for Faster R-CNN, ``nms_iou`` for the ONNX models)."""


def default_weight_dirs() -> list[Path]:
    """Folders searched for ONNX models: ``$SEMSLAM_WEIGHTS``, ``<repo>/../shared/weights``, ``~/.cache/semslam/weights``."""
    dirs = []
    if os.environ.get("SEMSLAM_WEIGHTS"):
        dirs.append(Path(os.environ["SEMSLAM_WEIGHTS"]))
    dirs.append(shared_dir() / "weights")
    dirs.append(Path.home() / ".cache" / "semslam" / "weights")
    return dirs


def _onnx_weights(name: str, file_name: str, weights: str | None) -> Path:
    if weights is not None:
        return Path(weights).expanduser()
    for d in default_weight_dirs():
        for p in (d / name / file_name, d / file_name):
            if p.is_file():
                return p
    where = ", ".join(str(d / name) for d in default_weight_dirs())
    raise DetectorError(f"{name}: model file {file_name} not found; put it in one of: {where} (or pass its path)")


def build_detector(name: str | DetectorConfig, weights: str | None = None, score_floor: float = 0.05,
                   classes: list[str] | str | None = None, **options) -> Detector:
    """A detector by name (or from a ``DetectorConfig``); raises ``DetectorError`` when it cannot be built."""
    if isinstance(name, DetectorConfig):
        cfg = name
        name, weights, score_floor, classes, options = cfg.name, cfg.weights, cfg.score_floor, cfg.classes, {**cfg.options, **options}
    if name not in _REGISTRY:
        hint = " (the ground-truth oracle is maps.oracle.OracleDetector)" if name == "oracle" else ""
        raise DetectorError(f"unknown detector {name!r}; expected one of {', '.join(available_detectors())}{hint}")
    return _REGISTRY[name](weights, score_floor, resolve_classes(classes), **options)


def _frcnn_factory(arch: str):
    def make(weights, score_floor, classes, **options):
        from nets.detector_frcnn import FasterRCNNDetector

        return FasterRCNNDetector(arch, weights, score_floor, classes, **options)

    return make


for _arch in ("fasterrcnn_resnet50_fpn_v2", "fasterrcnn_mobilenet_v3_large_fpn", "fasterrcnn_mobilenet_v3_large_320_fpn"):
    register_detector(_arch)(_frcnn_factory(_arch))


@register_detector("yolox_nano")
def _yolox(weights, score_floor, classes, **options):
    from nets.detector_onnx import YoloxNano

    return YoloxNano(_onnx_weights("yolox_nano", YoloxNano.file_name, weights), score_floor, classes, **options)


@register_detector("fastestdet")
def _fastestdet(weights, score_floor, classes, **options):
    from nets.detector_onnx import FastestDet

    return FastestDet(_onnx_weights("fastestdet", FastestDet.file_name, weights), score_floor, classes, **options)
