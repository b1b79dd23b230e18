"""The fast depth network: a MobileNetV2 ImageNet encoder and a light FCN-style decoder.

Encoder: torchvision ``mobilenet_v2().features[:18]`` (the final 1x1 conv to 1280 channels is
dropped), tapped after blocks 1, 3, 6, 13 and 17: strides 2, 4, 8, 16, 32 with 16, 24, 32, 96 and
320 channels. Decoder, FCN-8s in spirit (upsample the coarse prediction, fuse it with a finer
skip by addition) but with features instead of one-channel scores: a 1x1 lateral conv brings the
stride-32 map to ``decoder_channels[0]``; at each finer tap the running map is upsampled
bilinearly to the tap's size, added to the tap's 1x1 lateral projection and refined by a
depthwise-separable 3x3 block (depthwise 3x3, BN, ReLU, pointwise 1x1, BN, ReLU). A 3x3 head at
the finest tap used (stride 2 with four decoder stages, stride 4 with three) gives the depth logit
(plus a confidence logit), which is resized bilinearly to the input size. FastDepth (Wofk et al. 2019) showed this shape runs in real time on embedded CPUs.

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
from slam.paths import shared_dir

log = logging.getLogger(__name__)

IMAGENET_MOBILENET_V2 = shared_dir() / "weights" / "imagenet_mobilenet_v2" / "mobilenet_v2_imagenet_features.pth"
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
    stride 16, 8, 4 (and 2) taps; three values stop the decoder at stride 4. freeze_encoder_bn: keep
    the encoder's BatchNorm statistics fixed in training (batches of 4-8 images estimate them
    badly). frozen_encoder_blocks: the first this-many encoder blocks get no gradient (the
    high-resolution ones dominate CPU training time; 4 = everything up to stride 4; with 14 the
    whole stride <= 16 part is fixed and ``frozen_features`` can be computed once per image).
    coord_channels: feed normalised (x, y) pixel coordinates to every decoder block (road
    scenes: depth of the ground is mostly a function of the image row).
    depth_activation / depth_prior_m / confidence: as ``FCN8sDepth``.
    """

    def __init__(self, encoder_weights: str | Path | None = None, decoder_channels: tuple[int, ...] = (96, 64, 48, 32),
                 freeze_encoder_bn: bool = True, depth_activation: str = "exp", depth_prior_m: float = 3.0,
                 confidence: bool = False, frozen_encoder_blocks: int = 0, coord_channels: bool = False):
        super().__init__()
        import torchvision

        self.activation, self.depth_prior_m, self.confidence = depth_activation, depth_prior_m, confidence
        self.freeze_encoder_bn = freeze_encoder_bn
        features = torchvision.models.mobilenet_v2(weights=None).features
        if encoder_weights is not None:
            _load_features(features, Path(encoder_weights))
        self.encoder = features[: TAPS[-1] + 1]
        self.n_frozen = frozen_encoder_blocks
        for p in self.encoder[:frozen_encoder_blocks].parameters():
            p.requires_grad_(False)
        self.coord_channels = coord_channels
        n_coord = 2 if coord_channels else 0
        c = list(decoder_channels)
        if len(c) not in (3, 4):
            raise ConfigError(f"decoder_channels needs 3 or 4 values (strides 16, 8, 4[, 2]), got {decoder_channels}")
        self.taps = TAPS[-len(c) - 1:]
        self.lateral_top = nn.Conv2d(TAP_CHANNELS[-1], c[0], 1)
        self.laterals = nn.ModuleList()
        self.fuse = nn.ModuleList()
        c_run = c[0]
        for c_tap, c_out in zip(TAP_CHANNELS[-2::-1], c):  # zip stops after len(c) taps
            self.laterals.append(nn.Conv2d(c_tap, c_run, 1))
            self.fuse.append(_dwsep(c_run + n_coord, c_out))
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

    def _run_encoder(self, x: torch.Tensor, first: int, last: int, taps: list[torch.Tensor]) -> torch.Tensor:
        for i in range(first, last):
            x = self.encoder[i](x)
            if i in self.taps:
                taps.append(x)
        return x

    def frozen_features(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """The output of the frozen encoder prefix and the taps inside it, without gradient.

        image: (B, 3, H, W) normalised RGB. Returns ``x`` (the prefix output), ``tap0..tapK``
        and ``hw`` (2,) int64 input size; ``forward(frozen=...)`` continues from them, so training
        with a frozen prefix can compute it once per image.
        """
        taps: list[torch.Tensor] = []
        with torch.no_grad():
            x = self._run_encoder(image, 0, self.n_frozen, taps)
        return {"x": x, **{f"tap{k}": t for k, t in enumerate(taps)}, "hw": torch.tensor(image.shape[-2:])}

    def forward(self, image: torch.Tensor | None = None, frozen: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """image: (B, 3, H, W) float, ImageNet-normalised RGB, any H, W >= 32; or ``frozen``, the
        batched output of ``frozen_features`` (then ``image`` is not needed).

        Returns ``depth_m`` (B, 1, H, W) float > 0 metres, and with ``confidence=True`` also
        ``confidence`` and ``log_sigma`` (B, 1, H, W) (see ``nets.depth_fcn.confidence_outputs``).
        """
        taps: list[torch.Tensor] = []
        if frozen is None:
            h, w = image.shape[-2:]
            x = self._run_encoder(image, 0, len(self.encoder), taps)
        else:
            h, w = (int(v) for v in frozen["hw"].reshape(-1, 2)[0])
            taps = [frozen[f"tap{k}"] for k in range(sum(1 for key in frozen if key.startswith("tap")))]
            x = self._run_encoder(frozen["x"], self.n_frozen, len(self.encoder), taps)
        y = self.lateral_top(taps[-1])
        for tap, lateral, fuse in zip(taps[-2::-1], self.laterals, self.fuse):
            y = nnf.interpolate(y, size=tap.shape[-2:], mode="bilinear", align_corners=False)
            y = y + lateral(tap)
            if self.coord_channels:
                y = torch.cat([y, _coords(y)], 1)
            y = fuse(y)
        score = nnf.interpolate(self.head(y), size=(h, w), mode="bilinear", align_corners=False)
        out = {"depth_m": depth_activation(score[:, :1], self.activation, self.depth_prior_m)}
        if self.confidence:
            out.update(confidence_outputs(score[:, 1:2]))
        return out


def _coords(y: torch.Tensor) -> torch.Tensor:
    """(B, 2, h, w) normalised pixel coordinates in [-1, 1] (x then y) shaped like ``y``."""
    b, _, h, w = y.shape
    gy = torch.linspace(-1.0, 1.0, h, dtype=y.dtype).view(1, 1, h, 1).expand(b, 1, h, w)
    gx = torch.linspace(-1.0, 1.0, w, dtype=y.dtype).view(1, 1, 1, w).expand(b, 1, h, w)
    return torch.cat([gx, gy], 1)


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
