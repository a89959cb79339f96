"""Training of the candidate-scoring head on frozen world-model features (paper App. E).

``train_decision_head``: AdamW over the training states (``DecisionConfig`` budget, batch
order and initialisation from ``DecisionConfig.seed``) on ``losses.decision_loss``;
``calibrate``: the two risk scales fitted on calibration states, everything else frozen.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from pbbench.models.decision_head import DecisionConfig, DecisionFeatures, DecisionHead
from pbbench.train.losses import decision_loss
from pbdata.utility import utility  # App. E utility, shared with the generators and protocols


def _rows(feats: DecisionFeatures, idx: torch.Tensor) -> DecisionFeatures:
    return DecisionFeatures(*(None if t is None else t[idx] for t in feats))


def train_decision_head(feats: DecisionFeatures, candidate_outcome: torch.Tensor,
                        config: DecisionConfig | None = None,
                        measured: torch.Tensor | None = None) -> tuple[DecisionHead, list[dict[str, float]]]:
    """Train a head on frozen features of B states (candidate outcomes (B, C, 4) give the labels)."""
    cfg = config or DecisionConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        head = DecisionHead(feats.local.shape[-1], feats.history.shape[-1], cfg).to(feats.local.device)
    util = utility(candidate_outcome, feats.action)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    history = []
    B = feats.local.shape[0]
    for _ in range(cfg.epochs):
        rows = []
        order = rng.permutation(B)
        for i in range(0, B, cfg.batch_size):
            idx = torch.as_tensor(order[i : i + cfg.batch_size], device=feats.local.device)
            terms = decision_loss(head, _rows(feats, idx), util[idx], candidate_outcome[idx],
                                  None if measured is None else measured[idx])
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(head.parameters(), cfg.grad_clip)
            opt.step()
            rows.append({k: float(v.detach()) for k, v in terms.items()})
        history.append({k: float(np.mean([r[k] for r in rows])) for k in rows[0]})
    head.eval()
    return head, history


def calibrate(head: DecisionHead, feats: DecisionFeatures, candidate_outcome: torch.Tensor) -> DecisionHead:
    """Fit the two risk scales on calibration states (best-candidate cross-entropy), all else frozen."""
    util = utility(candidate_outcome, feats.action)
    best = util.argmax(1)
    opt = torch.optim.Adam([head.risk_scale], lr=0.05)
    for p in head.parameters():
        p.requires_grad_(p is head.risk_scale)
    for _ in range(head.config.calibration_steps):
        loss = F.cross_entropy(head(feats).score / head.config.temperature, best)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    for p in head.parameters():
        p.requires_grad_(True)
    return head.eval()
