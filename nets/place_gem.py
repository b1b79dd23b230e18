"""GeM-pooled ImageNet MobileNetV2 features: a place encoder for loop closing that needs no training.

The baseline that closes loops before MetricNet is trained: torchvision's MobileNetV2 trunk
(``features``, the registry's ImageNet weights ``imagenet_mobilenet_v2``: see ``nets.weights``), generalised-mean
pooling (GeM, Radenovic et al. 2018) of its last map, ``g_c = (mean_hw max(F_c, eps)^p)^(1/p)``
with p = 3, L2-normalised. Scores are cosine similarities, in [0, 1] (the pooled features are
non-negative), computed against every stored keyframe in one matrix product
(``slam.loop_closing.GlobalDescriptorIndex``). Implements ``slam.loop_closing.PlaceEncoder``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from slam.errors import ConfigError
from slam.loop_closing import GlobalDescriptorIndex

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def gem(F: torch.Tensor, p: float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """Generalised-mean pooling. F: (B, C, h, w) float -> (B, C) float."""
    return F.clamp_min(eps).pow(p).mean(dim=(2, 3)).pow(1.0 / p)


class GemPlaceEncoder:
    """Place encoder: MobileNetV2 ImageNet features, GeM pooling, cosine scores.

    Args:
        weights_path: torchvision MobileNetV2 state dict (keys ``features.*``; a full torchvision
            checkpoint works too); None = the registry's ``imagenet_mobilenet_v2`` (fetched on first use).
        device: torch device.
        input_size: (height, width) the images are resized to, pixels.
        p: GeM exponent (1 = average pooling, large = max pooling).

    ``encode(rgb (H, W, 3) uint8) -> (1280,) float32`` unit vector; ``add(kf_id, descriptor)``;
    ``query(descriptor) -> (kf_ids (N,) int64, scores (N,) float32)``.
    """

    def __init__(self, weights_path: str | Path | None = None, device: str = "cpu",
                 input_size: tuple[int, int] = (240, 320), p: float = 3.0):
        import torchvision

        if weights_path is None:
            from nets.weights import require

            weights_path = require("imagenet_mobilenet_v2")
        path = Path(weights_path)
        if not path.is_file():
            raise ConfigError(f"{path}: MobileNetV2 weights not found (`semslam weights fetch imagenet_mobilenet_v2`)")
        state = torch.load(path, map_location="cpu", weights_only=True)
        state = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
        features = torchvision.models.mobilenet_v2(weights=None).features
        missing, unexpected = features.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ConfigError(f"{path}: not a MobileNetV2 features state dict (missing {missing[:3]}, unexpected {unexpected[:3]})")
        self.net = features.eval().to(device)
        self.device, self.input_size, self.p = device, tuple(input_size), float(p)
        self._mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
        self.index = GlobalDescriptorIndex()

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        """rgb (H, W, 3) uint8 -> descriptor (1280,) float32, unit norm."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        h, w = self.input_size
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            g = gem(self.net((x - self._mean) / self._std), self.p)[0]
        g = g / g.norm().clamp_min(1e-12)
        return g.cpu().numpy().astype(np.float32)

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        """Store a keyframe's descriptor (1280,)."""
        self.index.add(kf_id, descriptor)

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cosine scores of descriptor (1280,) against every stored keyframe: (kf_ids (N,), scores (N,))."""
        return self.index.query(descriptor)

    def __len__(self) -> int:
        return len(self.index)
