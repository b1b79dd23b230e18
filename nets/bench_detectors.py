"""Detector benchmark: milliseconds per image on this CPU, parameters, MACs, and VOC mAP@0.5.

Cost is measured for the three torchvision Faster R-CNN backbones with RANDOM weights (no COCO
weights can be downloaded here; the cost of a forward pass does not depend on the weight values,
since the RPN keeps its fixed proposal budget and the box head runs on all of them) and for the
ONNX models. MACs: for torch, ``torch.utils.flop_counter.FlopCounterMode`` FLOPs / 2 (convolutions
and matrix products; RoIAlign and NMS are not counted); for ONNX, the sum over convolutions of
output pixels x weight elements, with output shapes from a forward pass (OpenCV's classic DNN
engine). Accuracy: VOC AP@0.5 on the synthetic scene's ground-truth boxes (its five photographed
COCO objects), for detectors with trained weights only.

``python -m nets.bench_detectors [IMAGES_DIR]`` prints the table and the ``Eval:`` lines.
"""

from __future__ import annotations

import glob
import logging
import time
from pathlib import Path

import numpy as np

from nets.detector import build_detector
from nets.voc_eval import GroundTruth, evaluate_detections, format_eval, mean_ap
from slam.errors import DetectorError

log = logging.getLogger(__name__)

FRCNN = ("fasterrcnn_resnet50_fpn_v2", "fasterrcnn_mobilenet_v3_large_fpn", "fasterrcnn_mobilenet_v3_large_320_fpn")
ONNX = ("yolox_nano", "fastestdet")


def load_images(images_dir: str | Path | None, n: int) -> list[np.ndarray]:
    """Up to ``n`` RGB images (H, W, 3) uint8 from a folder, or synthetic frames (640x480) when None."""
    import cv2

    if images_dir is None:
        from slam.datasets import build_dataset

        ds = build_dataset("synthetic", None, n_frames=max(n, 2) * 4)
        return [ds[i].rgb for i in range(0, len(ds), 4)][:n]
    paths = sorted(p for ext in ("png", "jpg", "jpeg") for p in glob.glob(str(Path(images_dir) / f"*.{ext}")))[:n]
    if not paths:
        raise DetectorError(f"{images_dir}: no .png/.jpg images")
    return [cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2RGB) for p in paths]


def torch_cost(model, rgb: np.ndarray) -> tuple[int, float]:
    """(parameters, MACs) of a torch detector on one image."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    params = sum(p.numel() for p in model.parameters())
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model([x])
    return params, fc.get_total_flops() / 2.0


def onnx_cost(path: str | Path, input_size: int) -> tuple[int, float]:
    """(parameters, MACs) of an ONNX model with a square input, from OpenCV's classic engine."""
    import cv2

    net = cv2.dnn.readNetFromONNX(str(path), cv2.dnn.ENGINE_CLASSIC)
    layers = [net.getLayer(net.getLayerId(n)) for n in net.getLayerNames()]
    params = sum(b.size for layer in layers for b in layer.blobs)
    convs = [(layer.name, layer) for layer in layers if layer.type == "Convolution"]
    net.setInput(np.zeros((1, 3, input_size, input_size), np.float32))
    outs = net.forward([n for n, _ in convs])
    macs = sum(o.shape[2] * o.shape[3] * layer.blobs[0].size for (_, layer), o in zip(convs, outs))
    return int(params), float(macs)


def time_detector(det, images: list[np.ndarray], warmup: int = 1) -> float:
    """Mean milliseconds per image (after ``warmup`` untimed runs)."""
    for img in images[:warmup]:
        det.detect(img)
    t0 = time.perf_counter()
    for img in images:
        det.detect(img)
    return (time.perf_counter() - t0) * 1000.0 / len(images)


def synthetic_ground_truth(n_frames: int = 60, min_side_px: float = 24.0, width: int = 640, height: int = 480):
    """Frames and ``GroundTruth`` of the synthetic loop; boxes with a side under ``min_side_px``
    (slivers at the image border) are marked difficult."""
    from slam.datasets import build_dataset

    ds = build_dataset("synthetic", None, n_frames=n_frames, width=width, height=height)
    frames, gts = [], []
    for i in range(len(ds)):
        f = ds[i]
        b = f.annotations["boxes_xyxy"].astype(np.float64)
        small = np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) < min_side_px
        frames.append(f.rgb)
        gts.append(GroundTruth(b, list(f.annotations["labels"]), small))
    return frames, gts


def evaluate_on_synthetic(det, n_frames: int = 60) -> dict[str, float]:
    """VOC AP@0.5 per class of ``det`` on the synthetic loop's five objects."""
    frames, gts = synthetic_ground_truth(n_frames)
    return evaluate_detections([det.detect(f) for f in frames], gts)


def bench_detectors(images_dir: str | Path | None = None, names: tuple[str, ...] = FRCNN + ONNX, n_images: int = 3,
                    eval_frames: int = 60, frcnn_min_size: int | None = None, num_threads: int | None = None) -> list[dict]:
    """One row per detector: name, weights ("random" or the file), ms_per_image, params, macs,
    image size, and ``aps`` (per class, synthetic scene) for trained detectors."""
    import torch

    if num_threads:
        torch.set_num_threads(num_threads)
    images = load_images(images_dir, n_images)
    rows = []
    for name in names:
        row = {"name": name, "image_hw": list(images[0].shape[:2])}
        try:
            if name in FRCNN:
                opts = {} if frcnn_min_size is None else {"min_size": frcnn_min_size}
                try:
                    det = build_detector(name, **opts)
                    row["weights"] = str(det.weights)
                except DetectorError:
                    det = build_detector(name, allow_random=True, **opts)
                    row["weights"] = "random"
                row["params"], row["macs"] = torch_cost(det.model, images[0])
            else:
                det = build_detector(name)
                row["weights"] = str(det.weights)
                row["params"], row["macs"] = onnx_cost(det.weights, det.input_size)
            row["ms_per_image"] = time_detector(det, images)
            if row["weights"] != "random" and eval_frames:
                row["aps"] = evaluate_on_synthetic(det, eval_frames)
        except DetectorError as e:
            row["error"] = str(e)
        rows.append(row)
    return rows


def format_bench(rows: list[dict]) -> str:
    """A plain-text table (the shape of seed 003's Table 5.1), then the ``Eval:`` lines per detector."""
    out = [f"{'detector':40s} {'weights':8s} {'ms/img':>8s} {'params (M)':>11s} {'MACs (G)':>9s} {'mAP@0.5 synth':>14s}"]
    for r in rows:
        if "error" in r:
            out.append(f"{r['name']:40s} error: {r['error']}")
            continue
        w = "random" if r["weights"] == "random" else "trained"
        m = f"{mean_ap(r['aps']):.4f}" if "aps" in r else "-"
        out.append(f"{r['name']:40s} {w:8s} {r['ms_per_image']:8.1f} {r['params'] / 1e6:11.2f} {r['macs'] / 1e9:9.2f} {m:>14s}")
    for r in rows:
        if "aps" in r:
            out += ["", f"{r['name']} on the synthetic scene (VOC AP@0.5):", format_eval(r["aps"])]
    return "\n".join(out)


if __name__ == "__main__":
    import sys

    print(format_bench(bench_detectors(sys.argv[1] if len(sys.argv) > 1 else None, num_threads=2)))
