"""Losses of the world models (paper Sec. 4.4, App. A.3) and of the decision head (App. E).

World models: ``L = L_dH + L_r + w_matched L_matched``. L_dH is the valid-pixel L1 of terrain
change / ``height_loss_scale_m`` (0.08 m); L_r the smooth-L1 of normalised outcomes over
measured channels; L_matched the same two terms on predictions and targets centred within
each matched group (identical current crop and action) present in the batch.

Decision head (``decision_loss``): utility MSE + best-candidate cross-entropy (softmax over the
candidates at ``temperature``) + auxiliary [V, F, R] smooth-L1 + the hinge asking the correct
history's cross-entropy to beat a wrong history's by ``paired_margin``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from pbbench.features import DELTA_SCALE_M
from pbbench.models import LocalPrior
from pbbench.models.decision_head import AUX_SCALES, DecisionFeatures, DecisionHead
from pbbench.train.config import TrainConfig


def height_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
              scale_m: float = DELTA_SCALE_M, count: torch.Tensor | None = None) -> torch.Tensor:
    """L1 of terrain change (B, ...) over valid cells, divided by ``scale_m`` [m].

    count: the divisor in place of this batch's valid-cell count (a DDP rank's share of the
    global batch's count, ``pbbench.train.ddp``)."""
    v = valid.to(pred.dtype)
    n = v.sum().clamp_min(1) if count is None else count.to(pred.dtype)
    return ((pred - target).abs() * v).sum() / n / scale_m


def outcome_l1(pred: torch.Tensor, target: torch.Tensor, measured: torch.Tensor, beta: float,
               count: torch.Tensor | None = None) -> torch.Tensor:
    """Smooth-L1 (transition ``beta``) of normalised outcomes (B, 4) over measured channels;
    count: the divisor in place of the measured-channel count (as in ``height_l1``)."""
    m = measured.to(pred.dtype)
    n = m.sum().clamp_min(1) if count is None else count.to(pred.dtype)
    return (F.smooth_l1_loss(pred, target, reduction="none", beta=beta) * m).sum() / n


def _in_group(matched_group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, B) same-group matrix and (B,) rows of a matched group with two or more members in the batch."""
    g = matched_group
    same = (g[:, None] == g[None, :]) & (g[:, None] >= 0)  # (B, B)
    return same, same.sum(1) >= 2


def loss_counts(batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """(4,) float64 divisors of ``loss_terms`` on ``batch``: valid target cells, measured outcome
    channels, and the same two over rows of matched groups present in the batch. Summed over DDP
    ranks whose batches hold whole groups, they are the global batch's divisors."""
    valid, measured = batch["target_valid"].bool(), batch["target_outcome_measured"].bool()
    _, in_group = _in_group(batch["matched_group"])
    parts = (valid, measured, valid & in_group[:, None, None], measured & in_group[:, None])
    return torch.stack([p.sum() for p in parts]).double()


def matched_loss(delta_m: torch.Tensor, outcome_norm: torch.Tensor, target_delta_m: torch.Tensor,
                 target_norm: torch.Tensor, valid: torch.Tensor, measured: torch.Tensor,
                 matched_group: torch.Tensor, beta: float = 1.0,
                 counts: torch.Tensor | None = None) -> torch.Tensor:
    """Height and outcome losses of predictions and targets centred within matched groups.

    Groups are rows sharing ``matched_group`` >= 0 with at least two members in the batch;
    centring is per pixel over members valid there (per channel over measured members).
    counts: (2,) divisors in place of the in-group valid-cell and measured-channel counts.
    """
    same, in_group = _in_group(matched_group)
    if not bool(in_group.any()):
        return delta_m.new_zeros(())
    S = (same & in_group[:, None] & in_group[None, :]).to(delta_m.dtype)  # (B, B) membership

    def centre(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # x, w: (B, D)
        mean = (S @ (x * w)) / (S @ w).clamp_min(1)
        return x - mean

    B = delta_m.shape[0]
    v = (valid & in_group[:, None, None]).reshape(B, -1).to(delta_m.dtype)
    m = (measured & in_group[:, None]).to(delta_m.dtype)
    c = (None, None) if counts is None else (counts[0], counts[1])
    dh = height_l1(centre(delta_m.reshape(B, -1), v), centre(target_delta_m.reshape(B, -1), v), v > 0, count=c[0])
    dr = outcome_l1(centre(outcome_norm, m), centre(target_norm, m), m > 0, beta, count=c[1])
    return dh + dr


def loss_terms(delta_m: torch.Tensor, outcome_norm: torch.Tensor, batch: Mapping[str, torch.Tensor],
               prior: LocalPrior, cfg: TrainConfig, counts: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """{'total', 'height', 'outcome', 'matched'} for predictions delta_m (B, A, L), outcome_norm (B, 4).

    counts: (4,) divisors in place of ``loss_counts(batch)`` (DDP: the global batch's counts over
    the world size, so that the ranks' averaged gradient is the global batch's gradient)."""
    target = prior.normalise(batch["target_outcome"])
    valid, measured = batch["target_valid"].bool(), batch["target_outcome_measured"].bool()
    c = (None,) * 4 if counts is None else tuple(counts)
    h = height_l1(delta_m, batch["target_delta_m"], valid, cfg.height_loss_scale_m, count=c[0])
    r = outcome_l1(outcome_norm, target, measured, cfg.smooth_l1_beta, count=c[1])
    m = matched_loss(delta_m, outcome_norm, batch["target_delta_m"], target, valid, measured,
                     batch["matched_group"], cfg.smooth_l1_beta,
                     None if counts is None else counts[2:]) if cfg.matched_weight > 0 else h.new_zeros(())
    return {"total": h + r + cfg.matched_weight * m, "height": h, "outcome": r, "matched": m}


def decision_loss(head: DecisionHead, feats: DecisionFeatures, util: torch.Tensor, outcome: torch.Tensor,
                  measured: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """{'total', 'utility', 'classification', 'aux', 'paired'} for utilities (B, C) and outcomes (B, C, 4)."""
    cfg = head.config
    out = head(feats)
    best = util.argmax(1)
    ce = F.cross_entropy(out.score / cfg.temperature, best, reduction="none")  # (B,)
    target = torch.stack([outcome[..., 0], outcome[..., 1], outcome[..., 3]], -1) / out.aux.new_tensor(AUX_SCALES)
    m = (measured[..., [0, 1, 3]] if measured is not None else torch.ones_like(target, dtype=torch.bool)).float()
    aux = (F.smooth_l1_loss(out.aux, target, reduction="none") * m).sum() / m.sum().clamp_min(1)
    paired = ce.new_zeros(())
    if feats.wrong_history is not None:
        wrong = head(feats, feats.wrong_history)
        ce_wrong = F.cross_entropy(wrong.score / cfg.temperature, best, reduction="none")
        paired = F.relu(cfg.paired_margin + ce - ce_wrong).mean()
    terms = {"utility": F.mse_loss(out.score, util), "classification": ce.mean(), "aux": aux, "paired": paired}
    terms["total"] = (terms["utility"] + cfg.classification_weight * terms["classification"]
                      + cfg.aux_weight * aux + cfg.paired_weight * paired)
    return terms
