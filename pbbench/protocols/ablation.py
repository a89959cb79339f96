"""Cumulative information ablation (paper Table 6, App. "Cumulative information ablation").

Each arm is trained by ``pbbench.train.train_arm`` on the training targets' input stacks
(``pbbench.train.ablation_inputs``); scores are the one-step J and MAEs on the validation targets.
"""

from __future__ import annotations

import numpy as np
import torch

from pbbench.models.ablation import ARMS, InfoAblationNet
from pbbench.protocols import metrics
from pbbench.train import TrainConfig, ablation_inputs, configure_torch, outcome_normalisation, train_arm
from pbdata.dataset import TransitionView


@torch.no_grad()
def predict(net: InfoAblationNet, data: dict[str, torch.Tensor], batch_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(dH (N, A, L) [m], outcomes (N, 4)) of ``net`` on ``data`` (``ablation_inputs`` output)."""
    deltas, outs = [], []
    for i in range(0, len(data["maps"]), batch_size):
        d, o = net(data["maps"][i:i + batch_size], data["vector"][i:i + batch_size])
        deltas.append(d)
        outs.append(net.denormalise(o))
    return torch.cat(deltas).cpu().numpy(), torch.cat(outs).cpu().numpy()


@torch.no_grad()
def score(net: InfoAblationNet, data: dict[str, torch.Tensor], batch_size: int = 256) -> dict[str, float]:
    """height_mm, V/F/q/R MAEs and J of ``net`` on ``data`` (``ablation_inputs`` output)."""
    delta, outcome = predict(net, data, batch_size)
    e_h = metrics.height_mae_m(delta, data["target_delta_m"].cpu().numpy(), data["target_valid"].cpu().numpy())
    e_r = metrics.outcome_mae(outcome, data["target_outcome"].cpu().numpy(),
                              data["target_outcome_measured"].cpu().numpy())
    return {"height_mm": 1000 * e_h, "V_m3": float(e_r[0]), "F_kn": float(e_r[1]), "q_m3": float(e_r[2]),
            "R_m3": float(e_r[3]), "J": metrics.joint_error(e_h, e_r)}


def information_ablation(train: TransitionView, val: TransitionView, cfg: TrainConfig,
                         arms=ARMS) -> dict[str, dict[str, float]]:
    """{arm: scores on ``val``} for each arm trained on ``train`` with ``cfg``."""
    configure_torch(cfg)
    tr, va = ablation_inputs(train, cfg.device), ablation_inputs(val, cfg.device)
    norm = outcome_normalisation(train.store, train.records)  # the store's saved training statistics
    return {arm: score(train_arm(arm, tr, cfg, norm), va) for arm in arms}
