"""MetricNet (seed 001): a loop-closure scorer made of a CNN trunk, a Channel Weighting Module and a
patch-by-patch Similarity Measurement Module.

The equations (SPEC.md, "Seed 001"), for one feature map ``F`` (C, H, W) of each image:

CWM (no parameters): ``T_c = #{(h, w): F_c[h, w] > 0} / (H W)``; ``W_c = log(sum_k T_k / T_c)`` if
``T_c > 0`` else 0; ``F_weight,c = W_c F_c`` (rare channels are amplified, like IDF).

SMM (no parameters): crop ``F_weight`` to a multiple of the grid ``G`` (see ``crop_to_grid``), cut it
into ``P = G^2`` equal patches (row-major), flatten each to ``f^i`` (D = C (H/G) (W/G)) and form
``M_ij = cos(f_0^i, f_1^j)`` (P, P), in [0, 1] since the vectors are non-negative. Then
``S_dia`` = mean of the diagonal, ``S_off`` = mean of the P (P - 1) off-diagonal entries,
``d = S_dia - S_off``, ``alpha = (e^d - 1) / (e - 1)`` if ``d >= 0`` else 0,
``gamma_i = (sum_{j != i} M_ij + sum_{j != i} M_ji) / (2 (P - 1))`` (= /6 for 2x2),
``k_i = max(M_ii - gamma_i, 0)``, ``omega_i = k_i / sum_j k_j`` and ``S = alpha sum_i omega_i M_ii``.
When every ``k_i`` is 0 we set ``omega = 0`` and ``S = 0``; this never contradicts alpha, because
``sum_i k_i = 0`` implies ``d <= 0`` and hence ``alpha = 0`` (sum the inequalities M_ii <= gamma_i).
``S`` is symmetric in the two images (every term is invariant under ``M -> M^T``). Note that identical
inputs give ``S = alpha = (e^(1 - S_off) - 1) / (e - 1)``, which is 1 only when the patches are
mutually orthogonal (``S_off = 0``); the ``omega`` part alone is exactly 1.

Variants (``VARIANTS``; any patch variant takes a grid, "metricnet_3x3" is grid 3):
``metricnet`` the equations above; ``omega`` omega_i = 1/P (the seed's MetricNet_omega);
``alpha`` alpha = sigmoid(d) (MetricNet_alpha); ``ave_simi`` S = mean of all of M;
``pairwise`` cosine of the whole raw trunk maps (no CWM, no patches; the seed's Pairwise);
``cosine`` cosine of the whole CWM-weighted maps; ``euclidean`` ``1 - |a - b| / (|a| + |b|)`` of the
whole CWM-weighted maps (in [0, 1], 1 when equal; only its ordering matters for PR curves).

Trunks (the seed's FEN): ``alexnet`` = torchvision ``alexnet().features`` cut after a conv's ReLU
(``conv5`` default: 240x320 -> 256x14x19, the seed's Table 1, last max-pool dropped) and
``mobilenet_v2`` = torchvision ``mobilenet_v2().features[: layer + 1]``. MobileNetV2 block outputs
are linear bottlenecks (signed), while CWM counts positive responses and M lies in [0, 1] only for
non-negative vectors, so every trunk ends with a ReLU (a no-op after AlexNet's ReLUs and after
``features.18``'s ReLU6). The trunk takes RGB in [0, 1] and applies the ImageNet normalisation itself.

CWM's weights ``W_c`` are counts: they are treated as constants by back-propagation (gradients
reach the trunk through ``F_c``).
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import torch
import torch.nn.functional as nnf
from torch import nn

from slam.errors import ConfigError

logger = logging.getLogger(__name__)

BACKBONES = ("alexnet", "mobilenet_v2")
PATCH_VARIANTS = ("metricnet", "omega", "alpha", "ave_simi")
WHOLE_VARIANTS = ("pairwise", "cosine", "euclidean")
VARIANTS = PATCH_VARIANTS + WHOLE_VARIANTS

ALEXNET_LAYERS = {"conv1": 2, "conv2": 5, "conv3": 8, "conv4": 10, "conv5": 12}
"""AlexNet tap name -> length of the ``features`` prefix kept (ends after that conv's ReLU)."""

DEFAULT_LAYER = {"alexnet": "conv5", "mobilenet_v2": "features.17"}
"""Default taps: AlexNet conv5 (the seed's); MobileNetV2 features.17 (320 x 8 x 10 at 240x320), the best
of features.4/7/10/13/16/17/18 on the RTAB-Map loop samples (so chosen on that evaluation set)."""
INPUT_HW = (240, 320)
"""The seed's input size (height, width); images are resized to it before the trunk."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

REGISTRY_WEIGHTS = {"alexnet": "imagenet_alexnet", "mobilenet_v2": "imagenet_mobilenet_v2"}
"""The ``nets.weights`` entry of each backbone's ImageNet trunk (found locally; ``semslam weights fetch``)."""


# ----------------------------------------------------------------------------------------------
# CWM and SMM as plain functions (no parameters)


def channel_weights(F: torch.Tensor) -> torch.Tensor:
    """CWM weights ``W_c = log(sum_k T_k / T_c)`` (0 where ``T_c = 0``) per image.

    F: (B, C, H, W) float feature maps. Returns (B, C) float, no gradient (counts).
    """
    with torch.no_grad():
        T = (F > 0).float().mean(dim=(-2, -1))  # (B, C) fraction of positive pixels
        total = T.sum(dim=-1, keepdim=True)
        W = torch.where(T > 0, torch.log(total / T.clamp_min(1e-12)), torch.zeros_like(T))
    return W.to(F.dtype)


def channel_weighting(F: torch.Tensor) -> torch.Tensor:
    """CWM: ``F_weight,c = W_c F_c``. F: (B, C, H, W) -> (B, C, H, W), same dtype."""
    return F * channel_weights(F)[..., None, None]


def crop_to_grid(F: torch.Tensor, grid: int) -> torch.Tensor:
    """Centre-crop the spatial size of F to multiples of ``grid`` so that all patches are equal.

    The remainder ``r = H mod grid`` loses ``r // 2`` rows at the top and the rest at the bottom
    (same for columns): AlexNet's 14x19 conv5 map becomes 14x18 (last column dropped) for a 2x2
    grid and 12x18 for 3x3. F: (B, C, H, W) -> (B, C, grid * (H // grid), grid * (W // grid)).
    """
    H, W = F.shape[-2:]
    if H < grid or W < grid:
        raise ConfigError(f"feature map {H}x{W} is smaller than the {grid}x{grid} patch grid")
    h, w = grid * (H // grid), grid * (W // grid)
    top, left = (H - h) // 2, (W - w) // 2
    return F[..., top : top + h, left : left + w]


def patch_vectors(F: torch.Tensor, grid: int) -> torch.Tensor:
    """Cut F into ``grid x grid`` equal patches, row-major, each flattened (channel, row, column).

    F: (B, C, H, W) -> (B, P, D) with P = grid^2, D = C (H // grid) (W // grid) after
    ``crop_to_grid``. Not normalised.
    """
    F = crop_to_grid(F, grid)
    B, C, H, W = F.shape
    h, w = H // grid, W // grid
    x = F.reshape(B, C, grid, h, grid, w).permute(0, 2, 4, 1, 3, 5)  # (B, gy, gx, C, h, w)
    return x.reshape(B, grid * grid, C * h * w)


def cosine_matrix(f0: torch.Tensor, f1: torch.Tensor) -> torch.Tensor:
    """``M_ij = cos(f0_i, f1_j)``, clamped to [0, 1] (the cosines of non-negative vectors already are).

    f0: (..., P, D), f1: (..., Q, D) -> (..., P, Q). A zero vector has cosine 0 with everything.
    """
    u0 = nnf.normalize(f0, dim=-1, eps=1e-12)
    u1 = nnf.normalize(f1, dim=-1, eps=1e-12)
    return (u0 @ u1.transpose(-1, -2)).clamp(0.0, 1.0)


def smm_terms(M: torch.Tensor) -> dict[str, torch.Tensor]:
    """Every SMM quantity of a similarity matrix, for P >= 2 patches.

    M: (..., P, P) in [0, 1]. Returns a dict of tensors:
      ``s_dia`` (...), ``s_off`` (...), ``d`` (...), ``alpha`` (...) = (e^d - 1) / (e - 1) or 0,
      ``gamma`` (..., P), ``k`` (..., P), ``omega`` (..., P) (all 0 when every k_i is 0),
      ``score`` (...) = alpha * sum_i omega_i M_ii.
    """
    P = M.shape[-1]
    if P < 2 or M.shape[-2] != P:
        raise ValueError(f"SMM needs a square matrix with at least 2 patches, got {tuple(M.shape[-2:])}")
    diag = M.diagonal(dim1=-2, dim2=-1)
    row_off = M.sum(-1) - diag
    col_off = M.sum(-2) - diag
    s_dia = diag.mean(-1)
    s_off = row_off.sum(-1) / (P * (P - 1))
    d = s_dia - s_off
    alpha = torch.expm1(d.clamp_min(0.0)) / (math.e - 1.0)
    gamma = (row_off + col_off) / (2 * (P - 1))
    k = (diag - gamma).clamp_min(0.0)
    ksum = k.sum(-1, keepdim=True)
    omega = torch.where(ksum > 0, k / ksum.clamp_min(1e-12), torch.zeros_like(k))
    score = alpha * (omega * diag).sum(-1)
    return {"s_dia": s_dia, "s_off": s_off, "d": d, "alpha": alpha, "gamma": gamma, "k": k, "omega": omega, "score": score}


def matrix_score(M: torch.Tensor, variant: str = "metricnet") -> torch.Tensor:
    """The score S of a patch variant from its similarity matrix.

    M: (..., P, P) in [0, 1]; variant one of ``PATCH_VARIANTS``; P = 1 (a whole-map cosine) gives
    ``M[..., 0, 0]``. Returns (...) in [0, 1].
    """
    if M.shape[-1] == 1:
        return M[..., 0, 0]
    if variant == "ave_simi":
        return M.mean(dim=(-2, -1))
    t = smm_terms(M)
    if variant == "metricnet":
        return t["score"]
    diag = M.diagonal(dim1=-2, dim2=-1)
    if variant == "omega":
        return t["alpha"] * diag.mean(-1)
    if variant == "alpha":
        return torch.sigmoid(t["d"]) * (t["omega"] * diag).sum(-1)
    raise ConfigError(f"unknown patch variant {variant!r}; expected one of {', '.join(PATCH_VARIANTS)}")


def euclidean_similarity(cos: torch.Tensor, norm0: torch.Tensor, norm1: torch.Tensor) -> torch.Tensor:
    """``1 - |a - b| / (|a| + |b|)`` from ``cos(a, b)`` and the norms (broadcast). In [0, 1]."""
    dist2 = (norm0**2 + norm1**2 - 2 * norm0 * norm1 * cos).clamp_min(0.0)
    return 1.0 - torch.sqrt(dist2 + 1e-12) / (norm0 + norm1).clamp_min(1e-12)


def parse_variant(name: str, grid: int = 2) -> tuple[str, int]:
    """``"metricnet_3x3"`` -> ("metricnet", 3); ``"omega"`` -> ("omega", grid). Unknown names raise."""
    base, g = name, grid
    m = re.fullmatch(r"([a-z_]+?)_(\d+)x(\d+)", name)
    if m:
        if m.group(2) != m.group(3):
            raise ConfigError(f"variant {name!r}: only square grids are supported")
        base, g = m.group(1), int(m.group(2))
    if base not in VARIANTS:
        raise ConfigError(f"unknown MetricNet variant {name!r}; expected one of {', '.join(VARIANTS)} (patch ones may end in _GxG)")
    if base in WHOLE_VARIANTS and base != name:
        raise ConfigError(f"variant {name!r}: {base} compares whole maps and takes no grid")
    if g < 1:
        raise ConfigError(f"variant {name!r}: grid must be >= 1")
    return base, g


def describe_features(F: torch.Tensor, variant: str, grid: int) -> torch.Tensor:
    """What a variant compares, from the raw (non-negative) trunk maps.

    F: (B, C, H, W). Returns (B, P, D) float, not normalised: the CWM-weighted patch vectors for
    patch variants (P = grid^2), the whole raw map for ``pairwise`` and the whole CWM-weighted map
    for ``cosine``/``euclidean`` (P = 1, D = C H W, uncropped).
    """
    if variant == "pairwise":
        return F.flatten(1)[:, None, :]
    Fw = channel_weighting(F)
    if variant in ("cosine", "euclidean"):
        return Fw.flatten(1)[:, None, :]
    return patch_vectors(Fw, grid)


def cross_matrices(unit0: torch.Tensor, unit1: torch.Tensor) -> torch.Tensor:
    """Every similarity matrix between two sets of descriptors, in one matrix product.

    unit0: (A, P, D), unit1: (B, P, D) unit rows -> (A, B, P, P) in [0, 1],
    ``M[a, b, i, j] = cos(unit0[a, i], unit1[b, j])``.
    """
    return torch.einsum("apd,bqd->abpq", unit0, unit1).clamp(0.0, 1.0)


def scores_from_matrices(
    M: torch.Tensor, variant: str, norm0: torch.Tensor | None = None, norm1: torch.Tensor | None = None
) -> torch.Tensor:
    """Scores of a variant from cosine matrices (and, for ``euclidean``, the descriptor norms).

    M: (..., P, P) cosines in [0, 1]; norm0, norm1: (..., P) norms of the descriptors of each
    side (broadcast against M's leading dims; needed only for euclidean). Returns (...).
    """
    if variant == "euclidean":
        if norm0 is None or norm1 is None:
            raise ValueError("the euclidean variant needs the descriptor norms")
        return euclidean_similarity(M[..., 0, 0], norm0[..., 0], norm1[..., 0])
    return matrix_score(M, variant)


def unit_and_norm(desc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """desc: (..., P, D) -> (unit rows (..., P, D), norms (..., P)); zero rows stay zero."""
    norm = desc.norm(dim=-1)
    return desc / norm.clamp_min(1e-12)[..., None], norm


# ----------------------------------------------------------------------------------------------
# The trunk (FEN)


def _resolve_weights(backbone: str, weights: str | Path | None) -> Path | None:
    """The ImageNet file to load: an explicit path, else a known local file, else None (random)."""
    if weights is not None and str(weights) == "random":
        return None
    if weights is not None:
        path = Path(weights).expanduser()
        if not path.is_file():
            raise ConfigError(f"{path}: {backbone} weights file not found")
        return path
    from nets.weights import candidates as weight_candidates, entry, locate

    name = REGISTRY_WEIGHTS[backbone]
    path = locate(name)
    if path is not None:
        return path
    candidates = [p for _, p in weight_candidates(entry(name))]
    logger.warning(
        "no ImageNet %s weights found (looked in %s): the trunk is RANDOMLY INITIALISED; "
        "figures from it describe an untrained network",
        backbone,
        ", ".join(str(c) for c in candidates),
    )
    return None


def _alexnet_features() -> nn.Sequential:
    """torchvision's ``alexnet().features`` (same modules, indices and default initialisation),
    built without the 58 M-parameter classifier that ``torchvision.models.alexnet`` would allocate."""
    return nn.Sequential(
        nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2),
        nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(64, 192, kernel_size=5, padding=2),
        nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(192, 384, kernel_size=3, padding=1),
        nn.ReLU(),
        nn.Conv2d(384, 256, kernel_size=3, padding=1),
        nn.ReLU(),
        nn.Conv2d(256, 256, kernel_size=3, padding=1),
        nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2),
    )


def _load_features_state(features: nn.Sequential, path: Path, backbone: str) -> None:
    """Load the ``features.*`` tensors of a torchvision classifier state dict (also a bare
    ``features`` state dict, or a torchvision reference-script checkpoint {"model": ...})."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if any(k.startswith("features.") for k in state):
        state = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
    result = features.load_state_dict(state, strict=False)
    if result.missing_keys:
        raise ConfigError(
            f"{path}: not a torchvision {backbone} checkpoint ({len(result.missing_keys)} trunk tensors missing, e.g. {result.missing_keys[0]})"
        )


def mobilenet_layer_index(layer: str | int) -> int:
    """``"features.13"`` / ``"13"`` / 13 -> 13 (0..18)."""
    text = str(layer).removeprefix("features.")
    if not text.isdigit() or not 0 <= int(text) <= 18:
        raise ConfigError(f"mobilenet_v2 layer {layer!r}: expected 'features.N' with N in 0..18")
    return int(text)


def build_trunk(backbone: str, layer: str | int | None, weights: str | Path | None) -> tuple[nn.Sequential, str, str]:
    """The truncated torchvision trunk ending in a ReLU, its layer name and where its weights came from.

    Returns (trunk, layer_name, weights_source) with weights_source a file path or ``"random"``.
    """
    import torchvision

    if backbone not in BACKBONES:
        raise ConfigError(f"unknown MetricNet backbone {backbone!r}; expected one of {', '.join(BACKBONES)}")
    layer = DEFAULT_LAYER[backbone] if layer is None else layer
    path = _resolve_weights(backbone, weights)
    if backbone == "alexnet":
        if str(layer) not in ALEXNET_LAYERS:
            raise ConfigError(f"alexnet layer {layer!r}: expected one of {', '.join(ALEXNET_LAYERS)}")
        features = _alexnet_features()
        name, end = str(layer), ALEXNET_LAYERS[str(layer)]
    else:
        features = torchvision.models.mobilenet_v2(weights=None).features
        end = mobilenet_layer_index(layer) + 1
        name = f"features.{end - 1}"
    if path is not None:
        _load_features_state(features, path, backbone)
    layers = list(features[:end])
    for m in layers:
        if isinstance(m, nn.ReLU):
            m.inplace = False
    return nn.Sequential(*layers, nn.ReLU()), name, str(path) if path else "random"


class MetricNet(nn.Module):
    """Trunk + CWM + SMM; scores a pair of images as the probability that they show the same place.

    Args:
        backbone: "alexnet" (the seed's) or "mobilenet_v2".
        layer: trunk tap; alexnet "conv1".."conv5" (default conv5), mobilenet_v2 "features.N"
            (default features.17: 320 x 8 x 10 at 240x320).
        grid: patches per side for the patch variants (2 = the seed's 2x2; 3 = MetricNet_3x3).
        variant: one of ``VARIANTS`` (see the module docstring).
        weights: None = the registry's ImageNet file (``nets.weights``, found locally), else random
            with a warning; "random" = random on purpose; a path = that torchvision checkpoint.
    """

    def __init__(
        self,
        backbone: str = "alexnet",
        layer: str | int | None = None,
        grid: int = 2,
        variant: str = "metricnet",
        weights: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.variant, self.grid = parse_variant(variant, grid)
        self.backbone = backbone
        self.trunk, self.layer, self.weights_source = build_trunk(backbone, layer, weights)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def set_variant(self, variant: str, grid: int = 2) -> None:
        """Switch the score formula and grid ("name_GxG" sets the grid); the trunk serves every variant."""
        self.variant, self.grid = parse_variant(variant, grid)

    @property
    def pretrained(self) -> bool:
        return self.weights_source != "random"

    def label(self) -> str:
        """``backbone/layer/variant_GxG (weights)`` for figures and logs."""
        grid = f"_{self.grid}x{self.grid}" if self.variant in PATCH_VARIANTS else ""
        weights = f"weights {Path(self.weights_source).name}" if self.pretrained else "RANDOM init"
        return f"{self.backbone}/{self.layer}/{self.variant}{grid} ({weights})"

    def extract(self, images: torch.Tensor) -> torch.Tensor:
        """Trunk maps. images: (B, 3, H, W) float RGB in [0, 1] -> F: (B, C, h, w) >= 0."""
        return self.trunk((images - self.mean) / self.std)

    def describe(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 3, H, W) float RGB in [0, 1] -> (B, P, D) descriptors (see ``describe_features``)."""
        return describe_features(self.extract(images), self.variant, self.grid)

    def score(self, desc0: torch.Tensor, desc1: torch.Tensor) -> torch.Tensor:
        """Scores of descriptor pairs. desc0, desc1: (B, P, D) -> (B,) in [0, 1]."""
        u0, n0 = unit_and_norm(desc0)
        u1, n1 = unit_and_norm(desc1)
        M = (u0 @ u1.transpose(-1, -2)).clamp(0.0, 1.0)
        return scores_from_matrices(M, self.variant, n0, n1)

    def forward(self, image0: torch.Tensor, image1: torch.Tensor) -> dict[str, torch.Tensor]:
        """Score image pairs.

        Input:
            image0: (B, 3, H, W) float RGB in [0, 1] (the seed's size is 240 x 320)
            image1: (B, 3, H, W) float RGB in [0, 1]
        Output (dict):
            score: (B,) float in [0, 1], S of the variant
            matrix: (B, P, P) float in [0, 1], M_ij = cos(patch i of image0, patch j of image1)
        """
        d = self.describe(torch.cat([image0, image1]))
        d0, d1 = d.split(image0.shape[0])
        return {"score": self.score(d0, d1), "matrix": cosine_matrix(d0, d1)}

    def config(self) -> dict:
        """Constructor arguments that rebuild this network (weights aside)."""
        return {"backbone": self.backbone, "layer": self.layer, "grid": self.grid, "variant": self.variant}


def count_params(model: nn.Module) -> int:
    """Number of parameters of ``model``."""
    return sum(p.numel() for p in model.parameters())


def load_metricnet(checkpoint: str | Path, variant: str | None = None, grid: int | None = None) -> MetricNet:
    """A MetricNet from a checkpoint written by ``nets.train_metricnet`` ({model, config, ...}).

    variant and grid override the trained ones (the trunk serves every variant).
    """
    path = Path(checkpoint)
    if not path.is_file():
        raise ConfigError(f"{path}: MetricNet checkpoint not found")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    cfg = ckpt.get("config", {})
    net = MetricNet(
        backbone=cfg.get("backbone", "alexnet"),
        layer=cfg.get("layer"),
        grid=int(grid or cfg.get("grid", 2)),
        variant=variant or cfg.get("variant", "metricnet"),
        weights="random",
    )
    net.load_state_dict(ckpt["model"])
    net.weights_source = f"trained:{path}"
    return net
