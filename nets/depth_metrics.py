"""Depth metrics of seed 004 / Eigen et al. on the valid pixels of one image, and their mean over images.

For predicted d and true d* on the N valid pixels (d* > 0 and finite, inside [min, max] when given):
``rel = mean |d - d*| / d*``, ``rms = sqrt(mean (d - d*)^2)`` (metres),
``log10 = mean |log10 d - log10 d*|``, ``delta_k`` = fraction with ``max(d / d*, d* / d) < 1.25^k``.
Median scaling (for relative-depth models) first multiplies d by ``median(d*) / median(d)`` of the
same pixels. Dataset figures are the mean of the per-image figures (as Eigen et al. report them).
"""

from __future__ import annotations

import numpy as np

METRIC_NAMES = ("rel", "rms", "log10", "delta1", "delta2", "delta3")


def valid_mask(gt_m: np.ndarray, min_depth_m: float | None = None, max_depth_m: float | None = None) -> np.ndarray:
    """Pixels with usable ground truth: finite, > 0 and inside [min_depth_m, max_depth_m]. (H, W) bool."""
    ok = np.isfinite(gt_m) & (gt_m > 0)
    if min_depth_m is not None:
        ok &= gt_m >= min_depth_m
    if max_depth_m is not None:
        ok &= gt_m <= max_depth_m
    return ok


def depth_metrics(pred_m: np.ndarray, gt_m: np.ndarray, mask: np.ndarray | None = None, median_scaling: bool = False,
                  min_pred_m: float = 1e-3) -> dict[str, float]:
    """The six metrics of one image (module docstring).

    pred_m, gt_m: (H, W) float metres (or any equal shapes). mask: (H, W) bool of pixels to use, or
    None for ``valid_mask(gt_m)``. Predictions are clipped below at ``min_pred_m``. Returns the
    metrics plus ``n`` (valid pixels) and ``scale`` (the median-scaling factor, 1 without it);
    all NaN when no pixel is valid.
    """
    m = valid_mask(gt_m) if mask is None else (mask & valid_mask(gt_m))
    n = int(m.sum())
    if n == 0:
        return {**{k: float("nan") for k in METRIC_NAMES}, "n": 0, "scale": float("nan")}
    d = np.maximum(np.asarray(pred_m, dtype=np.float64)[m], min_pred_m)
    t = np.asarray(gt_m, dtype=np.float64)[m]
    scale = float(np.median(t) / np.median(d)) if median_scaling else 1.0
    d = d * scale
    ratio = np.maximum(d / t, t / d)
    return {
        "rel": float(np.mean(np.abs(d - t) / t)),
        "rms": float(np.sqrt(np.mean((d - t) ** 2))),
        "log10": float(np.mean(np.abs(np.log10(d) - np.log10(t)))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25 ** 2)),
        "delta3": float(np.mean(ratio < 1.25 ** 3)),
        "n": n,
        "scale": scale,
    }


class DepthMetricAccumulator:
    """Per-image metrics, with and without median scaling, averaged over the images added."""

    def __init__(self, min_depth_m: float | None = None, max_depth_m: float | None = None):
        self.min_depth_m, self.max_depth_m = min_depth_m, max_depth_m
        self.rows: dict[str, list[dict[str, float]]] = {"raw": [], "median_scaled": []}

    def add(self, pred_m: np.ndarray, gt_m: np.ndarray) -> dict[str, float]:
        """Add one image (pred_m, gt_m: (H, W) metres); returns its unscaled metrics."""
        mask = valid_mask(gt_m, self.min_depth_m, self.max_depth_m)
        raw = depth_metrics(pred_m, gt_m, mask)
        if raw["n"] == 0:
            return raw
        self.rows["raw"].append(raw)
        self.rows["median_scaled"].append(depth_metrics(pred_m, gt_m, mask, median_scaling=True))
        return raw

    def summary(self) -> dict[str, dict[str, float]]:
        """``{"raw": {...}, "median_scaled": {...}}``: mean per-image metrics, ``images`` and mean ``scale``."""
        out = {}
        for kind, rows in self.rows.items():
            if not rows:
                out[kind] = {**{k: float("nan") for k in METRIC_NAMES}, "images": 0, "scale": float("nan")}
                continue
            out[kind] = {k: float(np.mean([r[k] for r in rows])) for k in METRIC_NAMES}
            out[kind]["images"] = len(rows)
            out[kind]["scale"] = float(np.median([r["scale"] for r in rows]))
        return out
