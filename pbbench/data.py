"""Torch side of pbdata's numpy TransitionView: batches as tensors on a device."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from pbdata.dataset import TransitionView


def to_torch(batch: dict[str, np.ndarray], device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Convert one numpy batch to tensors (float32, bool and int64 kept as they are)."""
    out = {}
    for k, v in batch.items():
        t = torch.from_numpy(np.ascontiguousarray(v))
        if t.dtype == torch.float64:
            t = t.float()
        out[k] = t.to(device)
    return out


def torch_batches(view: TransitionView, batch_size: int, shuffle: bool = False, seed: int = 0,
                  device: str | torch.device = "cpu") -> Iterator[dict[str, torch.Tensor]]:
    """Iterate ``view`` in batches of tensors."""
    for b in view.batches(batch_size, shuffle=shuffle, seed=seed):
        yield to_torch(b, device)
