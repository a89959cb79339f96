"""Training data as tensors and the batch orders of the stages (paper App. A.3)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.features import JOINT_SCALES
from pbdata.dataset import TransitionView


class TensorData:
    """A TransitionView held as tensors: every batch key as an (N, ...) tensor on a device."""

    def __init__(self, tensors: Mapping[str, torch.Tensor]):
        self.tensors = dict(tensors)
        self.n = int(next(iter(self.tensors.values())).shape[0])

    @classmethod
    def from_view(cls, view: TransitionView, device: str | torch.device = "cpu", chunk: int = 256) -> TensorData:
        parts = [to_torch(view.batch(np.arange(i, min(i + chunk, len(view)))), device) for i in range(0, len(view), chunk)]
        return cls({k: torch.cat([p[k] for p in parts]) for k in parts[0]})

    def __len__(self) -> int:
        return self.n

    def rows(self, idx: np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(idx, device=self.tensors["height_m"].device)
        return {k: v[idx] for k, v in self.tensors.items()}

    def outcome_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (4,) of measured target outcomes (training-split normalisation)."""
        y, m = self.tensors["target_outcome"].double(), self.tensors["target_outcome_measured"].double()
        n = m.sum(0).clamp_min(1)
        mean = (y * m).sum(0) / n
        std = (((y - mean) ** 2 * m).sum(0) / n).sqrt()
        std = torch.where((std > 0) & (m.sum(0) > 1), std, torch.tensor(JOINT_SCALES, dtype=std.dtype, device=std.device))
        return mean.float().cpu(), std.float().cpu()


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
