"""Data-parallel training on torch.distributed: process group, DDP, DistributedSampler, launcher.

One mechanism whatever starts the processes: every rank reads ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT`` from its environment and joins the default
process group with ``init_method="env://"`` (torch.distributed's documented rendezvous).
``torchrun --nproc-per-node N`` sets them; ``launch(fn, cfg, nproc)`` (``semslam train ... --nproc N``)
sets them for N processes it spawns on this machine (``torch.multiprocessing.start_processes``).
Backend: NCCL when CUDA is available (one GPU per local rank), gloo on CPU.

What a training loop needs from here (``DistContext``):

- the global batch is split evenly: each rank takes ``batch_size / world_size`` of it from a
  ``torch.utils.data.DistributedSampler`` (rank r gets positions r, r + W, ... of each epoch's
  shuffled order, so the union of the ranks' step-k picks is the one process's step-k batch);
- a mean over the global batch (masked pixels, pairs) is ``global_mean(sum_r, count_r)``: the
  rank's sum over the global count, times W because DDP averages the gradients of the ranks;
  ``max`` gives a batch-wide statistic (berHu's c); ``mean_over_ranks`` the figures to log;
- only rank 0 (``is_main``) writes checkpoints, logs and progress.

With one process every helper is the identity and nothing is initialised, so single-process
training runs the same code. BatchNorm layers in training mode use their rank's share of the batch
unless converted to ``torch.nn.SyncBatchNorm``, which torch supports on GPUs only
(``wrap`` converts them under NCCL).
"""

from __future__ import annotations

import logging
import os
import socket
from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.distributed as dist

from slam.errors import ConfigError, SemslamError

log = logging.getLogger(__name__)


@dataclass
class DistContext:
    """This process's place in the process group (world_size 1: not distributed)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs and progress."""
        return self.rank == 0

    def local_batch(self, global_batch: int, what: str = "batch_size") -> int:
        """This rank's share of ``global_batch``; an uneven split is a ``ConfigError``."""
        if global_batch % self.world_size:
            raise ConfigError(f"{what} {global_batch}: not divisible by {self.world_size} processes; "
                              f"expected a multiple of --nproc (the batch is global, split evenly)")
        return global_batch // self.world_size

    def sampler(self, n: int, seed: int, shuffle: bool = True) -> torch.utils.data.DistributedSampler:
        """torch's DistributedSampler over ``n`` items for this rank (num_replicas and rank given
        explicitly, so it also works with one process and no process group)."""
        return torch.utils.data.DistributedSampler(range(n), num_replicas=self.world_size, rank=self.rank,
                                                   shuffle=shuffle, seed=seed, drop_last=False)

    def max(self, t: torch.Tensor) -> torch.Tensor:
        """The maximum of ``t`` (detached) over the ranks."""
        if not self.enabled:
            return t
        t = t.detach().clone()
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return t

    def global_mean(self, local_sum: torch.Tensor, local_count: int | torch.Tensor) -> torch.Tensor:
        """The rank's part of a mean over the whole global batch: ``W * local_sum / global_count``
        (DDP divides the summed gradients by W). One process: ``local_sum / local_count``."""
        count = torch.as_tensor(local_count, dtype=local_sum.dtype, device=local_sum.device)
        if self.enabled:
            count = count.detach().clone()
            dist.all_reduce(count, op=dist.ReduceOp.SUM)
        return local_sum * self.world_size / count.clamp_min(1)

    def mean_over_ranks(self, values: dict[str, float]) -> dict[str, float]:
        """The mean over the ranks of each value (the global figure of ``global_mean`` terms)."""
        if not self.enabled or not values:
            return values
        t = torch.tensor(list(values.values()), dtype=torch.float64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return {k: float(v) / self.world_size for k, v in zip(values, t.tolist())}

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def wrap(self, model: torch.nn.Module, sync_buffers: bool = True) -> torch.nn.Module:
        """``model`` itself with one process; distributed, on this rank's device under DDP (SyncBatchNorm with NCCL).
        sync_buffers: DDP's copy of rank 0's buffers at each forward (False when every rank
        does not run every forward, e.g. a frozen-BatchNorm trunk evaluated apart)."""
        if not self.enabled:
            return model
        model = model.to(self.device)
        if self.backend == "nccl":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids, forward_sync_buffers=sync_buffers)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The plain module inside DDP (what checkpoints store), or ``model`` itself."""
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def context() -> DistContext:
    """This process's ``DistContext``: joins the process group when ``WORLD_SIZE`` > 1 (env://)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", os.environ["RANK"]))
    cuda = torch.cuda.is_available()
    backend = "nccl" if cuda else "gloo"
    device = torch.device("cuda", local) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world,
                                **({"device_id": device} if cuda else {}))
    if rank != 0:  # one voice: the other ranks only warn
        logging.getLogger().setLevel(logging.WARNING)
    return DistContext(rank, world, local, device, backend)


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _entry(local_rank: int, fn: Callable, cfg: Any, nproc: int, port: int, errors) -> None:
    os.environ.update({"RANK": str(local_rank), "LOCAL_RANK": str(local_rank), "WORLD_SIZE": str(nproc),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    try:
        fn(cfg)
    except SemslamError as e:  # the parent reports it as one line
        errors.put(' '.join(str(e).split()))
        raise
    finally:
        shutdown()


def launch(fn: Callable[[Any], Any], cfg: Any, nproc: int = 1) -> Any:
    """``fn(cfg)`` in ``nproc`` processes on this machine (ranks 0..nproc-1), or here when nproc is 1
    or this process already is a rank (started by torchrun). Returns ``fn``'s result in this
    process; with spawned ranks None (rank 0 wrote the outputs). A ``SemslamError`` in a rank is
    raised here as a ``ConfigError`` with its message; any other failure as torch reports it.
    """
    if nproc < 1:
        raise ConfigError(f"--nproc {nproc}: expected 1 or more processes")
    if nproc == 1 or "WORLD_SIZE" in os.environ:
        if nproc > 1:
            log.warning("--nproc %d ignored: this process is already rank %s of %s (torchrun)", nproc,
                        os.environ.get("RANK"), os.environ["WORLD_SIZE"])
        try:
            return fn(cfg)
        finally:
            shutdown()
    import torch.multiprocessing as mp

    if torch.cuda.is_available() and torch.cuda.device_count() < nproc:
        raise ConfigError(f"--nproc {nproc}: only {torch.cuda.device_count()} GPUs; expected one per process")
    ctx = mp.get_context("spawn")
    errors = ctx.SimpleQueue()
    try:
        mp.start_processes(_entry, args=(fn, cfg, nproc, _free_port(), errors), nprocs=nproc, join=True, start_method="spawn")
    except mp.ProcessRaisedException:
        if not errors.empty():
            raise ConfigError(errors.get()) from None
        raise
    return None
