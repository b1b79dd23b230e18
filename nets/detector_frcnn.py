"""Faster R-CNN detectors from torchvision, three backbones (seed 003's accuracy-versus-cost study).

``fasterrcnn_resnet50_fpn_v2``, ``fasterrcnn_mobilenet_v3_large_fpn`` and
``fasterrcnn_mobilenet_v3_large_320_fpn``. COCO weights come from a checkpoint given explicitly,
else from the weights registry (``nets.weights``): torchvision's own file (``COCO_FILES``) in the
torch hub cache (``$TORCH_HOME/hub/checkpoints``, default ``~/.cache/torch/hub/checkpoints``), or
in ``$SEMSLAM_WEIGHTS`` / the semslam cache, downloaded through torchvision's weights API on first
use unless ``$SEMSLAM_OFFLINE`` is set. A fine-tuned checkpoint written by ``nets.train_detector`` (a dict
with ``model``, ``class_names``, ``arch``) loads the same way. Random weights are for tests and
cost benchmarks only (``allow_random=True``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from slam.detection import Detections
from slam.errors import DetectorError
from slam.labels import COCO_CLASSES, canonical_name

log = logging.getLogger(__name__)

ARCHS = ("fasterrcnn_resnet50_fpn_v2", "fasterrcnn_mobilenet_v3_large_fpn", "fasterrcnn_mobilenet_v3_large_320_fpn")

COCO_FILES = {
    "fasterrcnn_resnet50_fpn_v2": "fasterrcnn_resnet50_fpn_v2_coco-dd69338a.pth",
    "fasterrcnn_mobilenet_v3_large_fpn": "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth",
    "fasterrcnn_mobilenet_v3_large_320_fpn": "fasterrcnn_mobilenet_v3_large_320_fpn-907ea3f9.pth",
}
"""torchvision's COCO checkpoint file name of each architecture (``Weights.COCO_V1.url``)."""


def hub_checkpoint_dir() -> Path:
    """Where torchvision caches checkpoints: ``$TORCH_HOME/hub/checkpoints`` (default ``~/.cache/torch``)."""
    from nets.weights import torch_hub_dir

    return torch_hub_dir()


def coco_category_names() -> list[str]:
    """The 91 torchvision COCO category slots (``__background__`` and ``N/A`` included), canonical spelling."""
    from torchvision.models.detection import FasterRCNN_ResNet50_FPN_V2_Weights

    return [canonical_name(n) for n in FasterRCNN_ResNet50_FPN_V2_Weights.COCO_V1.meta["categories"]]


def build_frcnn_model(arch: str, num_classes: int = 91, frozen_bn: bool = False, **kwargs) -> nn.Module:
    """A torchvision Faster R-CNN with random weights (nothing downloaded).

    num_classes counts the background. frozen_bn: MobileNet backbones use FrozenBatchNorm2d, the
    layout of torchvision's trained checkpoints. kwargs go to ``FasterRCNN`` (min_size, max_size,
    box_score_thresh, ...).
    """
    from torchvision.models import detection
    from torchvision.ops import misc as misc_ops

    if arch not in ARCHS:
        raise DetectorError(f"unknown Faster R-CNN architecture {arch!r}; expected one of {', '.join(ARCHS)}")
    model = getattr(detection, arch)(weights=None, weights_backbone=None, num_classes=num_classes, **kwargs)
    if frozen_bn and "mobilenet" in arch:
        _replace_bn(model.backbone, misc_ops.FrozenBatchNorm2d)
    return model


def _replace_bn(module: nn.Module, frozen_cls) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, frozen_cls(child.num_features, eps=child.eps))
        else:
            _replace_bn(child, frozen_cls)


def find_weights(arch: str, weights: str | Path | None) -> Path:
    """The checkpoint to load: ``weights`` when given, else torchvision's COCO file from the registry."""
    if weights is not None:
        p = Path(weights).expanduser()
        if p.is_dir():
            p = p / COCO_FILES[arch]
        if not p.is_file():
            raise DetectorError(f"{arch}: weights file {p} not found")
        return p
    from nets.detector import registry_weights

    return registry_weights(arch)


class FasterRCNNDetector:
    """A torchvision Faster R-CNN behind the ``Detector`` protocol (CPU, eval mode, no grad).

    score_floor: detections below it are dropped inside the network (``box_score_thresh``).
    classes: canonical names to keep (None = all). min_size: shorter image side the network
    resizes to (None = the architecture's default: 800, or 320 for the 320 variant).
    """

    def __init__(self, arch: str, weights: str | Path | None = None, score_floor: float = 0.05,
                 classes: list[str] | None = None, min_size: int | None = None, allow_random: bool = False,
                 num_threads: int | None = None):
        self.name = arch
        self.arch = arch
        kw = {"box_score_thresh": score_floor}
        if min_size is not None:
            kw.update(min_size=min_size, max_size=max(min_size, int(min_size * 1333 / 800)))
        if weights is None and allow_random:
            model = build_frcnn_model(arch, 91, **kw)
            slot_names = coco_category_names()
            self.weights = None
            log.warning("%s: RANDOM weights (tests and cost benchmarks only)", arch)
        else:
            path = find_weights(arch, weights)
            try:
                ckpt = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as e:
                raise DetectorError(f"{path}: cannot read the checkpoint ({e})") from None
            if isinstance(ckpt, dict) and "model" in ckpt and "class_names" in ckpt:
                names = [canonical_name(n) for n in ckpt["class_names"]]
                state, slot_names = ckpt["model"], ["__background__", *names]
                if ckpt.get("arch", arch) != arch:
                    raise DetectorError(f"{path}: a {ckpt['arch']} checkpoint, not {arch}")
            else:
                state, slot_names = ckpt, coco_category_names()
            model = build_frcnn_model(arch, len(slot_names), frozen_bn=True, **kw)
            try:
                model.load_state_dict(state)
            except RuntimeError as e:
                raise DetectorError(f"{path}: does not fit {arch} ({str(e).splitlines()[0]})") from None
            self.weights = path
        self.model = model.eval()
        coco = slot_names == coco_category_names()
        self.class_names = list(COCO_CLASSES) if coco else list(slot_names[1:])
        index = {n: i for i, n in enumerate(self.class_names)}
        self._slot_to_class = np.array([index.get(n, -1) for n in slot_names], np.int64)
        self._wanted = None if classes is None else set(classes)
        self.num_threads = num_threads

    @torch.no_grad()
    def detect(self, rgb: np.ndarray) -> Detections:
        """rgb: (H, W, 3) uint8 -> detections in its pixels."""
        if self.num_threads:
            torch.set_num_threads(self.num_threads)
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)
        out = self.model([x])[0]
        slots = out["labels"].numpy()
        cls = self._slot_to_class[slots]
        keep = cls >= 0
        if self._wanted is not None:
            keep &= np.array([self.class_names[c] in self._wanted if c >= 0 else False for c in cls], bool)
        return Detections(out["boxes"].numpy()[keep], cls[keep], out["scores"].numpy()[keep], self.class_names, source=self.name)
