"""Fine-tuning a Faster R-CNN on a Pascal VOC-format dataset (``semslam train detector``).

The data: ``<root>/Annotations/*.xml`` (VOC XML: object name, bndbox, difficult, optional pose),
``<root>/JPEGImages/<filename>``, and optionally ``<root>/ImageSets/Main/{train,val}.txt``
(image ids); without split files every 5th image is validation.

The schedule is seed 004's transfer learning, in two stages: (1) freeze the shared convolutional
layers (backbone + FPN) and the detection head, train the RPN; (2) freeze the backbone and the
RPN, train the detection head. ``schedule="full"`` trains everything in one stage instead. Adam,
learning rate ``lr * gamma ** (step / decay_steps)`` (the seed's ``b * gamma^(n / s)``; 2e-3 was
its best initial rate), horizontal flips, and optional offline hard-example mining: after each
head epoch the training images are scored and the next epoch samples each image with weight
``1 + its false positives`` (detections above 0.5 matching no ground truth).

Every ``val_interval`` epochs the model is evaluated (VOC AP@0.5 per class, ``format_eval``);
the best checkpoint (by mAP) and the last one are kept as dicts {model, optimizer, lr_scheduler,
epoch, stage, config, class_names, arch, best_map}; ``resume`` continues from a last checkpoint.
"""

from __future__ import annotations

import logging
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from nets.detector_frcnn import build_frcnn_model, find_weights
from nets.voc_eval import GroundTruth, evaluate_detections, format_eval, mean_ap, read_voc_xml
from slam.detection import Detections
from slam.errors import DetectorError
from slam.labels import canonical_name

log = logging.getLogger(__name__)


class TrainDetectorConfig(BaseModel):
    """Fine-tuning settings."""

    model_config = ConfigDict(extra="forbid")

    data_dir: str
    """VOC-format dataset root (Annotations/, JPEGImages/, optional ImageSets/Main/)."""
    arch: Literal["fasterrcnn_resnet50_fpn_v2", "fasterrcnn_mobilenet_v3_large_fpn", "fasterrcnn_mobilenet_v3_large_320_fpn"] = "fasterrcnn_mobilenet_v3_large_320_fpn"
    """Network."""
    weights: str | None = None
    """Initial checkpoint (torchvision COCO file, or one of ours); None looks in the torch hub cache."""
    random_init: bool = False
    """Start from random weights instead (tests and experiments only)."""
    classes: list[str] | None = None
    """Classes to learn (any spelling); None = every class named in the annotations."""
    out_dir: str = "results/train_detector"
    """Where checkpoints go (best.pth, last.pth)."""
    schedule: Literal["two_stage", "full"] = "two_stage"
    """Seed 004's two stages (RPN, then head) or everything at once."""
    epochs_rpn: int = Field(2, ge=0)
    """Epochs of stage 1 (RPN); with ``full`` the total is epochs_rpn + epochs_head."""
    epochs_head: int = Field(2, ge=0)
    """Epochs of stage 2 (detection head)."""
    batch_size: int = Field(2, ge=1)
    lr: float = Field(2e-3, gt=0)
    """Initial learning rate b."""
    lr_gamma: float = Field(0.1, gt=0, le=1)
    """Decay factor gamma of lr = b * gamma^(step / decay_steps)."""
    lr_decay_steps: int = Field(10000, ge=1)
    """Steps s over which the rate falls by gamma."""
    hflip: bool = True
    """Random horizontal flips."""
    hard_negative_mining: bool = False
    """Offline hard-example mining between head epochs (see the module docstring)."""
    val_interval: int = Field(1, ge=1)
    """Validate every this many epochs (and after the last)."""
    min_size: int | None = None
    """Shorter image side for the network (None = the architecture's default)."""
    max_steps: int | None = Field(None, ge=1)
    """Stop after this many optimiser steps in total (smoke tests)."""
    resume: str | None = None
    """A last.pth to continue from."""
    num_threads: int | None = None
    """torch CPU threads (None = torch's default)."""
    seed: int = 0


@dataclass
class VocSample:
    image_path: Path
    gt: GroundTruth


def read_voc_dataset(root: str | Path, split: str) -> list[VocSample]:
    """Samples of a split (``train`` / ``val``) of a VOC-format folder."""
    root = Path(root)
    ann = root / "Annotations"
    if not ann.is_dir():
        raise DetectorError(f"{root}: not a VOC dataset (no Annotations/)")
    xmls = sorted(ann.glob("*.xml"))
    split_file = root / "ImageSets" / "Main" / f"{split}.txt"
    if split_file.is_file():
        ids = {s.strip() for s in split_file.read_text().split() if s.strip()}
        xmls = [x for x in xmls if x.stem in ids]
    else:
        xmls = [x for i, x in enumerate(xmls) if (i % 5 == 4) == (split == "val")]
    out = []
    for x in xmls:
        gt = read_voc_xml(x)
        img = root / "JPEGImages" / (gt.filename or f"{x.stem}.jpg")
        if not img.is_file():
            raise DetectorError(f"{x}: image {img} not found")
        out.append(VocSample(img, gt))
    return out


def _load_rgb(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path))
    if img is None:
        raise DetectorError(f"{path}: unreadable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _to_target(sample: VocSample, classes: list[str], flip: bool) -> tuple[torch.Tensor, dict]:
    """(image (3, H, W) float in [0, 1], {"boxes": (K, 4), "labels": (K,)}) with labels 1..C."""
    rgb = _load_rgb(sample.image_path)
    h, w = rgb.shape[:2]
    index = {c: i + 1 for i, c in enumerate(classes)}
    keep = [i for i, n in enumerate(sample.gt.names) if n in index and not (sample.gt.difficult is not None and sample.gt.difficult[i])]
    boxes = sample.gt.boxes_xyxy[keep].astype(np.float32).reshape(-1, 4)
    labels = np.array([index[sample.gt.names[i]] for i in keep], np.int64)
    if flip:
        rgb = rgb[:, ::-1]
        boxes = np.stack([w - boxes[:, 2], boxes[:, 1], w - boxes[:, 0], boxes[:, 3]], axis=1)
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
    return x, {"boxes": torch.from_numpy(boxes), "labels": torch.from_numpy(labels)}


def build_model(cfg: TrainDetectorConfig, classes: list[str]) -> torch.nn.Module:
    """The network with its initial weights and a box predictor for ``classes`` (+ background)."""
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor

    kw = {} if cfg.min_size is None else {"min_size": cfg.min_size, "max_size": max(cfg.min_size, int(cfg.min_size * 1333 / 800))}
    if cfg.random_init:
        return build_frcnn_model(cfg.arch, len(classes) + 1, **kw)
    path = find_weights(cfg.arch, cfg.weights)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    state = ckpt["model"] if isinstance(ckpt, dict) and "model" in ckpt else ckpt
    n_init = state["roi_heads.box_predictor.cls_score.weight"].shape[0]
    model = build_frcnn_model(cfg.arch, n_init, frozen_bn=True, **kw)
    model.load_state_dict(state)
    if n_init != len(classes) + 1:
        in_f = model.roi_heads.box_predictor.cls_score.in_features
        model.roi_heads.box_predictor = FastRCNNPredictor(in_f, len(classes) + 1)
    return model


def _set_stage(model: torch.nn.Module, stage: str) -> list[torch.nn.Parameter]:
    """Freeze everything but the stage's part; returns the trainable parameters."""
    parts = {"rpn": [model.rpn], "head": [model.roi_heads], "full": [model]}[stage]
    for p in model.parameters():
        p.requires_grad_(False)
    params = []
    for m in parts:
        for p in m.parameters():
            p.requires_grad_(True)
            params.append(p)
    return params


def _stage_loss(losses: dict, stage: str) -> torch.Tensor:
    keys = {"rpn": ("loss_objectness", "loss_rpn_box_reg"), "head": ("loss_classifier", "loss_box_reg")}.get(stage, tuple(losses))
    return sum(losses[k] for k in keys)


@dataclass
class TrainResult:
    """What a training run produced."""

    losses: list[float] = field(default_factory=list)
    """Stage loss per optimiser step."""
    stages: list[str] = field(default_factory=list)
    """Stage of each step."""
    evals: list[dict] = field(default_factory=list)
    """Per validation: epoch, stage, aps, map."""
    best_map: float = -1.0
    best_path: Path | None = None
    last_path: Path | None = None
    class_names: list[str] = field(default_factory=list)

    def eval_report(self) -> str:
        """The last validation in seed 003's format."""
        return format_eval(self.evals[-1]["aps"]) if self.evals else "mAP: n/a (no validation ran)"


def predict(model: torch.nn.Module, samples: list[VocSample], classes: list[str]) -> list[Detections]:
    """Detections (class names = ``classes``) of ``model`` on each sample's image."""
    model.eval()
    out = []
    with torch.no_grad():
        for s in samples:
            x = torch.from_numpy(np.ascontiguousarray(_load_rgb(s.image_path))).permute(2, 0, 1).float() / 255.0
            r = model([x])[0]
            out.append(Detections(r["boxes"].numpy(), r["labels"].numpy() - 1, r["scores"].numpy(), classes))
    return out


def _false_positives(dets: list[Detections], samples: list[VocSample], score: float = 0.5) -> np.ndarray:
    from slam.detection import box_iou

    fps = np.zeros(len(samples))
    for i, (d, s) in enumerate(zip(dets, samples)):
        sel = d.scores >= score
        if not sel.any():
            continue
        iou = box_iou(d.boxes_xyxy[sel], s.gt.boxes_xyxy) if len(s.gt.boxes_xyxy) else np.zeros((int(sel.sum()), 0))
        fps[i] = float((iou.max(axis=1, initial=0.0) < 0.5).sum())
    return fps


def train_detector(cfg: TrainDetectorConfig) -> TrainResult:
    """Fine-tune ``cfg.arch`` on ``cfg.data_dir``; returns losses, validations and checkpoint paths."""
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    train, val = read_voc_dataset(cfg.data_dir, "train"), read_voc_dataset(cfg.data_dir, "val")
    if not train:
        raise DetectorError(f"{cfg.data_dir}: no training images")
    if cfg.classes:
        classes = [canonical_name(c) for c in cfg.classes]
    else:
        classes = sorted({n for s in train + val for n in s.gt.names})
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = build_model(cfg, classes)
    stages = [("rpn", cfg.epochs_rpn), ("head", cfg.epochs_head)] if cfg.schedule == "two_stage" else [("full", cfg.epochs_rpn + cfg.epochs_head)]
    plan = [(st, e) for st, n in stages for e in range(n)]
    res = TrainResult(class_names=classes)

    start, state = 0, None
    if cfg.resume:
        state = torch.load(cfg.resume, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        start = int(state["epoch"]) + 1
        res.best_map = float(state.get("best_map", -1.0))
    weights = np.ones(len(train))
    step = 0
    opt = sched = None
    current = None
    for k in range(start, len(plan)):
        stage, _ = plan[k]
        if stage != current:
            params = _set_stage(model, stage)
            opt = torch.optim.Adam(params, lr=cfg.lr)
            sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda n: cfg.lr_gamma ** (n / cfg.lr_decay_steps))
            if state is not None and state.get("stage") == stage:
                opt.load_state_dict(state["optimizer"])
                sched.load_state_dict(state["lr_scheduler"])
            current = stage
        model.train()
        for m in model.modules():  # frozen parts keep their normalisation statistics
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and not m.weight.requires_grad:
                m.eval()
        order = np.random.choice(len(train), len(train), replace=True, p=weights / weights.sum()) if cfg.hard_negative_mining else np.random.permutation(len(train))
        for b0 in range(0, len(order), cfg.batch_size):
            batch = [_to_target(train[i], classes, cfg.hflip and random.random() < 0.5) for i in order[b0:b0 + cfg.batch_size]]
            losses = model([x for x, _ in batch], [t for _, t in batch])
            loss = _stage_loss(losses, stage)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            res.losses.append(float(loss.detach()))
            res.stages.append(stage)
            step += 1
            if cfg.max_steps and step >= cfg.max_steps:
                break
        log.info("epoch %d (%s): mean loss %.4f", k, stage, float(np.mean(res.losses[-max(1, len(order) // cfg.batch_size):])))
        if cfg.hard_negative_mining and stage in ("head", "full"):
            weights = 1.0 + _false_positives(predict(model, train, classes), train)
        last = k == len(plan) - 1 or (cfg.max_steps and step >= cfg.max_steps)
        if val and ((k + 1) % cfg.val_interval == 0 or last):
            aps = evaluate_detections(predict(model, val, classes), [s.gt for s in val], classes)
            m = mean_ap(aps)
            res.evals.append({"epoch": k, "stage": stage, "aps": aps, "map": m})
            log.info("epoch %d validation:\n%s", k, format_eval(aps))
            if m > res.best_map:
                res.best_map = m
                res.best_path = out / "best.pth"
                torch.save(_checkpoint(model, opt, sched, k, stage, cfg, classes, m), res.best_path)
        res.last_path = out / "last.pth"
        torch.save(_checkpoint(model, opt, sched, k, stage, cfg, classes, res.best_map), res.last_path)
        if cfg.max_steps and step >= cfg.max_steps:
            break
    return res


def _checkpoint(model, opt, sched, epoch, stage, cfg, classes, best_map) -> dict:
    return {"model": model.state_dict(), "optimizer": opt.state_dict(), "lr_scheduler": sched.state_dict(),
            "epoch": epoch, "stage": stage, "config": cfg.model_dump(), "class_names": classes, "arch": cfg.arch,
            "best_map": best_map}
