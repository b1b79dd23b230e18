"""Training of MetricNet on labelled image pairs (the seed's recipe): BCE on the score S.

Pairs come from posed sequences (any registered dataset with ground-truth poses: "same place" =
camera centres within ``same_max_dist_m`` and optical axes within ``same_max_angle_deg``,
"different" = centres farther than ``diff_min_dist_m``) or from a loop ground-truth matrix
(RTAB-Map layout, see ``nets.eval_loops.load_loop_dataset``). Frames are split into train and
validation by interleaved blocks of ``val_block_frames`` consecutive frames, so that no pair mixes
the two splits and both splits see near and far pairs.

Only the last ``trainable_blocks`` parameterised modules of the trunk are trained (None = all, the
seed's end-to-end fine-tuning); the frozen prefix is run once per image and cached, which makes CPU
training of the last MobileNetV2 blocks take minutes. BatchNorm layers keep their ImageNet
statistics (eval mode): batches of a few hundred images from one sequence would corrupt them.

Optimiser and schedule (seed): Adam, betas (0.9, 0.99), lr 1e-3 x 0.1 every 30 epochs, up to 70
epochs, batch 64 pairs, early stopping on validation AP. Checkpoints ``last.pt`` and ``best.pt`` are
{model, optimizer, lr_scheduler, epoch, config, best_val_ap, history}; ``resume`` continues from one.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from nets.distributed import DistContext, context
from nets.eval_loops import average_precision, candidate_mask, load_loop_dataset
from nets.metricnet import MetricNet, describe_features, parse_variant
from nets.place_db import MetricNetModelConfig, images_to_tensor
from slam.errors import ConfigError, DatasetError
from slam.paths import shared_dir

logger = logging.getLogger(__name__)

_KITTI07 = shared_dir() / "data" / "kitti_odometry_07_f0000-0159"


class PairSource(BaseModel):
    """Where labelled pairs come from."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["poses", "gt_matrix"] = "poses"
    """"poses": a dataset loader with GT poses; "gt_matrix": an RTAB-Map-style folder with samples_GT.bmp."""
    dataset: str = "kitti"
    """Loader name (slam.datasets registry) for kind "poses"."""
    path: str | None = str(_KITTI07)
    """Dataset root (poses) or folder (gt_matrix)."""
    sequence: str | None = None
    """Sequence of the loader, if it has several."""
    options: dict[str, Any] = Field(default_factory=dict)
    """Loader keyword options (e.g. synthetic: n_frames, seed, trajectory)."""
    stride: int = Field(1, ge=1)
    """Use every stride-th frame."""
    crop_aspect: float | None = None
    """Centre-crop every image to this width/height ratio before resizing (e.g. 1.333 for KITTI's
    3.3:1 frames to look like 4:3 test images); None = resize the whole image."""


class MetricNetTrainConfig(MetricNetModelConfig):
    """`semslam train metricnet`: the network (``MetricNetModelConfig``), the pairs, the optimiser (seed defaults)."""

    trainable_blocks: int | None = Field(1, ge=1)
    """Trained parameterised modules at the end of the trunk (None = all, end to end)."""

    sources: list[PairSource] = Field(default_factory=lambda: [PairSource()])
    """Pair sources; pairs are built within each source."""
    same_max_dist_m: float = Field(2.0, gt=0)
    """Same place: camera centres closer than this (metres) ..."""
    same_max_angle_deg: float = Field(20.0, gt=0)
    """... and optical axes within this angle (degrees)."""
    diff_min_dist_m: float = Field(20.0, gt=0)
    """Different place: camera centres farther than this (metres)."""
    min_frame_gap: int = Field(1, ge=1)
    """Positive pairs are at least this many (strided) frames apart (1 excludes only identical frames)."""
    gt_min_gap: int = Field(10, ge=0)
    """gt_matrix sources: candidate pairs have i - j > gt_min_gap (as in evaluation)."""
    neg_per_pos: float = Field(1.0, gt=0)
    """Negatives sampled per positive."""
    max_pairs: int = Field(4000, ge=2)
    """Upper bound on pairs per source and split (positives and negatives together)."""
    val_block_frames: int = Field(20, ge=1)
    """Length of the blocks of consecutive frames assigned to train or validation."""
    val_every_k_blocks: int = Field(4, ge=2)
    """Every k-th block is validation (4 -> 25 % of the frames)."""

    epochs: int = Field(70, ge=1)
    """Maximum epochs."""
    batch_size: int = Field(64, ge=1)
    """Pairs per step."""
    lr: float = Field(1e-3, gt=0)
    """Initial Adam learning rate."""
    betas: tuple[float, float] = (0.9, 0.99)
    """Adam betas."""
    weight_decay: float = Field(0.0, ge=0)
    """Adam weight decay."""
    lr_step_epochs: int = Field(30, ge=1)
    """StepLR period (epochs)."""
    lr_gamma: float = Field(0.1, gt=0)
    """StepLR factor."""
    patience: int = Field(10, ge=1)
    """Early stopping: epochs without a better validation AP."""
    seed: int = 0
    """Seed of pair sampling, shuffling and random initialisation."""
    num_threads: int | None = None
    """torch CPU threads (None = leave as is)."""
    device: str = "cpu"
    """Torch device."""
    out_dir: str = "results/train_metricnet"
    """Folder for last.pt, best.pt, config.json, history.json."""
    resume: str | None = None
    """A last.pt to continue from (its config must match, except epochs, patience and out_dir)."""


# ----------------------------------------------------------------------------------------------
# Pairs


def pose_pairs(
    T_world_cam: np.ndarray, cfg: MetricNetTrainConfig, rng: np.random.Generator, allowed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Labelled pairs of frames from poses.

    T_world_cam: (N, 4, 4) float64; allowed: (N,) bool, the frames of one split. Returns
    pairs (K, 2) int64 (i > j) and labels (K,) float32 (1 same place, 0 different), balanced by
    ``neg_per_pos`` and capped at ``max_pairs``.
    """
    pos = T_world_cam[:, :3, 3]
    axis = T_world_cam[:, :3, 2]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    cos_angle = np.clip(axis @ axis.T, -1.0, 1.0)
    i, j = np.indices(dist.shape)
    ok = (i - j >= cfg.min_frame_gap) & allowed[:, None] & allowed[None, :]
    same = ok & (dist < cfg.same_max_dist_m) & (cos_angle > math.cos(math.radians(cfg.same_max_angle_deg)))
    diff = ok & (dist > cfg.diff_min_dist_m)
    return _balanced(np.argwhere(same), np.argwhere(diff), cfg, rng)


def _balanced(pos: np.ndarray, neg: np.ndarray, cfg: MetricNetTrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n_pos = min(len(pos), int(cfg.max_pairs / (1 + cfg.neg_per_pos)))
    n_neg = min(len(neg), int(round(n_pos * cfg.neg_per_pos)))
    pos = pos[rng.permutation(len(pos))[:n_pos]]
    neg = neg[rng.permutation(len(neg))[:n_neg]]
    pairs = np.concatenate([pos, neg]).astype(np.int64).reshape(-1, 2)
    labels = np.r_[np.ones(len(pos)), np.zeros(len(neg))].astype(np.float32)
    return pairs, labels


def _crop_aspect(rgb: np.ndarray, aspect: float | None) -> np.ndarray:
    """Centre crop of rgb (H, W, 3) to width / height = aspect (no-op for None)."""
    if aspect is None:
        return rgb
    h, w = rgb.shape[:2]
    if w / h > aspect:
        cw = int(round(h * aspect))
        return rgb[:, (w - cw) // 2 : (w - cw) // 2 + cw]
    ch = int(round(w / aspect))
    return rgb[(h - ch) // 2 : (h - ch) // 2 + ch]


def split_mask(n: int, cfg: MetricNetTrainConfig) -> np.ndarray:
    """(n,) bool, True for validation frames: every ``val_every_k_blocks``-th block of frames."""
    block = np.arange(n) // cfg.val_block_frames
    return block % cfg.val_every_k_blocks == cfg.val_every_k_blocks - 1


def load_source(src: PairSource, cfg: MetricNetTrainConfig, rng: np.random.Generator) -> dict:
    """Images and train/val pairs of one source.

    Returns {"rgbs": list of (H, W, 3) uint8, "train": (pairs (K, 2), labels (K,)), "val": ...}.
    """
    if src.kind == "gt_matrix":
        if src.path is None:
            raise ConfigError("a gt_matrix pair source needs a path")
        rgbs, gt = load_loop_dataset(src.path)
        rgbs, gt = [_crop_aspect(im, src.crop_aspect) for im in rgbs[:: src.stride]], gt[:: src.stride, :: src.stride]
        cand = candidate_mask(len(rgbs), cfg.gt_min_gap)
        val = split_mask(len(rgbs), cfg)
        out = {"rgbs": rgbs}
        for name, allowed in (("train", ~val), ("val", val)):
            ok = cand & allowed[:, None] & allowed[None, :]
            out[name] = _balanced(np.argwhere(ok & gt), np.argwhere(ok & ~gt), cfg, rng)
        return out

    from slam.datasets.base import build_dataset

    ds = build_dataset(src.dataset, src.path, src.sequence, **src.options)
    if ds.gt_poses is None:
        raise DatasetError(f"{ds.description}: no ground-truth poses to build pairs from")
    idx = np.arange(0, len(ds), src.stride)
    rgbs = [_crop_aspect(ds[int(k)].rgb, src.crop_aspect) for k in idx]
    poses = ds.gt_poses[idx]
    val = split_mask(len(idx), cfg)
    return {"rgbs": rgbs, "train": pose_pairs(poses, cfg, rng, ~val), "val": pose_pairs(poses, cfg, rng, val)}


# ----------------------------------------------------------------------------------------------
# Model pieces


def split_trunk(trunk: nn.Sequential, trainable_blocks: int | None) -> int:
    """Index where the trained suffix of the trunk starts (0 = everything trained)."""
    with_params = [k for k, m in enumerate(trunk) if any(True for _ in m.parameters())]
    if trainable_blocks is None or trainable_blocks >= len(with_params):
        return 0
    return with_params[len(with_params) - trainable_blocks]


def _freeze_bn(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


class _PairTrainer:
    """Scores pairs of cached images through the trainable suffix of the trunk."""

    def __init__(self, model: MetricNet, start: int, images: torch.Tensor, device: str | torch.device,
                 dist: DistContext | None = None):
        self.model = model.eval()
        self.start = start
        self.prefix = model.trunk[:start]
        self.suffix = model.trunk[start:]
        self.dist = dist or DistContext()
        for p in self.prefix.parameters():
            p.requires_grad_(False)
        self.device = device
        # Frozen prefix run once: (N, C', h', w') cached; with nothing frozen, normalised images.
        with torch.no_grad():
            x = (images - model.mean.cpu()) / model.std.cpu()
            chunks = [self.prefix.to(device)(x[s : s + 32].to(device)).cpu() for s in range(0, len(x), 32)]
        self.cache = torch.cat(chunks)
        # Training goes through DDP when distributed (its BatchNorm is frozen: no buffers to copy);
        # evaluation through the plain suffix, which every rank runs alike.
        self.train_suffix = self.dist.wrap(self.suffix, sync_buffers=False) if any(
            p.requires_grad for p in self.suffix.parameters()) else self.suffix

    def scores(self, pairs: torch.Tensor, train: bool = False) -> torch.Tensor:
        """pairs: (B, 2) int64 image indices -> (B,) scores with gradients through the suffix
        (``train``: through the DDP-wrapped suffix)."""
        uniq, inv = torch.unique(pairs.flatten(), return_inverse=True)
        F = (self.train_suffix if train else self.suffix)(self.cache[uniq].to(self.device))
        desc = describe_features(F, self.model.variant, self.model.grid)
        inv = inv.view(-1, 2).to(self.device)
        return self.model.score(desc[inv[:, 0]], desc[inv[:, 1]])

    def eval_scores(self, pairs: torch.Tensor, batch: int = 256) -> np.ndarray:
        """pairs: (K, 2) -> (K,) float32 scores, no gradients, eval mode."""
        self.suffix.eval()
        with torch.no_grad():
            out = [self.scores(pairs[s : s + batch]).cpu() for s in range(0, len(pairs), batch)]
        return torch.cat(out).numpy() if out else np.zeros(0, np.float32)


def _validate(trainer: _PairTrainer, pairs: torch.Tensor, labels: np.ndarray) -> tuple[float, float]:
    """(AP, mean BCE) of the validation pairs."""
    s = trainer.eval_scores(pairs)
    return average_precision(s, labels > 0.5), float(bce_loss(torch.from_numpy(s), torch.from_numpy(labels.astype(np.float32))))


def bce_loss(scores: torch.Tensor, labels: torch.Tensor, eps: float = 1e-6, reduction: str = "mean") -> torch.Tensor:
    """Binary cross-entropy of scores (B,) in [0, 1] against labels (B,) in {0, 1}: their mean (or sum)."""
    return nn.functional.binary_cross_entropy(scores.clamp(eps, 1 - eps), labels, reduction=reduction)


def build_training(cfg: MetricNetTrainConfig) -> tuple[MetricNet, torch.optim.Optimizer, torch.optim.lr_scheduler.StepLR]:
    """The network, Adam over its trainable suffix and the StepLR schedule of ``cfg``."""
    torch.manual_seed(cfg.seed)
    variant, grid = parse_variant(cfg.variant, cfg.grid)
    model = MetricNet(cfg.backbone, cfg.layer, grid, variant, cfg.weights)
    start = split_trunk(model.trunk, cfg.trainable_blocks)
    params = [p for p in model.trunk[start:].parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    return model, opt, sched


def _checkpoint(model, opt, sched, epoch, cfg, best_ap, bad_epochs, history) -> dict:
    config = cfg.model_dump()
    config.update(model.config())
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "lr_scheduler": sched.state_dict(),
        "epoch": epoch,
        "config": config,
        "best_val_ap": best_ap,
        "bad_epochs": bad_epochs,
        "history": history,
    }


def train_metricnet(cfg: MetricNetTrainConfig, progress: bool = True) -> Path:
    """Train MetricNet as configured; returns the path of the best checkpoint (``best.pt``).

    progress: show a rich progress bar (epochs and steps) on the console.

    Run by several processes (``nets.distributed.launch`` or torchrun), each rank takes its share
    of every global batch of ``batch_size`` pairs from a DistributedSampler, the BCE is the mean
    over the whole batch (``DistContext.global_mean``) and DDP sums the gradients; every rank
    validates alike (so early stopping stops them together) and rank 0 alone writes.
    """
    dist = context()
    local_batch = dist.local_batch(cfg.batch_size)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    rng = np.random.default_rng(cfg.seed)
    out_dir = Path(cfg.out_dir)
    if dist.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(cfg.model_dump_json(indent=2))
    device = dist.device if dist.enabled else torch.device(cfg.device)

    # Images of every source in one table; pair indices are offset into it.
    rgbs: list[np.ndarray] = []
    splits: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"train": [], "val": []}
    for src in cfg.sources:
        data = load_source(src, cfg, rng)
        for name in splits:
            pairs, labels = data[name]
            splits[name].append((pairs + len(rgbs), labels))
        rgbs += data["rgbs"]
    train_pairs = np.concatenate([p for p, _ in splits["train"]])
    train_labels = np.concatenate([y for _, y in splits["train"]])
    val_pairs = np.concatenate([p for p, _ in splits["val"]])
    val_labels = np.concatenate([y for _, y in splits["val"]])
    if len(train_pairs) == 0 or train_labels.min() == train_labels.max():
        raise DatasetError("training needs positive and negative pairs; loosen same/diff thresholds or add sources")
    has_val = len(val_pairs) > 0 and 0 < val_labels.sum() < len(val_labels)
    if not has_val:
        logger.warning("no validation pairs with both labels: early stopping uses the training AP")
    logger.info("%d images, %d train pairs (%d same), %d val pairs (%d same)", len(rgbs), len(train_pairs), int(train_labels.sum()), len(val_pairs), int(val_labels.sum()))

    model, opt, sched = build_training(cfg)
    model.to(device)
    start_epoch, best_ap, best_loss, history, bad_epochs = 0, -1.0, math.inf, [], 0
    if cfg.resume:
        ckpt = torch.load(cfg.resume, map_location="cpu", weights_only=True)
        mine = {**cfg.model_dump(), **model.config()}
        changed = sorted(k for k, v in ckpt["config"].items() if k not in ("epochs", "resume", "out_dir", "patience") and mine.get(k) != v)
        if changed:
            raise ConfigError(f"{cfg.resume}: resuming with a different config ({', '.join(changed)}); start a new run instead")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["lr_scheduler"])
        start_epoch, best_ap, history = ckpt["epoch"] + 1, ckpt["best_val_ap"], ckpt["history"]
        bad_epochs = ckpt["bad_epochs"]
        best_loss = min((h["val_loss"] for h in history if h["val_ap"] == best_ap), default=math.inf)
        logger.info("resumed from %s at epoch %d (best val AP %.4f)", cfg.resume, start_epoch, best_ap)

    images = images_to_tensor(rgbs, cfg.input_hw)
    trainer = _PairTrainer(model, split_trunk(model.trunk, cfg.trainable_blocks), images, device, dist)
    tp = torch.from_numpy(train_pairs)
    ty = torch.from_numpy(train_labels)
    vp = torch.from_numpy(val_pairs if has_val else train_pairs)
    vy = val_labels if has_val else train_labels

    if start_epoch == 0:
        ap0, loss0 = _validate(trainer, vp, vy)
        history.append({"epoch": -1, "train_loss": float("nan"), "val_ap": ap0, "val_loss": loss0, "lr": cfg.lr, "seconds": 0.0})
        best_ap, best_loss = ap0, loss0
        if dist.is_main:
            torch.save(_checkpoint(model, opt, sched, -1, cfg, best_ap, 0, history), out_dir / "best.pt")
        logger.info("before training: val AP %.4f", ap0)

    sampler = dist.sampler(len(tp), cfg.seed)
    steps = math.ceil(len(sampler) / local_batch)
    bar = _progress(progress and dist.is_main)
    with bar:
        task = bar.add_task("train metricnet", total=(cfg.epochs - start_epoch) * steps)
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            trainer.suffix.train()
            _freeze_bn(trainer.suffix)
            sampler.set_epoch(epoch)
            order = torch.tensor(list(sampler), dtype=torch.int64)
            losses = []
            for s in range(0, len(order), local_batch):
                b = order[s : s + local_batch]
                s_b, y_b = trainer.scores(tp[b], train=True), ty[b].to(device)
                loss = dist.global_mean(bce_loss(s_b, y_b, reduction="sum"), len(b))
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(dist.mean_over_ranks({"loss": loss.item()})["loss"])
                bar.update(task, advance=1, description=f"epoch {epoch + 1}/{cfg.epochs} loss {np.mean(losses):.4f}")
            sched.step()
            ap, val_loss = _validate(trainer, vp, vy)
            history.append(
                {"epoch": epoch, "train_loss": float(np.mean(losses)), "val_ap": ap, "val_loss": val_loss, "lr": opt.param_groups[0]["lr"], "seconds": time.perf_counter() - t0}
            )
            logger.info("epoch %d: loss %.4f, val AP %.4f, val loss %.4f", epoch, history[-1]["train_loss"], ap, val_loss)
            # Better AP wins; an equal AP (it saturates at 1 on easy pairs) is broken by the val loss.
            improved = ap > best_ap or (ap == best_ap and val_loss < best_loss)
            if improved:
                best_ap, best_loss, bad_epochs = ap, val_loss, 0
            else:
                bad_epochs += 1
            if dist.is_main:
                ckpt = _checkpoint(model, opt, sched, epoch, cfg, best_ap, bad_epochs, history)
                torch.save(ckpt, out_dir / "last.pt")
                if improved:
                    torch.save(ckpt, out_dir / "best.pt")
            if bad_epochs >= cfg.patience:
                logger.info("early stop at epoch %d: no better val AP for %d epochs", epoch, cfg.patience)
                break
    if dist.is_main:
        (out_dir / "history.json").write_text(json.dumps(history, indent=2))
    dist.barrier()
    return out_dir / "best.pt"


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), disable=not enabled)
