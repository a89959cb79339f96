"""Training in several processes with torch DistributedDataParallel (``torchrun``; docs/training-ddp.md).

A run of ``TrainConfig.ddp_world_size`` W > 1 processes trains the same models as one process,
up to float summation order. Every rank draws the same global batches (the batch orders come
from the config's seed alone) and takes its own part of each (``Shard.part``): whole matched
groups and single records, about 1/W of the rows. A loss term is a sum over the global batch
divided by a count (valid cells, measured channels); each rank divides its partial sum by
the global count over W (``Shard.counts``, one all-reduce of four numbers per update), so the
gradient DDP averages over the ranks is the global batch's gradient, and the clipped AdamW update
that follows is the same on every rank and in a one-process run of the config.

Only rank 0 writes (``is_writer``): checkpoints, caches, tables. ``agree`` hands rank 0's
answer (a cache hit, a key) to every rank so all ranks take the same branch.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from pbbench.errors import ConfigError, RunError
from pbbench.train.losses import loss_counts

__all__ = ["Shard", "agree", "close", "init", "is_writer", "rank", "rank0_first", "split_batch", "world_size"]

TIMEOUT_S = 3600.0
"""How long a collective waits for the other ranks [s]: rank 0 may generate a missing store while
the others wait (a paper-scale panel takes minutes); torch's default is 30 min."""
TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
"""What torchrun sets in each process it starts."""


def world_size() -> int:
    """Processes of the initialised process group (1 without one)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    """This process's rank (0 without a process group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def is_writer() -> bool:
    """Whether this process writes files: rank 0, or the only process."""
    return rank() == 0


def init(device: str = "cpu") -> str:
    """Join the process group torchrun set up (gloo on CPU, NCCL on CUDA); return this rank's device.

    On CUDA each rank takes the GPU of its ``LOCAL_RANK``. A process group made by the caller
    (a test's ``init_process_group``) is used as it is.
    """
    on_cuda = torch.device(device).type == "cuda"
    if dist.is_initialized():
        local = int(os.environ.get("LOCAL_RANK", dist.get_rank()))
    else:
        missing = [k for k in TORCHRUN_ENV if k not in os.environ]
        if missing:
            raise RunError(f"--ddp: {', '.join(missing)} not set; start the processes with torchrun, e.g. "
                           "`torchrun --nproc-per-node 2 -m pbbench.cli run table3 --ddp`")
        local = int(os.environ["LOCAL_RANK"])
        if on_cuda:
            torch.cuda.set_device(local)
        dist.init_process_group("nccl" if on_cuda else "gloo", timeout=datetime.timedelta(seconds=TIMEOUT_S))
    return f"cuda:{local}" if on_cuda else device


def close() -> None:
    """Leave the process group (after the last collective)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def agree(value: Any) -> Any:
    """Rank 0's ``value`` on every rank (any picklable object); ``value`` itself in one process."""
    if world_size() == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


_NESTED = [False]  # inside rank0_first: a nested call runs its function directly


def rank0_first(fn: Callable[[], Any]) -> Any:
    """``fn()`` on rank 0, then on the other ranks (which then find what rank 0 wrote).

    A collective: every rank calls it at the same point, however much each has cached. Calls
    nested inside ``fn`` run directly, since rank 0 may make there what other ranks only open."""
    if world_size() == 1 or _NESTED[0]:
        return fn()
    _NESTED[0] = True
    try:
        if is_writer():
            out = fn()
            dist.barrier()
            return out
        dist.barrier()
        return fn()
    finally:
        _NESTED[0] = False


def split_batch(rows: np.ndarray, groups: np.ndarray, world_size: int, rank: int) -> np.ndarray:
    """Rank ``rank``'s rows of the global batch ``rows`` (B,): a contiguous run of units (a matched
    group's rows, or one unmatched row; ``groups``: (N,) group of every row, -1 none) of about
    B / world_size rows, so that each matched group lies on one rank and the matched loss centres
    it there as one process does. Rows keep their order; every row goes to exactly one rank."""
    rows = np.asarray(rows)
    g = np.asarray(groups)[rows]
    unit = np.where(g >= 0, g, -1 - np.arange(len(rows)))  # unmatched rows: a unit each
    _, first, inverse = np.unique(unit, return_index=True, return_inverse=True)
    order = np.argsort(first)  # units in order of first appearance
    sizes = np.bincount(inverse, minlength=len(first))[order]
    start = np.cumsum(sizes) - sizes  # rows before each unit
    owner = np.empty(len(first), dtype=np.int64)
    owner[order] = np.minimum(start * world_size // max(len(rows), 1), world_size - 1)
    return rows[owner[inverse] == rank]


class _Terms(torch.nn.Module):
    """The module DDP wraps: its forward runs one step's loss function on the model."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, fn: Callable[..., dict[str, torch.Tensor]], *args, **kwargs) -> dict[str, torch.Tensor]:
        terms = fn(self.model, *args, **kwargs)
        if terms["total"].grad_fn is None:
            # No row of this rank reaches a trained parameter (e.g. a history model's part holds
            # only records without history): tie the loss to every parameter with weight 0, so
            # this rank's backward runs and joins the all-reduce with zero gradients. Exact: any
            # row with history on another rank uses every residual parameter (measured for all
            # three history models), so none of them is unused in the one-process step either.
            terms = dict(terms, total=terms["total"] + 0.0 * sum(
                p.reshape(-1)[0] for p in self.model.parameters() if p.requires_grad))
        return terms


class Shard:
    """This rank's part of every global batch, and the collectives of one update, for one model.

    groups: (N,) matched group of every training row (-1: none). model: the model being trained;
    its parameters that need gradients at construction are the ones DDP averages.
    """

    def __init__(self, model: torch.nn.Module, groups: np.ndarray):
        self.world_size, self.rank = world_size(), rank()
        self.groups = np.asarray(groups)
        # Every trained parameter is used in every step (``_Terms.forward`` ties in ranks whose rows
        # reach none), so DDP need not search the graph for unused ones each step; a model with a
        # parameter unused in some step would stop with DDP's "finished reduction" error, not err silently.
        self.module = DistributedDataParallel(_Terms(model))

    @classmethod
    def of(cls, cfg, model: torch.nn.Module, groups: np.ndarray) -> Shard | None:
        """A Shard when ``cfg.ddp_world_size`` > 1 (checked against the process group), else None."""
        if cfg.ddp_world_size == 1:
            return None
        if world_size() != cfg.ddp_world_size:
            raise ConfigError(f"ddp_world_size={cfg.ddp_world_size}, but this process group has {world_size()} "
                              f"process(es); start {cfg.ddp_world_size} with `torchrun --nproc-per-node "
                              f"{cfg.ddp_world_size}` (or set ddp_world_size to the group's size)")
        return cls(model, groups)

    def part(self, rows: np.ndarray) -> np.ndarray:
        """This rank's rows of the global batch ``rows`` (``split_batch``)."""
        return split_batch(rows, self.groups, self.world_size, self.rank)

    def counts(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(4,) loss divisors of this rank's ``batch``: the global batch's counts (``loss_counts``
        summed over the ranks, at least 1) over the world size."""
        c = loss_counts(batch)
        dist.all_reduce(c)
        return c.clamp_min(1) / self.world_size

    def terms(self, fn: Callable[..., dict[str, torch.Tensor]], model: torch.nn.Module,
              batch: Mapping[str, torch.Tensor], cfg, *args) -> dict[str, torch.Tensor]:
        """``fn(model, batch, cfg, *args, counts=...)`` through DDP, which averages the gradients
        of its backward over the ranks."""
        if self.module.module.model is not model:
            raise ValueError("Shard.terms: this Shard wraps another model; make one Shard per model")
        return self.module(fn, batch, cfg, *args, counts=self.counts(batch))

    def mean(self, terms: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """The global batch's loss terms (for the logs): the ranks' terms summed over the world size."""
        names = list(terms)
        t = torch.stack([terms[k].detach().double() for k in names])
        dist.all_reduce(t)
        t = t / self.world_size
        return {k: float(v) for k, v in zip(names, t)}
