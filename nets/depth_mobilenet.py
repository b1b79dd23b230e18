"""The fast depth network: a MobileNetV2 ImageNet encoder and a light FCN-style decoder.

Encoder: torchvision ``mobilenet_v2().features[:18]`` (the final 1x1 conv to 1280 channels is
dropped), tapped after blocks 1, 3, 6, 13 and 17: strides 2, 4, 8, 16, 32 with 16, 24, 32, 96 and
320 channels. Decoder, FCN-8s in spirit (upsample the coarse prediction, fuse it with a finer
skip by addition) but with features instead of one-channel scores: a 1x1 lateral conv brings the
stride-32 map to ``decoder_channels[0]``; at each finer tap the running map is upsampled
bilinearly to the tap's size, added to the tap's 1x1 lateral projection and refined by a
depthwise-separable 3x3 block (depthwise 3x3, BN, ReLU, pointwise 1x1, BN, ReLU). A 3x3 head at
stride 2 gives the depth logit (plus a confidence logit), which is resized bilinearly to the input
size. FastDepth (Wofk et al. 2019) showed this shape runs in real time on embedded CPUs.

The ImageNet weights come from a local file (``../shared/weights/imagenet_mobilenet_v2``, a
state dict of ``mobilenet_v2().features``); nothing is downloaded.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn.functional as nnf
from torch import nn

from nets.depth_fcn import confidence_outputs, depth_activation
from slam.errors import ConfigError

log = logging.getLogger(__name__)

IMAGENET_MOBILENET_V2 = Path(__file__).resolve().parents[2] / "shared" / "weights" / "imagenet_mobilenet_v2" / "mobilenet_v2_imagenet_features.pth"
"""Default location of the ImageNet MobileNetV2 ``features`` state dict."""

TAPS = (1, 3, 6, 13, 17)
"""Indices into ``mobilenet_v2().features`` whose outputs feed the decoder (strides 2..32)."""
TAP_CHANNELS = (16, 24, 32, 96, 320)


def _dwsep(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_in, 3, padding=1, groups=c_in, bias=False), nn.BatchNorm2d(c_in), nn.ReLU(inplace=True),
        nn.Conv2d(c_in, c_out, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
    )


class MobileNetV2Depth(nn.Module):
    """MobileNetV2 encoder + skip-fusion decoder regressing depth in metres.

    encoder_weights: path of the ImageNet ``features`` state dict, or None for random weights (tests,
    or when a full checkpoint is loaded afterwards). decoder_channels: channels after fusing the
    stride 16, 8, 4 and 2 taps. freeze_encoder_bn: keep the encoder's BatchNorm statistics fixed in
    training (batches of 4-8 images estimate them badly). depth_activation / depth_prior_m /
    confidence: as ``FCN8sDepth``.
    """

    def __init__(self, encoder_weights: str | Path | None = None, decoder_channels: tuple[int, int, int, int] = (96, 64, 48, 32),
                 freeze_encoder_bn: bool = True, depth_activation: str = "exp", depth_prior_m: float = 3.0,
                 confidence: bool = False):
        super().__init__()
        import torchvision

        self.activation, self.depth_prior_m, self.confidence = depth_activation, depth_prior_m, confidence
        self.freeze_encoder_bn = freeze_encoder_bn
        features = torchvision.models.mobilenet_v2(weights=None).features
        if encoder_weights is not None:
            _load_features(features, Path(encoder_weights))
        self.encoder = features[: TAPS[-1] + 1]
        c = list(decoder_channels)
        if len(c) != 4:
            raise ConfigError(f"decoder_channels needs 4 values (strides 16, 8, 4, 2), got {decoder_channels}")
        self.lateral_top = nn.Conv2d(TAP_CHANNELS[-1], c[0], 1)
        self.laterals = nn.ModuleList()
        self.fuse = nn.ModuleList()
        c_run = c[0]
        for c_tap, c_out in zip(TAP_CHANNELS[-2::-1], c):
            self.laterals.append(nn.Conv2d(c_tap, c_run, 1))
            self.fuse.append(_dwsep(c_run, c_out))
            c_run = c_out
        self.head = nn.Conv2d(c_run, 2 if confidence else 1, 3, padding=1)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)

    def train(self, mode: bool = True) -> "MobileNetV2Depth":
        super().train(mode)
        if mode and self.freeze_encoder_bn:
            for m in self.encoder.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image: (B, 3, H, W) float, ImageNet-normalised RGB, any H, W >= 32.

        Returns ``depth_m`` (B, 1, H, W) float > 0 metres, and with ``confidence=True`` also
        ``confidence`` and ``log_sigma`` (B, 1, H, W) (see ``nets.depth_fcn.confidence_outputs``).
        """
        h, w = image.shape[-2:]
        taps, x = [], image
        for i, layer in enumerate(self.encoder):
            x = layer(x)
            if i in TAPS:
                taps.append(x)
        y = self.lateral_top(taps[-1])
        for tap, lateral, fuse in zip(taps[-2::-1], self.laterals, self.fuse):
            y = nnf.interpolate(y, size=tap.shape[-2:], mode="bilinear", align_corners=False)
            y = fuse(y + lateral(tap))
        score = nnf.interpolate(self.head(y), size=(h, w), mode="bilinear", align_corners=False)
        out = {"depth_m": depth_activation(score[:, :1], self.activation, self.depth_prior_m)}
        if self.confidence:
            out.update(confidence_outputs(score[:, 1:2]))
        return out


def _load_features(features: nn.Sequential, path: Path) -> None:
    """Load an ImageNet MobileNetV2 ``features`` state dict (keys ``features.*`` or bare) into ``features``."""
    if not path.is_file():
        raise ConfigError(f"{path}: MobileNetV2 ImageNet weights not found (expected a state dict of mobilenet_v2().features)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    state = {k.removeprefix("features."): v for k, v in state.items() if not k.startswith("classifier.")}
    result = features.load_state_dict(state, strict=False)
    if result.missing_keys:
        raise ConfigError(f"{path}: not a MobileNetV2 features checkpoint ({len(result.missing_keys)} tensors missing, e.g. {result.missing_keys[0]})")
    log.debug("loaded MobileNetV2 ImageNet features from %s", path)
