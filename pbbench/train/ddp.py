"""Training in several processes with torch DistributedDataParallel (``torchrun``; docs/training-ddp.md).

A run of ``TrainConfig.ddp_world_size`` W > 1 processes trains the same models as one process,
up to float summation order. Each rank owns a static shard of the training records
(``owners``: contiguous blocks of units, a unit being the episodes that matched groups tie
together) and reads only those from the store (``TensorData.from_view(rows=...)``). Every rank
draws the same global batches over all N training rows (the batch orders come from the config's
seed alone) and trains on the members it owns (``TensorData.batch_rows``; possibly none). A loss
term is a sum over the global batch divided by a count (valid cells, measured channels); each
rank divides its partial sum by the global count over W (``Shard.counts``, one all-reduce of four
numbers per update), so the gradient DDP averages over the ranks is the global batch's gradient,
and the clipped AdamW update that follows is the same on every rank and in a one-process run.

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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from torch.nn.parallel import DistributedDataParallel

from pbbench.errors import ConfigError, RunError
from pbbench.train.losses import loss_counts

__all__ = ["Shard", "agree", "check_world_size", "close", "init", "is_writer", "owners", "rank", "rank0_first", "units", "world_size"]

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


def units(episode: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(N,) unit of every training row: rows are tied when they share an episode (a target's history
    lies in its episode) or a matched group (>= 0; the matched loss centres a group over its members
    in the batch). Units are numbered in order of their first row."""
    episode, groups = np.asarray(episode), np.asarray(groups)
    n = len(episode)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    _, first_ep = np.unique(episode, return_inverse=True)
    head = np.full(first_ep.max() + 1, n)
    np.minimum.at(head, first_ep, np.arange(n))  # first row of every episode
    edges = [np.stack([np.arange(n), head[first_ep]])]
    m = np.flatnonzero(groups >= 0)
    if m.size:
        _, g = np.unique(groups[m], return_inverse=True)
        ghead = np.full(g.max() + 1, n)
        np.minimum.at(ghead, g, m)
        edges.append(np.stack([m, ghead[g]]))
    e = np.concatenate(edges, axis=1)
    _, label = connected_components(coo_matrix((np.ones(e.shape[1]), (e[0], e[1])), shape=(n, n)), directed=False)
    _, first = np.unique(label, return_index=True)  # renumber by first row
    order = np.empty(len(first), dtype=np.int64)
    order[np.argsort(first)] = np.arange(len(first))
    return order[label]


def owners(episode: np.ndarray, groups: np.ndarray, world_size: int) -> np.ndarray:
    """(N,) rank that owns every training row: ``units`` in order of their first row, cut into
    ``world_size`` contiguous blocks of about N / world_size rows, each at least one unit.

    Contiguous, not ``row % world_size``: the store keeps records in chunks of 64 (zarr decodes a
    whole chunk to read one record of it), and a training view's rows follow the store's record
    order, so a block makes each rank decode about its own 1/world_size of the chunks, where
    interleaved rows would make every rank decode every chunk."""
    u = units(episode, groups)
    n_units = int(u.max()) + 1 if len(u) else 0
    if n_units < world_size:
        raise ConfigError(f"ddp: {len(u)} training records form {n_units} unit(s) (episodes tied by matched groups), "
                          f"fewer than the {world_size} processes; start at most {n_units} with "
                          f"`torchrun --nproc-per-node {max(n_units, 1)}` or train on more records")
    sizes = np.bincount(u, minlength=n_units)
    middle = np.cumsum(sizes) - sizes / 2  # rows before each unit's middle
    cuts = [0]
    for r in range(1, world_size):  # rank r from the first unit whose middle is past row r * N / W, one unit a rank at least
        cut = int(np.searchsorted(middle, r * len(u) / world_size))
        cuts.append(min(max(cut, cuts[-1] + 1), n_units - (world_size - r)))
    rank_of_unit = np.searchsorted(np.asarray(cuts), np.arange(n_units), side="right") - 1
    return rank_of_unit[u]


def check_world_size(cfg) -> None:
    """Stop unless this process group has ``cfg.ddp_world_size`` processes."""
    if world_size() != cfg.ddp_world_size:
        raise ConfigError(f"ddp_world_size={cfg.ddp_world_size}, but this process group has {world_size()} "
                          f"process(es); start {cfg.ddp_world_size} with `torchrun --nproc-per-node "
                          f"{cfg.ddp_world_size}` (or set ddp_world_size to the group's size)")


class _Terms(torch.nn.Module):
    """The module DDP wraps: its forward runs one step's loss function on the model."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, fn: Callable[..., dict[str, torch.Tensor]], *args, **kwargs) -> dict[str, torch.Tensor]:
        batch = args[0]
        if int(batch["target_valid"].shape[0]) == 0:  # this rank owns no member of the global batch
            z = torch.zeros((), device=batch["target_valid"].device)
            terms = {"total": z, "height": z, "outcome": z, "matched": z}
        else:
            terms = fn(self.model, *args, **kwargs)
        if terms["total"].grad_fn is None:
            # No row of this rank reaches a trained parameter (no row at all, or a history model's
            # part holds only records without history): tie the loss to every parameter with
            # weight 0, so this rank's backward runs and joins the all-reduce with zero gradients.
            # Exact: any row with history on another rank uses every residual parameter (measured
            # for all three history models), so none of them is unused in the one-process step either.
            terms = dict(terms, total=terms["total"] + 0.0 * sum(
                p.reshape(-1)[0] for p in self.model.parameters() if p.requires_grad))
        return terms


class Shard:
    """The collectives of one update under DDP, for one model.

    model: the model being trained; its parameters that need gradients at construction are the
    ones DDP averages. Which rows of a global batch this rank trains on is its data's business
    (``TensorData.batch_rows``).
    """

    def __init__(self, model: torch.nn.Module):
        self.world_size, self.rank = world_size(), rank()
        # Every trained parameter is used in every step (``_Terms.forward`` ties in ranks whose rows
        # reach none), so DDP need not search the graph for unused ones each step; a model with a
        # parameter unused in some step would stop with DDP's "finished reduction" error, not err silently.
        self.module = DistributedDataParallel(_Terms(model))

    @classmethod
    def of(cls, cfg, model: torch.nn.Module) -> Shard | None:
        """A Shard when ``cfg.ddp_world_size`` > 1 (checked against the process group), else None."""
        if cfg.ddp_world_size == 1:
            return None
        check_world_size(cfg)
        return cls(model)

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
