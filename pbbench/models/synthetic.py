"""Random tensor batches with TransitionView's keys and shapes, for throughput timing and tests.

No signal and no store: the tensors are drawn from a seeded ``torch.Generator``. Tests that
need learnable structure write a synthetic store instead (``tests/pbbench/synthetic_store.py``).
"""

from __future__ import annotations

import torch

from pbdata.schema import CROP_SHAPE


def random_batch(batch_size: int, k: int = 3, seed: int = 0, device: str | torch.device = "cpu",
                 history: bool = True) -> dict[str, torch.Tensor]:
    """A random batch with TransitionView's keys and shapes (timing only, no signal)."""
    g = torch.Generator().manual_seed(seed)
    B, (A_, L_) = batch_size, CROP_SHAPE

    def actions(*lead):
        h = torch.rand(*lead, generator=g) * 6.283 - 3.1416
        xy = 8 + 14 * torch.rand(*lead, 2, generator=g)
        rest = torch.rand(*lead, 4, generator=g) * torch.tensor([2.0, 0.4, 1.5, 40.0]) + torch.tensor([1.5, 0.2, 0.5, 10.0])
        return torch.cat([torch.sin(h)[..., None], torch.cos(h)[..., None], rest, xy], -1), torch.cat([xy, h[..., None]], -1)

    action, tf = actions(B)
    h_action, h_tf = actions(B, k)
    mask = torch.ones(B, k, dtype=torch.bool) if history else torch.zeros(B, k, dtype=torch.bool)
    out = {
        "height_m": 1.5 + 0.1 * torch.randn(B, A_, L_, generator=g),
        "valid": torch.rand(B, A_, L_, generator=g) > 0.05,
        "action": action, "transform": tf,
        "hist_mask": mask,
        "hist_height_m": 1.5 + 0.1 * torch.randn(B, k, A_, L_, generator=g),
        "hist_valid": torch.rand(B, k, A_, L_, generator=g) > 0.05,
        "hist_deformation_m": -0.1 * torch.rand(B, k, A_, L_, generator=g),
        "hist_action": h_action, "hist_transform": h_tf,
        "hist_outcome": torch.rand(B, k, 4, generator=g) * torch.tensor([2.0, 100.0, 0.3, 0.3]),
        "hist_outcome_measured": torch.ones(B, k, 4, dtype=torch.bool),
        "target_delta_m": -0.1 * torch.rand(B, A_, L_, generator=g),
        "target_valid": torch.rand(B, A_, L_, generator=g) > 0.05,
        "target_outcome": torch.rand(B, 4, generator=g) * torch.tensor([2.0, 100.0, 0.3, 0.3]),
        "target_outcome_measured": torch.ones(B, 4, dtype=torch.bool),
        "matched_group": torch.arange(B) // 4,
    }  # fmt: skip
    return {key: v.to(device) for key, v in out.items()}
