"""Cumulative information ablation (paper Table 6, App. "Cumulative information ablation").

Six arms of one super-network (``pbbench.models.ablation``) with the same maximum input
capacity, initialisation, batch order and budget (35 epochs, AdamW 8e-4, batch 64, weight
decay 1e-4, clip 5, loss L_dH + L_r, final epoch kept); an arm differs only in which
deployment-available inputs are enabled. Scores are the one-step J and MAEs on the
validation targets.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models.ablation import ARMS, InfoAblationNet, inputs
from pbbench.protocols import metrics
from pbdata.dataset import TransitionView


def stack(view: TransitionView, device: str = "cpu", batch_size: int = 256) -> dict[str, torch.Tensor]:
    """Input stacks and targets of every target in ``view`` (computed once, shared by all arms)."""
    from pbbench.models.pilebelief import PileBelief

    reader = PileBelief().to(device)
    reader.set_read_mode("sparse")
    parts: dict[str, list] = {k: [] for k in ("maps", "vector", "target_delta_m", "target_valid", "target_outcome",
                                              "target_outcome_measured")}
    for b in view.batches(batch_size):
        t = to_torch(b, device)
        maps, vec = inputs(t, reader)
        parts["maps"].append(maps)
        parts["vector"].append(vec)
        for k in ("target_delta_m", "target_valid", "target_outcome", "target_outcome_measured"):
            parts[k].append(t[k])
    return {k: torch.cat(v) for k, v in parts.items()}


def train_arm(arm: str, data: dict[str, torch.Tensor], cfg) -> InfoAblationNet:
    """Train one arm on ``data`` (``stack`` output) with ``cfg`` (a ``pbbench.train.TrainConfig``:
    seed, local_epochs x epoch_scale, local_lr, batch_size, weight_decay, grad_clip)."""
    from pbbench.train import TensorData, adamw, derive_seed, loss_terms, record_batches

    torch.manual_seed(derive_seed(cfg.seed, "ablation", "init"))  # the same initial weights for every arm
    net = InfoAblationNet(arm).to(cfg.device)
    net.set_outcome_normalisation(*TensorData(data).outcome_stats())  # training-split statistics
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


@torch.no_grad()
def score(net: InfoAblationNet, data: dict[str, torch.Tensor], batch_size: int = 256) -> dict[str, float]:
    """height_mm, V/F/q/R MAEs and J of ``net`` on ``data``."""
    deltas, outs = [], []
    for i in range(0, len(data["maps"]), batch_size):
        d, o = net(data["maps"][i:i + batch_size], data["vector"][i:i + batch_size])
        deltas.append(d)
        outs.append(net.denormalise(o))
    delta, outcome = torch.cat(deltas).cpu().numpy(), torch.cat(outs).cpu().numpy()
    e_h = metrics.height_mae_m(delta, data["target_delta_m"].cpu().numpy(), data["target_valid"].cpu().numpy())
    e_r = metrics.outcome_mae(outcome, data["target_outcome"].cpu().numpy(),
                              data["target_outcome_measured"].cpu().numpy())
    return {"height_mm": 1000 * e_h, "V_m3": float(e_r[0]), "F_kn": float(e_r[1]), "q_m3": float(e_r[2]),
            "R_m3": float(e_r[3]), "J": metrics.joint_error(e_h, e_r)}


def information_ablation(train: TransitionView, val: TransitionView, cfg, arms=ARMS) -> dict[str, dict[str, float]]:
    """{arm: scores on ``val``} for each arm trained on ``train`` with ``cfg``."""
    from pbbench.train import configure_torch

    configure_torch(cfg)
    tr, va = stack(train, cfg.device), stack(val, cfg.device)
    return {arm: score(train_arm(arm, tr, cfg), va) for arm in arms}
