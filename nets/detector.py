"""Building detectors by name: a registry (duplicate names refused), a config, ``build_detector``.

Names: ``fasterrcnn_resnet50_fpn_v2``, ``fasterrcnn_mobilenet_v3_large_fpn``,
``fasterrcnn_mobilenet_v3_large_320_fpn`` (torchvision COCO weights), ``yolox_nano`` and
``fastestdet`` (ONNX, run by OpenCV). Weights not given explicitly come from the weights registry
(``nets.weights``: found locally, else downloaded once and checked). The ground-truth
oracle of the synthetic scene is not a network and lives in ``maps.oracle``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from pydantic import BaseModel, ConfigDict, Field

from slam.detection import Detector
from slam.errors import DetectorError
from slam.labels import resolve_classes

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
    """Checkpoint or model file/folder; None = the registry's copy (``semslam weights list``)."""
    score_floor: float = Field(0.05, ge=0, le=1)
    """Keep detections at least this confident (kept as soft evidence, not hard decisions)."""
    classes: list[str] | str | None = None
    """Class filter: names and presets (``coco``, ``voc``, ``indoor5``) in any known spelling; None = all."""
    options: dict = Field(default_factory=dict)
    """Detector-specific options (``min_size`` for Faster R-CNN, ``nms_iou`` and ``num_threads`` for the ONNX models)."""


def registry_weights(name: str) -> Path:
    """The registry's verified copy of ``name`` (downloaded on first use unless offline), as a ``DetectorError``."""
    from nets.weights import require
    from slam.errors import WeightsError

    try:
        return require(name)
    except WeightsError as e:
        raise DetectorError(str(e)) from None


def _onnx_weights(name: str, weights: str | None) -> Path:
    return Path(weights).expanduser() if weights is not None else registry_weights(name)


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

    return YoloxNano(_onnx_weights("yolox_nano", weights), score_floor, classes, **options)


@register_detector("fastestdet")
def _fastestdet(weights, score_floor, classes, **options):
    from nets.detector_onnx import FastestDet

    return FastestDet(_onnx_weights("fastestdet", weights), score_floor, classes, **options)
