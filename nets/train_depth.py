"""Training of the depth networks (``semslam train depth``): ``train_depth(cfg) -> Path``.

One loop for every kind of supervision: dense RGB-D, stereo pseudo ground truth and sparse
triangulated depth all become a masked target map at the network input size, trained with the
seed's berHu (plus optional scale-invariant, smoothness, confidence and photometric terms, see
``LossConfig``). Posed sequences can add the photometric reprojection loss between neighbours
with their known poses. The seed's optimiser is SGD with momentum 0.9 and a step decay
(lr / 10 every ``lr_step_iterations``); Adam is an option.

CPU budget: with a MobileNetV2 whose first ``frozen_encoder_blocks`` are fixed, the frozen
prefix is computed once per image and flip (``cache_frozen_features``) and each step runs only the
rest; on a shared 2-core CPU this made a batch-8 step at 416x128 about 0.65 s instead of tens of
seconds. One torch thread is much faster than two when other processes load the CPU.

Outputs in ``out_dir``: ``last.pth`` (every validation and at the end), ``best.pth`` (lowest
validation rel), ``log.jsonl`` (one line per logged step and per validation), ``config.yaml``.
``resume`` continues a run from its checkpoint (model, optimiser, scheduler, iteration).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from nets.depth import (DepthNetConfig, PredictorConfig, build_depth_net, model_from_checkpoint, pack_checkpoint, read_checkpoint,
                        save_checkpoint)
from nets.depth_data import AugmentConfig, DepthSample, DepthSourceConfig, TrainItem, load_source, make_item
from nets.depth_losses import berhu, berhu_threshold, confidence_terms, photometric_loss, scale_invariant_loss, smoothness_loss
from nets.depth_metrics import DepthMetricAccumulator
from nets.distributed import DistContext, context
from slam.errors import ConfigError

log = logging.getLogger(__name__)


class LossConfig(BaseModel):
    """Weights of the loss terms (0 switches a term off)."""

    model_config = ConfigDict(extra="forbid")

    berhu: float = Field(1.0, ge=0)
    """Reverse Huber on depth in metres (the seed's loss)."""
    scale_invariant: float = Field(0.0, ge=0)
    """Eigen's scale-invariant log loss."""
    scale_invariant_lambda: float = Field(0.5, ge=0, le=1)
    """Its lambda (0: plain log MSE, 1: fully scale invariant)."""
    smoothness: float = Field(0.0, ge=0)
    """Edge-aware smoothness of normalised inverse depth."""
    photometric: float = Field(0.0, ge=0)
    """Photometric reprojection between neighbours of posed sources (needs ``kind: posed``)."""
    confidence: float = Field(1.0, ge=0)
    """Laplace likelihood that trains the confidence head (when the net has one)."""


class TrainDepthConfig(BaseModel):
    """Everything ``semslam train depth`` uses."""

    model_config = ConfigDict(extra="forbid")

    net: DepthNetConfig = DepthNetConfig()
    """Architecture (stored in the checkpoint)."""
    predictor: PredictorConfig = PredictorConfig()
    """Network input size and inference threads (stored in the checkpoint)."""
    train: list[DepthSourceConfig] = Field(default_factory=lambda: [DepthSourceConfig(options={"n_frames": 60, "width": 320, "height": 240})])
    """Training sources (all samples pooled)."""
    val: list[DepthSourceConfig] = Field(default_factory=list)
    """Validation sources (never trained on); empty: no validation."""
    augment: AugmentConfig = AugmentConfig()
    """The seed's augmentations."""
    loss: LossConfig = LossConfig()
    """Loss terms."""
    optimizer: Literal["sgd", "adam"] = "sgd"
    """sgd: the seed's SGD with momentum; adam: Adam (faster for short fine-tuning)."""
    lr: float = Field(1e-4, gt=0)
    """Initial learning rate (the seed: 1e-4)."""
    momentum: float = Field(0.9, ge=0, lt=1)
    """SGD momentum (the seed: 0.9)."""
    weight_decay: float = Field(1e-4, ge=0)
    """L2 weight decay."""
    lr_step_iterations: int = Field(10_000, ge=1)
    """Divide the learning rate by 1 / lr_gamma every this many iterations (the seed: 10k)."""
    lr_gamma: float = Field(0.1, gt=0, le=1)
    """Step-decay factor (the seed: 0.1)."""
    batch_size: int = Field(4, ge=1)
    """Images per step (the seed: 4); with several processes the global batch, split evenly between them."""
    iterations: int = Field(100_000, ge=1)
    """Optimiser steps (the seed: 100k)."""
    time_limit_min: float | None = Field(None, gt=0)
    """Stop (and save) after this much wall time, whatever ``iterations`` says."""
    val_every: int = Field(500, ge=1)
    """Validate and write last.pth every this many iterations."""
    log_every: int = Field(20, ge=1)
    """Write a log.jsonl line every this many iterations."""
    cache_frozen_features: bool = True
    """mobilenet_v2 with frozen_encoder_blocks > 0: compute the frozen encoder prefix once per image
    and flip (then the only augmentation is the horizontal flip; the rest of ``augment`` is ignored).
    Makes CPU training many times faster."""
    init_weights: str | None = None
    """Start from this depth checkpoint's model weights (fine-tuning); optimiser state is not taken."""
    resume: str | None = None
    """Continue this run's checkpoint (model, optimiser, scheduler, iteration)."""
    out_dir: str = "weights/depth"
    """Where checkpoints and logs go (weights/ is not versioned)."""
    pack_to: str | None = None
    """After training, write best.pth (last.pth without validation) here as a float16 model-only
    checkpoint (``nets.depth.pack_checkpoint``): how the shipped weights/depth_mobilenet_kitti.pth is made."""
    seed: int = 0
    """Seed of the initial weights, the sampling order (DistributedSampler) and augmentation."""
    num_threads: int = Field(2, ge=1)
    """torch CPU threads for training."""
    progress: bool = True
    """Show a rich progress bar."""


def _to_batch(items: list[TrainItem]) -> dict[str, torch.Tensor]:
    from nets.depth import IMAGENET_MEAN, IMAGENET_STD

    img = np.stack([(it.image - IMAGENET_MEAN) / IMAGENET_STD for it in items]).transpose(0, 3, 1, 2)
    batch = {
        "image": torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32)),
        "plain": torch.from_numpy(np.ascontiguousarray(np.stack([it.plain for it in items]).transpose(0, 3, 1, 2))),
        "depth": torch.from_numpy(np.stack([it.depth_m for it in items])[:, None]),
        "K": torch.from_numpy(np.stack([it.K for it in items])).float(),
    }
    return batch


def compute_loss(model: torch.nn.Module, items: list[TrainItem], loss_cfg: LossConfig,
                 frozen: dict[str, torch.Tensor] | None = None, dist: DistContext | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Forward one batch and sum the weighted loss terms. Returns (loss, {term: value}).

    frozen: the batched ``frozen_features`` of these items (cached), instead of running the prefix.
    dist: with several processes, ``items`` is this rank's share of the global batch; berHu's c is
    the maximum over the whole batch and the berHu and confidence means run over every rank's
    valid pixels (``DistContext.global_mean``), so the step equals one process's on the whole batch.
    The returned values are then the global batch's figures.
    """
    dist = dist or DistContext()
    device = next(model.parameters()).device
    b = {k: v.to(device) for k, v in _to_batch(items).items()}
    out = model(b["image"]) if frozen is None else model(frozen={k: v.to(device) for k, v in frozen.items()})
    pred, gt = out["depth_m"], b["depth"]
    mask = gt > 0
    terms: dict[str, torch.Tensor] = {}
    if loss_cfg.berhu:
        x = (pred - gt)[mask]
        c = dist.max(berhu_threshold(x) if x.numel() else torch.zeros((), device=device))
        terms["berhu"] = loss_cfg.berhu * dist.global_mean(berhu(x, c.clamp_min(1e-12)).sum(), x.numel())
    if loss_cfg.scale_invariant:
        terms["scale_invariant"] = loss_cfg.scale_invariant * scale_invariant_loss(pred, gt, mask, loss_cfg.scale_invariant_lambda)
    if loss_cfg.smoothness:
        terms["smoothness"] = loss_cfg.smoothness * smoothness_loss(pred, b["plain"])
    if loss_cfg.confidence and "log_sigma" in out:
        terms["confidence"] = loss_cfg.confidence * dist.global_mean(confidence_terms(pred, gt, out["log_sigma"], mask).sum(), int(mask.sum()))
    if loss_cfg.photometric:
        # Only items with neighbour images take part; all of a batch share the neighbour count.
        idx = [i for i, it in enumerate(items) if it.sources]
        n_src = min((len(items[i].sources) for i in idx), default=0)
        if idx and n_src:
            srcs = [torch.from_numpy(np.stack([items[i].sources[s][0] for i in idx]).transpose(0, 3, 1, 2).copy()) for s in range(n_src)]
            Ts = [torch.from_numpy(np.stack([items[i].sources[s][1] for i in idx])).float() for s in range(n_src)]
            terms["photometric"] = loss_cfg.photometric * photometric_loss(b["plain"][idx], srcs, pred[idx], b["K"][idx], Ts)
    if not terms:
        raise ConfigError("every loss weight is 0: nothing to train")
    loss = sum(terms.values())
    return loss, dist.mean_over_ranks({k: float(v.detach()) for k, v in terms.items()})


def validate(model: torch.nn.Module, samples: list[DepthSample], input_hw: tuple[int, int], aug: AugmentConfig) -> dict:
    """Metrics of ``model`` on ``samples`` at the network input size (no augmentation)."""
    acc = DepthMetricAccumulator()
    plain = aug.model_copy(update={"enabled": False})
    rng = np.random.default_rng(0)
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    with torch.inference_mode():
        for s in samples:
            it = make_item(s, input_hw, plain, rng)
            pred = model(_to_batch([it])["image"].to(device))["depth_m"][0, 0].cpu().numpy()
            acc.add(pred, it.depth_m)
    model.train(was_training)
    return acc.summary()


def _load_samples(sources: list[DepthSourceConfig], with_neighbours: bool, cache_dir: Path | None = None) -> list[DepthSample]:
    out: list[DepthSample] = []
    for src in sources:
        out += load_source(src, with_neighbours, cache_dir)
    return out


def build_optimizer(model: torch.nn.Module, cfg: TrainDepthConfig):
    """The optimiser and the step-decay scheduler of ``cfg``."""
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step_iterations, gamma=cfg.lr_gamma)
    return opt, sched


class _Bar:
    """A rich progress bar, or nothing."""

    def __init__(self, on: bool, total: int, done: int):
        self.p = None
        if on:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.p = Progress(TextColumn("train depth"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                              TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
            self.task = self.p.add_task("train", total=total, completed=done, info="")
            self.p.start()

    def step(self, info: str) -> None:
        if self.p is not None:
            self.p.update(self.task, advance=1, info=info)

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()


def train_depth(cfg: TrainDepthConfig) -> Path:
    """Train a depth network as ``cfg`` says; returns the path of the final checkpoint (last.pth).

    Run by several processes (``nets.distributed.launch`` or torchrun), each is one rank of a DDP
    run: every rank draws its share of each global batch from a DistributedSampler, the losses are
    reduced over the whole batch (``compute_loss``), and rank 0 alone validates and writes the
    checkpoints and logs. The sample order of a step depends only on the seed and the iteration,
    so a resumed run continues where its checkpoint stopped, with any number of processes.
    """
    import yaml

    dist = context()
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    local_batch = dist.local_batch(cfg.batch_size)
    out = Path(cfg.out_dir)
    if dist.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))

    start_it, best = 0, math.inf
    if cfg.resume:
        ckpt = read_checkpoint(cfg.resume)
        model, _, _ = model_from_checkpoint(ckpt, cfg.resume)
        model = model.to(dist.device)
        opt, sched = build_optimizer(model, cfg)
        if ckpt.get("optimizer"):
            opt.load_state_dict(ckpt["optimizer"])
        if ckpt.get("lr_scheduler"):
            sched.load_state_dict(ckpt["lr_scheduler"])
        start_it = int(ckpt.get("iteration", 0))
        best = float((ckpt.get("metrics") or {}).get("best_rel", math.inf))
        log.info("resuming %s at iteration %d", cfg.resume, start_it)
    else:
        # Fine-tuning replaces every weight, so the ImageNet encoder is only fetched for a fresh start.
        model = build_depth_net(cfg.net, pretrained=cfg.init_weights is None)
        if cfg.init_weights:
            model.load_state_dict(model_from_checkpoint(read_checkpoint(cfg.init_weights), cfg.init_weights)[0].state_dict())
        model = model.to(dist.device)
        opt, sched = build_optimizer(model, cfg)

    # Rank 0 first, so that the others read the sparse-depth cache it writes instead of racing it.
    with_nb = cfg.loss.photometric > 0
    if not dist.is_main:
        dist.barrier()
    train_samples = _load_samples(cfg.train, with_nb, out)
    val_samples = _load_samples(cfg.val, False, out) if cfg.val and dist.is_main else []
    if dist.is_main:
        dist.barrier()
    if not train_samples:
        raise ConfigError("no training samples")
    log.info("training %s on %d samples (%d validation), input %s, %d process(es)", cfg.net.arch, len(train_samples),
             len(val_samples), cfg.predictor.input_hw, dist.world_size)

    cached = None
    if cfg.cache_frozen_features and getattr(model, "n_frozen", 0) > 0:
        cached = _cache_frozen(model, train_samples, cfg, with_nb)
        log.info("cached frozen encoder features of %d items (sample x flip)", len(cached[0]))
    n_items = len(cached[0]) if cached is not None else len(train_samples)
    sampler = dist.sampler(n_items, cfg.seed)
    ddp = dist.wrap(model)

    logf = (out / "log.jsonl").open("a") if dist.is_main else None
    t0 = time.perf_counter()
    ddp.train()
    bar = _Bar(cfg.progress and dist.is_main, cfg.iterations, start_it)
    it, saved_it = start_it, -1
    picks_of = _rank_stream(sampler, start_it * local_batch)

    def checkpoint(it: int, metrics: dict | None) -> Path:
        epoch = it * cfg.batch_size // max(n_items, 1)
        return save_checkpoint(out / "last.pth", model, cfg.net, cfg.predictor, opt, sched, epoch, it,
                               cfg.model_dump(mode="json"), metrics)

    try:
        while it < cfg.iterations:
            if cfg.time_limit_min and _agreed(dist, time.perf_counter() - t0 > 60.0 * cfg.time_limit_min):
                log.info("time limit of %.1f min reached at iteration %d", cfg.time_limit_min, it)
                break
            picks = [next(picks_of) for _ in range(local_batch)]
            if cached is None:
                # Each item's augmentation is seeded by its place in the epoch, whichever rank draws it.
                items = [make_item(train_samples[i], cfg.predictor.input_hw, cfg.augment,
                                   np.random.default_rng([cfg.seed, epoch, pos]), with_nb) for epoch, pos, i in picks]
                loss, terms = compute_loss(ddp, items, cfg.loss, dist=dist)
            else:
                items = [cached[0][i] for _, _, i in picks]
                frozen = {k: torch.cat([cached[1][i][k] for _, _, i in picks]) for k in cached[1][0]}
                loss, terms = compute_loss(ddp, items, cfg.loss, frozen, dist=dist)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            it += 1
            total = sum(terms.values())
            bar.step(f"loss {total:.3f}")
            if logf is not None and it % cfg.log_every == 0:
                logf.write(json.dumps({"iteration": it, "loss": total, **terms, "lr": opt.param_groups[0]["lr"],
                                       "elapsed_s": round(time.perf_counter() - t0, 1)}) + "\n")
                logf.flush()
            if it % cfg.val_every == 0:
                if dist.is_main:
                    best = _validate_and_save(model, val_samples, cfg, it, best, checkpoint, logf, t0)["best_rel"]
                saved_it = it
    finally:
        bar.close()
        if saved_it != it and dist.is_main:
            _validate_and_save(model, val_samples, cfg, it, best, checkpoint, logf, t0)
        if logf is not None:
            logf.close()
    dist.barrier()
    if cfg.pack_to and dist.is_main:
        best_path = out / "best.pth"
        src = best_path if best_path.is_file() else out / "last.pth"
        log.info("packed %s as float16 into %s", src, pack_checkpoint(src, cfg.pack_to))
    return out / "last.pth"


def _rank_stream(sampler, skip: int):
    """This rank's endless sample stream: (epoch, position in the epoch's order, index), epoch after
    epoch of ``sampler`` (a DistributedSampler: rank r holds positions r, r + W, ...), the first
    ``skip`` left out (a resumed run continues the stream)."""
    n = len(sampler)
    epoch, offset = divmod(skip, n)
    while True:
        sampler.set_epoch(epoch)
        for j, i in enumerate(sampler):
            if j >= offset:
                yield epoch, sampler.rank + j * sampler.num_replicas, int(i)
        epoch, offset = epoch + 1, 0


def _agreed(dist: DistContext, flag: bool) -> bool:
    """``flag`` of rank 0 on every rank (a wall-time limit must stop all ranks at the same step)."""
    if not dist.enabled:
        return flag
    import torch.distributed as tdist

    t = torch.tensor([float(flag)], device=dist.device)
    tdist.broadcast(t, src=0)
    return bool(t.item())


def _cache_frozen(model, samples: list[DepthSample], cfg: TrainDepthConfig, with_nb: bool):
    """Items (plain resize, with and without flip) and their frozen-prefix features, computed once."""
    model.train()  # frozen encoder BatchNorm in eval mode, as in training
    plain = cfg.augment.model_copy(update={"enabled": False})
    flips = (False, True) if cfg.augment.enabled and cfg.augment.hflip_prob > 0 else (False,)
    rng = np.random.default_rng(cfg.seed)
    items, feats = [], []
    for s in samples:
        for f in flips:
            it = make_item(s, cfg.predictor.input_hw, plain, rng, with_nb, flip=f)
            items.append(it)
            feats.append(model.frozen_features(_to_batch([it])["image"].to(next(model.parameters()).device)))
    return items, feats


def _validate_and_save(model, val_samples, cfg: TrainDepthConfig, it: int, best: float, checkpoint, logf, t0: float) -> dict:
    metrics: dict = {"best_rel": best}
    if val_samples:
        summary = validate(model, val_samples, cfg.predictor.input_hw, cfg.augment)
        metrics.update(summary)
        logf.write(json.dumps({"iteration": it, "val": summary, "elapsed_s": round(time.perf_counter() - t0, 1)}) + "\n")
        logf.flush()
        rel = summary["raw"]["rel"]
        if np.isfinite(rel) and rel < best:
            metrics["best_rel"] = rel
            checkpoint(it, metrics)
            (Path(cfg.out_dir) / "last.pth").replace(Path(cfg.out_dir) / "best.pth")
        log.info("iteration %d: val rel %.3f rms %.2f delta1 %.3f (median-scaled rel %.3f)", it, rel,
                 summary["raw"]["rms"], summary["raw"]["delta1"], summary["median_scaled"]["rel"])
    checkpoint(it, metrics)
    return metrics
