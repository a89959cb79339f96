"""Training of the cumulative information-ablation arms (paper Table 6, App. "Cumulative
information ablation").

Six arms of one super-network (``pbbench.models.ablation``) with the same maximum input
capacity, initialisation, batch order and budget (35 epochs, AdamW 8e-4, batch 64, weight
decay 1e-4, clip 5, loss L_dH + L_r, final epoch kept); an arm differs only in which
deployment-available inputs are enabled.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models.ablation import InfoAblationNet, inputs
from pbbench.models.pilebelief import PileBelief
from pbbench.train.config import TrainConfig, derive_seed
from pbbench.train.data import TensorData, record_batches
from pbbench.train.losses import loss_terms
from pbbench.train.stages import adamw
from pbdata.dataset import TransitionView

ABLATION_TARGET_KEYS = ("target_delta_m", "target_valid", "target_outcome", "target_outcome_measured")
"""Target tensors kept beside the input stacks."""


def ablation_inputs(view: TransitionView, device: str = "cpu", batch_size: int = 256) -> dict[str, torch.Tensor]:
    """Input stacks ("maps", "vector") and targets of every target in ``view``, computed once and
    shared by all arms; the completed-history inputs are a fresh PileBelief's sparse read."""
    reader = PileBelief().to(device)
    reader.set_read_mode("sparse")
    parts: dict[str, list] = {k: [] for k in ("maps", "vector", *ABLATION_TARGET_KEYS)}
    for b in view.batches(batch_size):
        t = to_torch(b, device)
        maps, vec = inputs(t, reader)
        parts["maps"].append(maps)
        parts["vector"].append(vec)
        for k in ABLATION_TARGET_KEYS:
            parts[k].append(t[k])
    return {k: torch.cat(v) for k, v in parts.items()}


def train_arm(arm: str, data: dict[str, torch.Tensor], cfg: TrainConfig,
              normalisation: tuple[torch.Tensor, torch.Tensor] | None = None) -> InfoAblationNet:
    """Train one arm on ``data`` (``ablation_inputs`` output) with ``cfg``'s seed,
    local_epochs x epoch_scale, local_lr, batch_size, weight_decay and grad_clip; outcome
    ``normalisation`` (mean, std) defaults to the statistics of ``data``'s targets."""
    torch.manual_seed(derive_seed(cfg.seed, "ablation", "init"))  # the same initial weights for every arm
    net = InfoAblationNet(arm).to(cfg.device)
    net.set_outcome_normalisation(*(normalisation or TensorData(data).outcome_stats()))  # training-split statistics
    opt = adamw(net.parameters(), cfg.local_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, "ablation", "batches"))  # the same batch order too
    no_match = dataclasses.replace(cfg, matched_weight=0.0)  # random record batches: no matched groups
    net.train()
    for _ in range(cfg.epochs("local")):
        for b in record_batches(len(data["maps"]), cfg.batch_size, rng):
            idx = torch.as_tensor(b, device=cfg.device)
            batch = {k: v[idx] for k, v in data.items()}
            delta, outcome_norm = net(batch["maps"], batch["vector"])
            loss = loss_terms(delta, outcome_norm, batch, net, no_match)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
    return net.eval()
