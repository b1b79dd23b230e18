"""Pascal VOC detection evaluation: AP per class at IoU 0.5 from the precision-recall curve, mAP.

Matching follows the VOC devkit: detections of a class, over all images, sorted by decreasing
score; each is a true positive if its best-overlapping ground-truth box of that class in its image
has IoU > ``iou_threshold`` and is not yet taken, a false positive otherwise; "difficult" ground
truth neither counts in recall nor penalises a detection matched to it. Boxes are continuous
pixel coordinates (no VOC "+1"). AP is the area under the interpolated precision envelope
(VOC 2010+), or the 11-point average (VOC 2007) with ``use_07_metric``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.detection import box_iou
from slam.labels import canonical_name


def voc_ap(rec: np.ndarray, prec: np.ndarray, use_07_metric: bool = False) -> float:
    """AP from recall (N,) and precision (N,) arrays in detection order (recall non-decreasing)."""
    rec, prec = np.asarray(rec, np.float64), np.asarray(prec, np.float64)
    if use_07_metric:
        ap = 0.0
        for t in np.arange(0.0, 1.1, 0.1):
            p = prec[rec >= t].max() if np.any(rec >= t) else 0.0
            ap += p / 11.0
        return float(ap)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


@dataclass
class GroundTruth:
    """Annotated objects of one image: boxes (K, 4) xyxy pixels, names (K,), difficult (K,) bool."""

    boxes_xyxy: np.ndarray
    names: list[str]
    difficult: np.ndarray | None = None
    poses: list[str] = field(default_factory=list)
    filename: str = ""
    size_wh: tuple[int, int] = (0, 0)


def evaluate_class(dets: list[tuple[int, float, np.ndarray]], gts: dict[int, tuple[np.ndarray, np.ndarray]],
                   iou_threshold: float = 0.5, use_07_metric: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """AP of one class.

    dets: (image index, score, box (4,)) of every detection of the class. gts: image index ->
    (boxes (K, 4), difficult (K,) bool) of the class. Returns (AP, recall, precision).
    """
    n_pos = int(sum((~d).sum() for _, d in gts.values()))
    if n_pos == 0:
        return float("nan"), np.zeros(0), np.zeros(0)
    order = sorted(range(len(dets)), key=lambda k: -dets[k][1])
    taken = {i: np.zeros(len(b), bool) for i, (b, _) in gts.items()}
    tp = np.zeros(len(order))
    fp = np.zeros(len(order))
    for r, k in enumerate(order):
        img, _, box = dets[k]
        if img not in gts or len(gts[img][0]) == 0:
            fp[r] = 1
            continue
        boxes, difficult = gts[img]
        ious = box_iou(np.asarray(box)[None], boxes)[0]
        j = int(np.argmax(ious))
        if ious[j] > iou_threshold:
            if difficult[j]:
                continue
            if not taken[img][j]:
                tp[r] = 1
                taken[img][j] = True
            else:
                fp[r] = 1
        else:
            fp[r] = 1
    tp, fp = np.cumsum(tp), np.cumsum(fp)
    rec = tp / n_pos
    prec = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    return voc_ap(rec, prec, use_07_metric), rec, prec


def evaluate_detections(detections: list, ground_truth: list[GroundTruth], classes: list[str] | None = None,
                        iou_threshold: float = 0.5, use_07_metric: bool = False) -> dict[str, float]:
    """AP per class over a set of images.

    detections: per image, a ``Detections`` (or anything with ``boxes_xyxy``, ``scores``, ``names``).
    ground_truth: per image, a ``GroundTruth``. classes: the classes to evaluate (canonical names;
    default: every class in the ground truth). Classes without ground truth are left out.
    """
    if classes is None:
        classes = sorted({canonical_name(n) for g in ground_truth for n in g.names})
    aps = {}
    for c in (canonical_name(n) for n in classes):
        dets = []
        for i, d in enumerate(detections):
            names = [canonical_name(n) for n in d.names]
            dets += [(i, float(s), b) for n, s, b in zip(names, d.scores, d.boxes_xyxy) if n == c]
        gts = {}
        for i, g in enumerate(ground_truth):
            sel = np.array([canonical_name(n) == c for n in g.names], bool)
            diff = np.zeros(len(g.names), bool) if g.difficult is None else np.asarray(g.difficult, bool)
            gts[i] = (np.asarray(g.boxes_xyxy, np.float64).reshape(-1, 4)[sel], diff[sel])
        ap, _, _ = evaluate_class(dets, gts, iou_threshold, use_07_metric)
        if not np.isnan(ap):
            aps[c] = ap
    return aps


def format_eval(aps: dict[str, float]) -> str:
    """Seed 003's printout: ``Eval: <class>, AP: <value>`` per class, then ``mAP: <value>``."""
    lines = [f"Eval: {c}, AP: {ap:.4f}" for c, ap in aps.items()]
    lines.append(f"mAP: {mean_ap(aps):.4f}")
    return "\n".join(lines)


def mean_ap(aps: dict[str, float]) -> float:
    return float(np.mean(list(aps.values()))) if aps else 0.0


def read_voc_xml(path: str | Path) -> GroundTruth:
    """One Pascal VOC annotation file (object name, bndbox, difficult, optional pose).

    VOC boxes are 1-based inclusive pixel indices; they become continuous xyxy pixels
    [xmin - 1, ymin - 1, xmax, ymax).
    """
    root = ET.parse(path).getroot()
    boxes, names, difficult, poses = [], [], [], []
    for obj in root.iter("object"):
        bb = obj.find("bndbox")
        x0, y0, x1, y1 = (float(bb.find(k).text) for k in ("xmin", "ymin", "xmax", "ymax"))
        boxes.append([x0 - 1, y0 - 1, x1, y1])
        names.append(canonical_name(obj.findtext("name", "")))
        difficult.append(obj.findtext("difficult", "0").strip() == "1")
        poses.append(obj.findtext("pose", "Unspecified"))
    size = root.find("size")
    wh = (int(size.findtext("width", "0")), int(size.findtext("height", "0"))) if size is not None else (0, 0)
    return GroundTruth(np.array(boxes, np.float64).reshape(-1, 4), names, np.array(difficult, bool), poses,
                       root.findtext("filename", ""), wh)


def write_voc_xml(path: str | Path, filename: str, size_wh: tuple[int, int], boxes_xyxy: np.ndarray, names: list[str],
                  poses: list[str] | None = None) -> None:
    """Write a Pascal VOC annotation (boxes continuous xyxy pixels -> 1-based inclusive)."""
    root = ET.Element("annotation")
    ET.SubElement(root, "filename").text = filename
    size = ET.SubElement(root, "size")
    for k, v in zip(("width", "height", "depth"), (*size_wh, 3)):
        ET.SubElement(size, k).text = str(v)
    for i, (b, n) in enumerate(zip(np.asarray(boxes_xyxy).reshape(-1, 4), names)):
        o = ET.SubElement(root, "object")
        ET.SubElement(o, "name").text = n
        ET.SubElement(o, "pose").text = poses[i] if poses else "Unspecified"
        ET.SubElement(o, "difficult").text = "0"
        bb = ET.SubElement(o, "bndbox")
        for k, v in zip(("xmin", "ymin", "xmax", "ymax"), (b[0] + 1, b[1] + 1, b[2], b[3])):
            ET.SubElement(bb, k).text = str(int(round(v)))
    ET.ElementTree(root).write(path)
