"""MetricNet as a place encoder for loop closing: descriptors, a keyframe database, batched queries.

Each keyframe's descriptor is stored once as unit rows (N, P, D) (P = grid^2 patch vectors, or 1 for
the whole-map variants) plus their norms (N, P). A query computes the N similarity matrices in one
matrix product ((P, D) x (D, N P)) and the variant's score
formula on all of them at once, so its cost grows linearly with N and has no Python loop over
keyframes. Storage can be float16 (half the bytes and, the query being memory-bound, half the
time; the product runs in float16, about 5e-4 relative error) and/or projected on a PCA basis fitted beforehand on other images
(``fit_pca_basis``): D -> k per patch, dot products approximately kept.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from nets.metricnet import (
    INPUT_HW,
    MetricNet,
    describe_features,
    load_metricnet,
    scores_from_matrices,
    unit_and_norm,
)
from slam.errors import ConfigError

logger = logging.getLogger(__name__)


def images_to_tensor(rgbs: Sequence[np.ndarray], input_hw: tuple[int, int] = INPUT_HW) -> torch.Tensor:
    """Resize (area interpolation) and stack images for the trunk.

    rgbs: B images (H, W, 3) uint8 RGB (any size; gray (H, W) is replicated). Returns
    (B, 3, input_hw[0], input_hw[1]) float32 in [0, 1].
    """
    out = []
    for rgb in rgbs:
        if rgb.ndim == 2:
            rgb = np.repeat(rgb[..., None], 3, axis=2)
        if rgb.dtype != np.uint8 or rgb.shape[2] != 3:
            raise ValueError(f"expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        if rgb.shape[:2] != tuple(input_hw):
            rgb = cv2.resize(rgb, (input_hw[1], input_hw[0]), interpolation=cv2.INTER_AREA)
        out.append(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1))
    return torch.stack(out).float() / 255.0


def fit_pca_basis(descriptors: np.ndarray, dim: int) -> np.ndarray:
    """An uncentred PCA basis (top right singular vectors) of unit patch vectors.

    Uncentred, so that projected dot products approximate the original ones (the cosines MetricNet
    compares), not the covariance. descriptors: (M, D) float (rows are normalised here);
    dim <= min(M, D). Returns (D, dim) float32 with orthonormal columns.
    """
    X = np.asarray(descriptors, dtype=np.float64)
    X = X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
    if not 1 <= dim <= min(X.shape):
        raise ConfigError(f"PCA dimension {dim} must be in 1..{min(X.shape)} for {X.shape[0]} training vectors of size {X.shape[1]}")
    # Eigenvectors of the small Gram matrix give the right singular vectors cheaply when M << D.
    G = X @ X.T
    evals, evecs = np.linalg.eigh(G)
    order = np.argsort(evals)[::-1][:dim]
    V = X.T @ evecs[:, order] / np.sqrt(np.maximum(evals[order], 1e-12))
    return V.astype(np.float32)


class PlaceDatabase:
    """Keyframe descriptors stored once; one batched product scores a query against all of them.

    Args:
        variant: the MetricNet variant whose score formula is applied (see ``nets.metricnet``).
        dtype: storage type of the unit rows, "float32" or "float16".
    """

    def __init__(self, variant: str, dtype: Literal["float32", "float16"] = "float32") -> None:
        self.variant = variant
        self.dtype = np.dtype(dtype)
        self._units: np.ndarray | None = None  # (capacity, P, D)
        self._norms: np.ndarray | None = None  # (capacity, P) float32
        self._ids = np.zeros(0, dtype=np.int64)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes_per_keyframe(self) -> int:
        """Bytes stored per keyframe (unit rows + norms + id); 0 before the first add."""
        if self._units is None:
            return 0
        P, D = self._units.shape[1:]
        return P * D * self.dtype.itemsize + P * 4 + 8

    def _grow(self, need: int, P: int, D: int) -> None:
        cap = 0 if self._units is None else self._units.shape[0]
        if need <= cap:
            return
        new_cap = max(need, 2 * cap, 64)
        units = np.zeros((new_cap, P, D), dtype=self.dtype)
        norms = np.zeros((new_cap, P), dtype=np.float32)
        ids = np.zeros(new_cap, dtype=np.int64)
        if self._units is not None:
            units[: self._n] = self._units[: self._n]
            norms[: self._n] = self._norms[: self._n]
            ids[: self._n] = self._ids[: self._n]
        self._units, self._norms, self._ids = units, norms, ids

    def add_many(self, kf_ids: Sequence[int] | np.ndarray, descriptors: np.ndarray) -> None:
        """Store keyframes. kf_ids: (B,) int; descriptors: (B, P, D) float."""
        desc = torch.as_tensor(np.asarray(descriptors, dtype=np.float32))
        if desc.ndim != 3:
            raise ValueError(f"descriptors must be (B, P, D), got {tuple(desc.shape)}")
        if self._units is not None and desc.shape[1:] != self._units.shape[1:]:
            raise ValueError(f"descriptor shape {tuple(desc.shape[1:])} differs from the stored {self._units.shape[1:]}")
        unit, norm = unit_and_norm(desc)
        B, P, D = desc.shape
        self._grow(self._n + B, P, D)
        self._units[self._n : self._n + B] = unit.numpy().astype(self.dtype)
        self._norms[self._n : self._n + B] = norm.numpy()
        self._ids[self._n : self._n + B] = np.asarray(kf_ids, dtype=np.int64)
        self._n += B

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        """Store one keyframe. descriptor: (P, D) float, as returned by the encoder."""
        self.add_many([kf_id], np.asarray(descriptor)[None])

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Score a descriptor (P, D) against every stored keyframe.

        Returns kf_ids (N,) int64 in insertion order and scores (N,) float32 in [0, 1].
        """
        if self._n == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
        q, qn = unit_and_norm(torch.as_tensor(np.asarray(descriptor, dtype=np.float32)))
        units = torch.from_numpy(self._units[: self._n])
        norms = torch.from_numpy(self._norms[: self._n])
        with torch.no_grad():
            M = self._matrices(q.to(units.dtype), units)
            scores = scores_from_matrices(M, self.variant, qn[None], norms)
        return self._ids[: self._n].copy(), scores.numpy().astype(np.float32)

    @staticmethod
    def _matrices(q: torch.Tensor, units: torch.Tensor) -> torch.Tensor:
        """q (P, D), units (N, P, D) of one dtype -> (N, P, P) float32, M[n, i, j] = <q_i, s_nj>.

        One (P, D) x (D, N P) product over the stored rows as they lie in memory (no copy): the
        query is memory-bound, so float16 storage also halves its time.
        """
        N, P, D = units.shape
        M = (q @ units.view(N * P, D).T).view(q.shape[0], N, P).permute(1, 0, 2)
        return M.float().clamp(0.0, 1.0)


class MetricNetModelConfig(BaseModel):
    """The MetricNet network: trunk, tap, grid and score (shared by the encoder and training)."""

    model_config = ConfigDict(extra="forbid")

    backbone: Literal["alexnet", "mobilenet_v2"] = "mobilenet_v2"
    """Trunk: the seed's AlexNet (ImageNet weights only if a local checkpoint exists) or MobileNetV2."""
    layer: str | None = None
    """Trunk tap (alexnet conv1..conv5, mobilenet_v2 features.N); None = the backbone's default."""
    grid: int = Field(2, ge=1, le=8)
    """Patches per side (2 = the seed's 2x2)."""
    variant: str = "metricnet"
    """Score formula (nets.metricnet.VARIANTS)."""
    weights: str | None = None
    """ImageNet trunk checkpoint; None = look in ../shared/weights and the torch hub cache (else random
    with a warning); 'random'."""
    input_hw: tuple[int, int] = INPUT_HW
    """Network input size (height, width) in pixels; images are resized to it."""


class MetricNetEncoderConfig(MetricNetModelConfig):
    """The MetricNet place encoder of loop closing (``semslam run`` selects it by name)."""

    checkpoint: str | None = None
    """A MetricNet checkpoint from `semslam train metricnet` (overrides backbone/layer/weights)."""
    fp16: bool = False
    """Store descriptors as float16 (half the bytes)."""
    pca_path: str | None = None
    """A .npy (D, k) basis from fit_pca_basis, applied to every patch vector (None = full size)."""
    device: str = "cpu"
    """Torch device of the trunk."""


class MetricNetPlaceEncoder:
    """The ``PlaceEncoder`` of loop closing backed by MetricNet.

    ``encode(rgb)`` gives a (P, D) float32 descriptor, ``add(kf_id, descriptor)`` stores it,
    ``query(descriptor)`` returns (kf_ids (N,) int64, scores (N,) float32) against every stored
    keyframe (higher = more likely the same place; in [0, 1]).

    Args:
        model: the network (its variant and grid decide the descriptor and the score).
        fp16: float16 storage.
        pca_basis: (D, k) float32 projection applied to every patch vector, or None.
        input_hw: network input (height, width).
        device: torch device of the trunk.
    """

    min_score = 0.08
    """Score floor for loop proposals (``LoopClosingConfig.min_score`` overrides it): on the
    synthetic loop true revisits score 0.10-0.42 and other places 0.01-0.03 (ImageNet MobileNetV2
    features.17, 2x2)."""

    def __init__(
        self,
        model: MetricNet,
        *,
        fp16: bool = False,
        pca_basis: np.ndarray | None = None,
        input_hw: tuple[int, int] = INPUT_HW,
        device: str = "cpu",
    ) -> None:
        self.model = model.eval().to(device)
        self.device = device
        self.input_hw = tuple(input_hw)
        self.pca_basis = None if pca_basis is None else torch.as_tensor(np.asarray(pca_basis, dtype=np.float32))
        self.db = PlaceDatabase(model.variant, "float16" if fp16 else "float32")

    @property
    def variant(self) -> str:
        return self.model.variant

    def descriptors_from_features(self, F: torch.Tensor) -> np.ndarray:
        """Descriptors from trunk maps F (B, C, h, w): (B, P, D or k) float32 (PCA applied)."""
        with torch.no_grad():
            desc = describe_features(F, self.model.variant, self.model.grid).float().cpu()
            if self.pca_basis is not None:
                if desc.shape[-1] != self.pca_basis.shape[0]:
                    raise ConfigError(f"PCA basis is for D = {self.pca_basis.shape[0]}, descriptors have D = {desc.shape[-1]}")
                # Project unit rows and restore the norm, so that only directions are compressed.
                unit, norm = unit_and_norm(desc)
                proj = unit @ self.pca_basis
                desc = proj / proj.norm(dim=-1, keepdim=True).clamp_min(1e-12) * norm[..., None]
        return desc.numpy()

    def features(self, rgbs: Sequence[np.ndarray]) -> torch.Tensor:
        """Trunk maps of B images (H, W, 3) uint8 RGB -> (B, C, h, w) float32 on the device."""
        with torch.no_grad():
            return self.model.extract(images_to_tensor(rgbs, self.input_hw).to(self.device))

    def encode_batch(self, rgbs: Sequence[np.ndarray]) -> np.ndarray:
        """B images (H, W, 3) uint8 RGB -> (B, P, D) float32 descriptors."""
        return self.descriptors_from_features(self.features(rgbs))

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        """One image (H, W, 3) uint8 RGB -> (P, D) float32 descriptor."""
        return self.encode_batch([rgb])[0]

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        """Store a keyframe's descriptor (P, D)."""
        self.db.add(kf_id, descriptor)

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """kf_ids (N,) int64 and scores (N,) float32 of every stored keyframe against descriptor (P, D)."""
        return self.db.query(descriptor)

    def __len__(self) -> int:
        return len(self.db)


def build_metricnet_encoder(cfg: MetricNetEncoderConfig | None = None) -> MetricNetPlaceEncoder:
    """The place encoder described by ``cfg`` (defaults: ImageNet MobileNetV2, MetricNet 2x2)."""
    cfg = cfg or MetricNetEncoderConfig()
    if cfg.checkpoint:
        model = load_metricnet(cfg.checkpoint, variant=cfg.variant, grid=cfg.grid)
    else:
        model = MetricNet(cfg.backbone, cfg.layer, cfg.grid, cfg.variant, cfg.weights)
    basis = None
    if cfg.pca_path:
        path = Path(cfg.pca_path)
        if not path.is_file():
            raise ConfigError(f"{path}: PCA basis file not found")
        basis = np.load(path)
    return MetricNetPlaceEncoder(model, fp16=cfg.fp16, pca_basis=basis, input_hw=cfg.input_hw, device=cfg.device)
