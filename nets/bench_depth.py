"""Speed and size of the depth networks (``semslam bench depth``): ms per frame, parameters, MACs.

``bench_depth`` times batch-1 CPU inference of each architecture at each input size, as the tracker
runs it (``DepthNetPredictor.predict``: resize, normalise, forward, resize back, on a KITTI-sized
uint8 image), with torch and, when a checkpoint is given and onnxruntime is installed, with
onnxruntime. MACs count multiply-accumulates of convolutions (and transposed convolutions) only.
"""

from __future__ import annotations

import logging
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from nets.depth import DepthNetConfig, DepthNetPredictor, build_depth_net

log = logging.getLogger(__name__)


def count_macs(model: nn.Module, input_hw: tuple[int, int]) -> int:
    """Multiply-accumulates of one forward pass at ``input_hw`` (conv and transposed-conv layers)."""
    total = [0]

    def hook(m, inp, out):
        if isinstance(m, nn.Conv2d):
            k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
            total[0] += out.numel() * k
        elif isinstance(m, nn.ConvTranspose2d):
            k = m.kernel_size[0] * m.kernel_size[1] * (m.out_channels // m.groups)
            total[0] += inp[0].numel() * k

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    try:
        with torch.inference_mode():
            model.eval()(torch.zeros(1, 3, *input_hw))
    finally:
        for h in handles:
            h.remove()
    return total[0]


def time_predictor(predictor, rgb: np.ndarray, n: int = 10, warmup: int = 2) -> dict[str, float]:
    """Median and min wall ms of ``predictor.predict(rgb)`` over ``n`` runs after ``warmup``."""
    for _ in range(warmup):
        predictor.predict(rgb)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        predictor.predict(rgb)
        ts.append((time.perf_counter() - t0) * 1000.0)
    return {"ms_median": statistics.median(ts), "ms_min": min(ts)}


def bench_depth(archs: dict[str, DepthNetConfig] | None = None, sizes: tuple[tuple[int, int], ...] = ((228, 304), (128, 416), (370, 1226)),
                threads: tuple[int, ...] = (1, 2), image_hw: tuple[int, int] = (370, 1226), n: int = 10,
                onnx_weights: str | Path | None = None) -> list[dict]:
    """One row per (arch, size, threads, backend): ms per frame, parameters (M), GMACs.

    archs: name -> DepthNetConfig (default: the seed's FCN-8s at full width and the fast variant).
    The networks run with random weights (speed does not depend on them). onnx_weights: a depth
    checkpoint to export and time with onnxruntime too (skipped when onnxruntime is missing).
    """
    archs = archs or {
        "fcn8s_vgg16": DepthNetConfig(arch="fcn8s_vgg16"),
        "mobilenet_v2": DepthNetConfig(arch="mobilenet_v2", encoder_weights=None),
    }
    rgb = np.random.default_rng(0).integers(0, 255, (*image_hw, 3), dtype=np.uint8)
    rows = []
    for name, cfg in archs.items():
        model = build_depth_net(cfg, pretrained=False).eval()
        params = sum(p.numel() for p in model.parameters())
        for hw in sizes:
            macs = count_macs(model, hw)
            for t in threads:
                torch.set_num_threads(t)
                r = time_predictor(DepthNetPredictor(model, hw, t), rgb, n)
                rows.append({"arch": name, "input_hw": hw, "threads": t, "backend": "torch", **r,
                             "params_m": params / 1e6, "gmacs": macs / 1e9})
    if onnx_weights is not None:
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            log.warning("onnxruntime is not installed: no onnxruntime timings")
            return rows
        import tempfile

        from nets.depth import OnnxDepthPredictor, export_onnx, read_checkpoint

        ckpt = read_checkpoint(onnx_weights)
        with tempfile.TemporaryDirectory() as tmp:
            for hw in sizes:
                path = export_onnx(onnx_weights, Path(tmp) / f"d_{hw[0]}x{hw[1]}.onnx", hw)
                for t in threads:
                    r = time_predictor(OnnxDepthPredictor(path, t), rgb, n)
                    rows.append({"arch": ckpt["net"]["arch"], "input_hw": hw, "threads": t, "backend": "onnxruntime", **r,
                                 "params_m": float("nan"), "gmacs": float("nan")})
    return rows


def format_bench(rows: list[dict]) -> str:
    """A plain-text table of ``bench_depth`` rows."""
    lines = [f"{'arch':14s} {'input':>9s} {'thr':>3s} {'backend':>11s} {'ms/frame':>9s} {'min ms':>8s} {'params M':>9s} {'GMACs':>7s}"]
    for r in rows:
        h, w = r["input_hw"]
        lines.append(f"{r['arch']:14s} {f'{h}x{w}':>9s} {r['threads']:3d} {r['backend']:>11s} {r['ms_median']:9.1f} "
                     f"{r['ms_min']:8.1f} {r['params_m']:9.2f} {r['gmacs']:7.2f}")
    return "\n".join(lines)
