"""Evaluation of a depth network (``semslam eval-depth``): ``eval_depth(weights, source, out_dir) -> dict``.

The network runs as the tracker runs it (``load_depth_predictor``: resize to the network input,
predict, resize back) on every sample of the source, at the source's resolution, and is scored
against that source's depth (dense sensor / stereo depth, or sparse triangulated depth) with rel,
rms, log10 and delta1..3 on valid pixels, with and without median scaling
(``nets.depth_metrics``). ``out_dir`` receives ``metrics.json`` and a few PNGs (image, predicted
depth, ground truth; same colour scale per row).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from nets.depth_data import DepthSourceConfig, load_source, rasterize_points
from nets.depth_metrics import DepthMetricAccumulator

log = logging.getLogger(__name__)


def colorize_depth(depth_m: np.ndarray, max_depth_m: float, min_depth_m: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB on a magma scale of inverse depth from ``max_depth_m``
    (dark) to ``min_depth_m`` (bright); 0 (invalid) -> black."""
    import cv2

    inv = np.where(depth_m > 0, 1.0 / np.maximum(depth_m, 1e-3), 0.0)
    lo, hi = 1.0 / max_depth_m, 1.0 / min_depth_m
    norm = np.clip((inv - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    bgr[depth_m <= 0] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _save_panel(path: Path, rgb: np.ndarray, pred: np.ndarray, gt: np.ndarray, max_depth_m: float) -> None:
    import cv2

    near = float(np.percentile(gt[gt > 0], 1)) if (gt > 0).any() else float(np.percentile(pred, 1))
    gt_vis = colorize_depth(gt, max_depth_m, near)
    if (gt > 0).mean() < 0.05:  # sparse ground truth: grow the dots so that they are visible
        gt_vis = cv2.dilate(gt_vis, np.ones((3, 3), np.uint8))
    panel = np.concatenate([rgb, colorize_depth(pred, max_depth_m, near), gt_vis], axis=0)
    cv2.imwrite(str(path), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))


def eval_depth(weights: str | Path, source: DepthSourceConfig | dict, out_dir: str | Path | None = None,
               n_images: int = 4, num_threads: int | None = None) -> dict:
    """Score the network at ``weights`` on ``source``; write metrics.json and ``n_images`` PNGs to ``out_dir``.

    Returns ``{"raw": {...}, "median_scaled": {...}, "ms_per_frame": float, "images": int, "source": str}``
    with the per-image-mean metrics (``DepthMetricAccumulator.summary``).
    """
    from nets.depth import load_depth_predictor

    src = source if isinstance(source, DepthSourceConfig) else DepthSourceConfig(**source)
    predictor = load_depth_predictor(str(weights), num_threads=num_threads)
    samples = load_source(src, cache_dir=out_dir)
    acc = DepthMetricAccumulator(src.min_depth_m, src.max_depth_m)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    show = set(np.linspace(0, len(samples) - 1, min(n_images, len(samples))).round().astype(int).tolist())
    times = []
    for k, s in enumerate(samples):
        pred = predictor.predict(s.rgb)
        times.append(predictor.last_ms)
        gt = s.depth_m if s.depth_m is not None else rasterize_points(s.points, s.rgb.shape[:2])
        acc.add(pred, gt)
        if out is not None and k in show:
            _save_panel(out / f"depth_{k:03d}.png", s.rgb, pred, gt, src.max_depth_m)
    summary = acc.summary()
    result = {**summary, "ms_per_frame": float(np.median(times)) if times else float("nan"), "images": len(samples),
              "source": f"{src.kind} {src.loader} {src.path or ''} {src.sequence or ''} [{src.start}:{src.stop}:{src.step}]",
              "weights": str(weights)}
    if out is not None:
        (out / "metrics.json").write_text(json.dumps(result, indent=2))
    log.info("eval %s: rel %.3f rms %.2f delta1 %.3f; median-scaled rel %.3f", result["source"], summary["raw"]["rel"],
             summary["raw"]["rms"], summary["raw"]["delta1"], summary["median_scaled"]["rel"])
    return result
