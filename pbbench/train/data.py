"""Training data as tensors and the batch orders of the stages (paper App. A.3)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.features import JOINT_SCALES
from pbdata import ops
from pbdata.dataset import TransitionView
from pbdata.store import Store


def _scales(mean: torch.Tensor, std: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, std) as float32 (4,), a channel with no spread or fewer than two values scaled by J's c."""
    std = torch.where((std > 0) & (count > 1), std, torch.tensor(JOINT_SCALES, dtype=std.dtype, device=std.device))
    return mean.float().cpu(), std.float().cpu()


def outcome_normalisation(store: Store, records: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (4,) of the measured outcomes of target ``records`` (valid ones), read from the
    store's saved statistics (``pbdata stats``; computed in one pass and saved when absent)."""
    s = ops.stats(store, records=records)["fields"]["outcome"]
    none0 = lambda v: [0.0 if x is None else x for x in v]  # noqa: E731  (a channel never measured)
    return _scales(torch.tensor(none0(s["mean"]), dtype=torch.float64), torch.tensor(none0(s["std"]), dtype=torch.float64),
                   torch.tensor(s["count"], dtype=torch.float64))


class TensorData:
    """A TransitionView held as tensors: every batch key as an (n, ...) tensor on a device.

    Under DDP a rank holds only its shard: ``rows`` (n,) are the positions of the held rows among
    the ``n_total`` rows of the whole training set, which every rank batches alike (``groups``:
    (n_total,) matched group of every row, from the store's index, not its records);
    ``batch_rows`` maps a global batch to the held rows in it. Without a shard, rows = 0..n-1.
    """

    def __init__(self, tensors: Mapping[str, torch.Tensor], source: TransitionView | None = None,
                 rows: np.ndarray | None = None, groups: np.ndarray | None = None,
                 stats: tuple[torch.Tensor, torch.Tensor] | None = None):
        self.tensors = dict(tensors)
        self.n = int(next(iter(self.tensors.values())).shape[0])
        self.source = source  # the view the tensors came from: its store holds their statistics
        self.rows_held = None if rows is None else np.asarray(rows, dtype=np.int64)
        self._groups = None if groups is None else np.asarray(groups)
        self._stats = stats  # outcome statistics of the whole training set, for a shard without a source
        self._local = None
        if self.rows_held is not None:
            self._local = np.full(len(self.groups), -1, dtype=np.int64)  # (n_total,) held row of each, -1 none
            self._local[self.rows_held] = np.arange(len(self.rows_held))

    @classmethod
    def from_view(cls, view: TransitionView, device: str | torch.device = "cpu", chunk: int = 256,
                  rows: np.ndarray | None = None) -> TensorData:
        """The view's rows as tensors; ``rows``: only these positions of the view (a DDP rank's shard,
        increasing), the only records read from the store besides its index."""
        if rows is None:
            parts = [to_torch(view.batch(np.arange(i, min(i + chunk, len(view)))), device) for i in range(0, len(view), chunk)]
            return cls({k: torch.cat([p[k] for p in parts]) for k in parts[0]}, source=view)
        rows = np.asarray(rows, dtype=np.int64)
        parts = [to_torch(view.batch(rows[i : i + chunk]), device) for i in range(0, len(rows), chunk)]
        groups = view.index["matched_group"].to_numpy()[view.records]
        return cls({k: torch.cat([p[k] for p in parts]) for k in parts[0]}, source=view, rows=rows, groups=groups)

    def __len__(self) -> int:
        return self.n

    @property
    def groups(self) -> np.ndarray:
        """(n_total,) matched group of every row of the training set (-1: none)."""
        if self._groups is None:
            self._groups = self.tensors["matched_group"].cpu().numpy()
        return self._groups

    @property
    def n_total(self) -> int:
        """Rows of the whole training set (``len(self)`` unless this is one rank's shard)."""
        return self.n if self.rows_held is None else len(self.groups)

    def batch_rows(self, batch: np.ndarray) -> np.ndarray:
        """The held rows (n,) of global batch ``batch`` (positions among n_total), in its order;
        ``batch`` itself without a shard."""
        if self._local is None:
            return batch
        local = self._local[np.asarray(batch)]
        return local[local >= 0]

    def shard(self, rows: np.ndarray) -> TensorData:
        """The held part ``rows`` (increasing positions) of this whole training set: a DDP rank's
        shard of data already in memory (the outcome statistics stay the whole set's)."""
        if self.rows_held is not None:
            raise ValueError("TensorData.shard: this is already a shard")
        idx = torch.as_tensor(np.asarray(rows, dtype=np.int64), device=self.tensors["height_m"].device)
        return TensorData({k: v[idx] for k, v in self.tensors.items()}, source=self.source, rows=rows,
                          groups=self.groups, stats=None if self.source is not None else self.outcome_stats())

    def rows(self, idx: np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(idx, device=self.tensors["height_m"].device)
        return {k: v[idx] for k, v in self.tensors.items()}

    def outcome_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (4,) of measured target outcomes (training-split normalisation): the store's
        saved statistics of these targets when the tensors came from a view, else from the tensors
        (of the whole training set, for a shard)."""
        if self.source is not None:
            return outcome_normalisation(self.source.store, self.source.records)
        if self._stats is not None:
            return self._stats
        y, m = self.tensors["target_outcome"].double(), self.tensors["target_outcome_measured"].double()
        n = m.sum(0).clamp_min(1)
        mean = (y * m).sum(0) / n
        return _scales(mean, (((y - mean) ** 2 * m).sum(0) / n).sqrt(), m.sum(0))


def group_batches(matched_group: np.ndarray, groups_per_update: int, rng: np.random.Generator,
                  batch_size: int = 64) -> list[np.ndarray]:
    """Shuffled row batches of ``groups_per_update`` whole matched groups each (App. A.3).

    Unmatched rows (group -1) are spread evenly over those batches, so an epoch still visits
    every row once; without any matched group, batches of ``batch_size`` rows.
    """
    g = np.asarray(matched_group)
    single = np.flatnonzero(g < 0)
    keys = np.unique(g[g >= 0])
    if len(keys) == 0:
        return record_batches(len(g), batch_size, rng)
    members = {k: np.flatnonzero(g == k) for k in keys}
    order = rng.permutation(keys)
    n = -(-len(keys) // groups_per_update)
    extra = np.array_split(rng.permutation(single), n)
    return [np.concatenate([*(members[k] for k in order[i * groups_per_update : (i + 1) * groups_per_update]), extra[i]])
            for i in range(n)]


def record_batches(n: int, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Shuffled row batches of ``batch_size``."""
    order = rng.permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]
