"""nets.distributed: DDP training with 2 gloo processes equals one process at the same global batch
and seed (depth and MetricNet), rank 0 alone writes, resume continues the same curve, and the
checkpoint loads in a SLAM run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nets.distributed import DistContext, launch
from slam.errors import ConfigError

# FCN-8s without dropout (each rank draws its own dropout masks) and without BatchNorm (torch syncs
# BatchNorm statistics only on GPUs): the per-sample computation does not depend on the split.
DEPTH_CFG = dict(net={"arch": "fcn8s_vgg16", "width": 1 / 16, "dropout": 0.0}, predictor={"input_hw": (48, 64)},
                 train=[{"kind": "rgbd", "loader": "synthetic", "options": {"n_frames": 8, "width": 96, "height": 72}}],
                 optimizer="adam", lr=1e-3, batch_size=4, log_every=1, val_every=100, num_threads=1, progress=False)


def _losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "log.jsonl").read_text().splitlines() if "loss" in line]


def test_sampler_shards_are_the_one_process_order():
    one = list(DistContext().sampler(10, seed=3))
    r0 = list(DistContext(rank=0, world_size=2).sampler(10, seed=3))
    r1 = list(DistContext(rank=1, world_size=2).sampler(10, seed=3))
    assert sorted(one) == list(range(10)) and r0 == one[0::2] and r1 == one[1::2]
    with pytest.raises(ConfigError, match="batch_size 5: not divisible by 2 processes"):
        DistContext(world_size=2).local_batch(5)


def test_ddp_depth_two_processes_equal_one_and_resume(tmp_path):
    from nets.train_depth import TrainDepthConfig, train_depth

    one = TrainDepthConfig(**DEPTH_CFG, iterations=6, augment={"enabled": True}, out_dir=str(tmp_path / "one"))
    train_depth(one)
    # Two gloo processes: 3 steps, then a resumed run to 6 from rank 0's checkpoint.
    two = one.model_copy(update={"iterations": 3, "out_dir": str(tmp_path / "two")})
    launch(train_depth, two, nproc=2)
    launch(train_depth, two.model_copy(update={"iterations": 6, "resume": str(tmp_path / "two" / "last.pth")}), nproc=2)
    a, b = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert len(a) == 6 and len(b) == 6  # one log line per step: rank 0 alone writes
    assert np.max(np.abs(np.subtract(a, b))) < 1e-4
    assert a[-1] < a[0]  # it trains
    ckpt = torch.load(tmp_path / "two" / "last.pth", map_location="cpu", weights_only=True)
    assert ckpt["iteration"] == 6 and not any(k.startswith("module.") for k in ckpt["model"])  # the plain module
    ref = torch.load(tmp_path / "one" / "last.pth", map_location="cpu", weights_only=True)
    assert max(float((ckpt["model"][k] - ref["model"][k]).abs().max()) for k in ref["model"]) < 1e-4

    # The DDP checkpoint is a depth network for `semslam run --depth net`.
    from app.config import load_config
    from app.pipeline import Pipeline

    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 100, "width": 96, "height": 72}, "n_frames": 3},
                             "slam": {"depth": {"source": "net", "weights": str(tmp_path / "two" / "last.pth")}},
                             "detector": {"name": "none"}, "output": {"out_dir": str(tmp_path / "results"), "plots": False},
                             "min_tracked_fraction": 0.0})
    summary = Pipeline(cfg).run(progress=False)
    assert summary.status == "finished" and summary.n_frames == 3


def test_ddp_metricnet_two_processes_equal_one(tmp_path):
    from nets.train_metricnet import MetricNetTrainConfig, PairSource, train_metricnet

    src = PairSource(kind="poses", dataset="synthetic", path=None, options={"n_frames": 32, "width": 64, "height": 48})
    base = dict(backbone="mobilenet_v2", layer="features.4", weights="random", trainable_blocks=1, sources=[src],
                same_max_dist_m=0.5, same_max_angle_deg=30, diff_min_dist_m=1.5, val_block_frames=8, val_every_k_blocks=3,
                batch_size=32, max_pairs=128, input_hw=(48, 64), epochs=2, num_threads=1)
    train_metricnet(MetricNetTrainConfig(**base, out_dir=str(tmp_path / "one")), progress=False)
    launch(train_metricnet, MetricNetTrainConfig(**base, out_dir=str(tmp_path / "two")), nproc=2)
    h1 = json.loads((tmp_path / "one" / "history.json").read_text())
    h2 = json.loads((tmp_path / "two" / "history.json").read_text())
    assert [h["epoch"] for h in h2] == [-1, 0, 1]
    for a, b in zip(h1[1:], h2[1:]):
        assert abs(a["train_loss"] - b["train_loss"]) < 1e-4 and abs(a["val_loss"] - b["val_loss"]) < 1e-4
        # AP ranks near-equal scores: float-level differences of the summed gradients may swap a pair.
        assert abs(a["val_ap"] - b["val_ap"]) < 0.01


def test_a_rank_error_is_one_line(tmp_path):
    from nets.train_depth import TrainDepthConfig, train_depth

    cfg = TrainDepthConfig(**{**DEPTH_CFG, "batch_size": 3}, iterations=1, out_dir=str(tmp_path / "x"))
    with pytest.raises(ConfigError, match="batch_size 3: not divisible by 2 processes"):
        launch(train_depth, cfg, nproc=2)
