"""FCN-8s depth network on a VGG16 backbone (seed 004, Fig. 4).

VGG16's 13 convolutions (3x3, stride 1, pad 1, ReLU) in five blocks, each closed by a 2x2 max-pool
of stride 2, so pool3/pool4/pool5 have strides 8/16/32 (a 228x304 input gives 7x9 at pool5). The
three fully connected layers are convolutions: fc6 a 7x7 conv to 4096 channels (pad 3, so the
spatial size is kept and any input size works), fc7 a 1x1 conv to 4096, and a 1x1 "score" conv to
one channel. FCN-8s fusion: the pool5 score is upsampled x2 by a learned transposed convolution
and added to a 1x1 score of pool4; that sum is upsampled x2 again and added to a 1x1 score of
pool3; the stride-8 result is resized bilinearly (not learned) to the input size. The one output
channel becomes a positive depth in metres (``depth_activation``).

No ImageNet VGG16 weights exist in this workspace, so the network starts from random (Kaiming)
weights; ``width`` scales every channel count (``width=1`` is the seed's network, 134 M
parameters; ``width=1/16`` is a tiny variant for tests).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as nnf
from torch import nn

VGG16_BLOCKS = ((64, 64), (128, 128), (256, 256, 256), (512, 512, 512), (512, 512, 512))
"""Output channels of VGG16's 13 convolutions, grouped by the five pooling blocks."""


def depth_activation(x: torch.Tensor, kind: str, depth_prior_m: float) -> torch.Tensor:
    """Raw network output -> positive depth in metres; x = 0 gives ``depth_prior_m``.

    ``exp``: depth_prior_m * exp(x); ``softplus``: depth_prior_m * softplus(x) / log 2.
    x: any shape float. Returns the same shape, > 0.
    """
    if kind == "exp":
        return depth_prior_m * torch.exp(x.clamp(-20.0, 20.0))
    if kind == "softplus":
        return depth_prior_m * nnf.softplus(x) / math.log(2.0) + 1e-6
    raise ValueError(f"unknown depth activation {kind!r} (exp or softplus)")


def confidence_outputs(z: torch.Tensor) -> dict[str, torch.Tensor]:
    """A confidence logit z (B, 1, H, W) -> ``confidence`` sigmoid(z) in (0, 1) and ``log_sigma`` = -z,
    the log of the relative depth uncertainty sigma = (1 - c) / c that the Laplace loss trains."""
    return {"confidence": torch.sigmoid(z), "log_sigma": -z}


def bilinear_kernel(channels: int, kernel: int) -> torch.Tensor:
    """(channels, channels, kernel, kernel) weights of a per-channel bilinear upsampling (FCN's init)."""
    factor = (kernel + 1) // 2
    center = factor - 1 if kernel % 2 == 1 else factor - 0.5
    og = torch.arange(kernel, dtype=torch.float32)
    filt = 1 - (og - center).abs() / factor
    w = torch.zeros(channels, channels, kernel, kernel)
    for c in range(channels):
        w[c, c] = filt[:, None] * filt[None, :]
    return w


class FCN8sDepth(nn.Module):
    """FCN-8s (VGG16) regressing depth in metres (see the module docstring).

    width: channel multiplier (1.0 = VGG16 / fc 4096). dropout: before fc7 and the score layer (FCN
    uses 0.5). depth_activation: ``exp`` or ``softplus``; depth_prior_m: the depth of a zero output.
    confidence: add a second output channel, a per-pixel confidence in (0, 1).
    """

    def __init__(self, width: float = 1.0, dropout: float = 0.5, depth_activation: str = "exp",
                 depth_prior_m: float = 3.0, confidence: bool = False):
        super().__init__()
        self.activation, self.depth_prior_m, self.confidence = depth_activation, depth_prior_m, confidence
        n_out = 2 if confidence else 1

        def ch(c: int) -> int:
            return max(1, int(round(c * width)))

        blocks, c_in = [], 3
        for block in VGG16_BLOCKS:
            layers: list[nn.Module] = []
            for c in block:
                layers += [nn.Conv2d(c_in, ch(c), 3, stride=1, padding=1), nn.ReLU(inplace=True)]
                c_in = ch(c)
            layers.append(nn.MaxPool2d(2, stride=2))
            blocks.append(nn.Sequential(*layers))
        self.block1, self.block2, self.block3, self.block4, self.block5 = blocks
        c_fc = ch(4096)
        self.fc6 = nn.Sequential(nn.Conv2d(c_in, c_fc, 7, padding=3), nn.ReLU(inplace=True), nn.Dropout2d(dropout))
        self.fc7 = nn.Sequential(nn.Conv2d(c_fc, c_fc, 1), nn.ReLU(inplace=True), nn.Dropout2d(dropout))
        self.score_fr = nn.Conv2d(c_fc, n_out, 1)
        self.score_pool4 = nn.Conv2d(ch(512), n_out, 1)
        self.score_pool3 = nn.Conv2d(ch(256), n_out, 1)
        self.upscore2 = nn.ConvTranspose2d(n_out, n_out, 4, stride=2, padding=1, bias=False)
        self.upscore_pool4 = nn.ConvTranspose2d(n_out, n_out, 4, stride=2, padding=1, bias=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # Score layers start at zero (output = depth prior), upsampling at bilinear, as FCN does.
        for m in (self.score_fr, self.score_pool4, self.score_pool3):
            nn.init.normal_(m.weight, std=1e-3)
            nn.init.zeros_(m.bias)
        for m in (self.upscore2, self.upscore_pool4):
            m.weight.data.copy_(bilinear_kernel(m.in_channels, 4))

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image: (B, 3, H, W) float, ImageNet-normalised RGB, any H, W >= 32.

        Returns ``depth_m`` (B, 1, H, W) float > 0 metres, and with ``confidence=True`` also
        ``confidence`` (B, 1, H, W) in (0, 1) and ``log_sigma`` (B, 1, H, W) (see ``confidence_outputs``).
        """
        h, w = image.shape[-2:]
        pool3 = self.block3(self.block2(self.block1(image)))  # (B, 256w, H/8, W/8)
        pool4 = self.block4(pool3)  # (B, 512w, H/16, W/16)
        pool5 = self.block5(pool4)  # (B, 512w, H/32, W/32)
        score = self.score_fr(self.fc7(self.fc6(pool5)))
        # output_size resolves the odd sizes that floor-pooling leaves (e.g. 57 -> 28 -> 14).
        score = self.upscore2(score, output_size=pool4.shape[-2:]) + self.score_pool4(pool4)
        score = self.upscore_pool4(score, output_size=pool3.shape[-2:]) + self.score_pool3(pool3)
        score = nnf.interpolate(score, size=(h, w), mode="bilinear", align_corners=False)
        out = {"depth_m": depth_activation(score[:, :1], self.activation, self.depth_prior_m)}
        if self.confidence:
            out.update(confidence_outputs(score[:, 1:2]))
        return out
