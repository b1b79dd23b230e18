"""Label spaces: the 80 COCO thing classes (canonical names), Pascal VOC's 20, and their aliases.

Canonical names are torchvision's COCO names (``motorcycle``, ``couch``, ``tv``, ...). Darknet
lists (YOLOX, FastestDet) and VOC spell some of them differently (``motorbike``, ``sofa``,
``tvmonitor``); ``canonical_name`` maps every known spelling to the canonical one, so detectors,
the semantic map and the evaluation compare names, never ids. ``BACKGROUND`` is the extra class of
the semantic map for "seen, and not part of any detected object".
"""

from __future__ import annotations

from collections.abc import Iterable

BACKGROUND = "background"

COCO_CLASSES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange",
    "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch", "potted plant",
    "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone",
    "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors",
    "teddy bear", "hair drier", "toothbrush",
)
"""The 80 COCO thing classes in the contiguous order of darknet/YOLO models."""

VOC_CLASSES: tuple[str, ...] = (
    "aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair", "cow",
    "diningtable", "dog", "horse", "motorbike", "person", "pottedplant", "sheep", "sofa", "train",
    "tvmonitor",
)
"""Pascal VOC's 20 classes, VOC spelling (all of them are COCO classes under another name)."""

SEED004_INDOOR: tuple[str, ...] = ("person", "tvmonitor", "diningtable", "chair", "sofa")
"""The five indoor classes of seed 004's Faster R-CNN study, VOC spelling."""

_ALIASES = {
    "motorbike": "motorcycle", "aeroplane": "airplane", "sofa": "couch", "pottedplant": "potted plant",
    "diningtable": "dining table", "tvmonitor": "tv", "tv monitor": "tv", "dining_table": "dining table",
    "potted_plant": "potted plant", "cellphone": "cell phone", "hair dryer": "hair drier",
}

PRESETS: dict[str, tuple[str, ...]] = {"coco": COCO_CLASSES, "voc": VOC_CLASSES, "indoor5": SEED004_INDOOR}
"""Named class lists accepted wherever a class filter is configured."""


def canonical_name(name: str) -> str:
    """The canonical (torchvision COCO) spelling of a class name; unknown names come back lower-cased."""
    n = name.strip().lower()
    return _ALIASES.get(n, n)


def resolve_classes(classes: str | Iterable[str] | None) -> list[str] | None:
    """A class filter as canonical names: None (all), a preset name (``coco``, ``voc``, ``indoor5``),
    or a list of names and presets in any known spelling. Order is kept, duplicates dropped."""
    if classes is None:
        return None
    items = [classes] if isinstance(classes, str) else list(classes)
    out: list[str] = []
    for item in items:
        for n in PRESETS.get(item.strip().lower(), (item,)):
            c = canonical_name(n)
            if c not in out:
                out.append(c)
    return out
