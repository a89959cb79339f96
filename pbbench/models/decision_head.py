"""Candidate-action scoring head over frozen world-model features (paper Sec. 4.5, App. E).

Shape letters: B decision states, C = 7 candidates per state, F local (52) or history (36)
feature width.

Every candidate of a state reads the same pre-action belief (``Belief.repeat_interleave``);
the world model is frozen and gives, per candidate, local features (prior pooled features
and outcome) and history features (correction-branch features and outcome residual; zero
for Local). The head scores

    S = S_L(local, context) + g (d - p_risk)
    d = w . (P_h history  *  P_c context)          signed elementwise interaction
    p_risk = softplus(a_F) F_hat / 100 kN + softplus(a_R) R_hat / 1 m3   calibrated penalty
    g = sigmoid(v . P_h history)

where context is the candidate's action features and their deviation from the state's
candidate mean, and [V_hat, F_hat, R_hat] come from an auxiliary outcome head. Training
(``pbbench.train.train_decision_head``, loss ``pbbench.train.losses.decision_loss``)
combines utility regression, best-candidate classification (softmax over candidates),
auxiliary outcome regression and a paired loss asking the correct history to classify
better than a wrong one (another state's history); ``pbbench.train.calibrate`` fits the two
penalty scales on calibration states. One head per world model, same architecture and budget.

Utility (Eq. 6, ``pbdata.utility.utility``): U = V / 1 m3 - 0.22 F / 100 kN - 0.18 R / 1 m3 - 0.055 travel / 1 m
- 0.04 speed / 1 m/s; regret = U(oracle best) - U(selected) over the candidates.

Decision records carry ``candidate_action`` (C, 8) and ``candidate_outcome`` (C, 4); the
functions here take them as tensors (B, C, 8) and (B, C, 4) beside a TransitionView-style
batch of the decision states.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from pbbench.config import Config
from pbbench.errors import ConfigError
from pbbench.features import action_features
from pbbench.models import Belief, Obs, WorldModel, obs_from_batch

AUX_SCALES = (1.5, 100.0, 0.5)
"""Scales of the auxiliary outcome targets [V m3, F kN, R m3] (joint-score scales)."""


@dataclasses.dataclass(frozen=True)
class DecisionConfig(Config):
    """Decision head and its training budget (identical for every world model)."""

    width: int = 32
    """Width of the learned projections of local, history and context features."""
    hidden: int = 64
    """Hidden width of the local-score and auxiliary-outcome MLPs."""
    epochs: int = 60
    """Training epochs over the decision states."""
    lr: float = 1e-3
    """AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    grad_clip: float = 5.0
    """Gradient-norm clip."""
    batch_size: int = 16
    """Decision states per update."""
    temperature: float = 0.05
    """Softmax temperature of best-candidate classification [utility units]."""
    classification_weight: float = 1.0
    """Weight of the best-candidate cross-entropy."""
    aux_weight: float = 0.5
    """Weight of the auxiliary [V, F, R] regression."""
    paired_weight: float = 0.5
    """Weight of the correct-vs-wrong-history hinge."""
    paired_margin: float = 0.05
    """Margin by which the correct history's cross-entropy must beat the wrong one's."""
    calibration_steps: int = 200
    """Adam steps fitting the two risk scales on calibration states."""
    seed: int = 0
    """Seed of the head's initialisation and batch order."""

    def __post_init__(self) -> None:
        for name in ("width", "hidden", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "grad_clip", "temperature"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")


class DecisionFeatures(NamedTuple):
    """Frozen inputs of the head for B states x C candidates."""

    local: torch.Tensor
    """(B, C, F) local features per candidate."""
    history: torch.Tensor
    """(B, C, F) history features per candidate (zero for Local or empty history)."""
    action: torch.Tensor
    """(B, C, 8) candidate actions."""
    wrong_history: torch.Tensor | None = None
    """(B, C, F) history features under another state's history (paired loss)."""


def candidate_features(model: WorldModel, obs: Obs, belief: Belief, candidate_action: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Frozen (local, history) features (B, C, F) of C candidates (B, C, 8) reading one belief.

    Every candidate of a state reads the same pre-action ``belief``; nothing is written.
    """
    B, C = candidate_action.shape[:2]
    rep = Obs(*(t.repeat_interleave(C, 0) for t in obs))
    loc, hist = model.decision_features(rep, candidate_action.reshape(B * C, -1), belief.repeat_interleave(C))
    return loc.reshape(B, C, -1), hist.reshape(B, C, -1)


def features_from_batch(model: WorldModel, batch: Mapping[str, torch.Tensor], candidate_action: torch.Tensor,
                        wrong: bool = True) -> DecisionFeatures:
    """DecisionFeatures of decision states in ``batch`` (TransitionView keys) and their candidates.

    ``wrong`` adds features under a wrong history: each state reads the next state's belief.
    """
    obs = obs_from_batch(batch)
    belief = model.belief_from_batch(batch)
    loc, hist = candidate_features(model, obs, belief, candidate_action)
    wrong_hist = None
    if wrong:
        roll = torch.roll(torch.arange(belief.batch_size, device=candidate_action.device), 1)
        wrong_hist = candidate_features(model, obs, belief.select(roll), candidate_action)[1]
    return DecisionFeatures(loc, hist, candidate_action, wrong_hist)


class DecisionOutput(NamedTuple):
    score: torch.Tensor
    """(B, C) predicted score [utility units]."""
    local_score: torch.Tensor
    """(B, C) S_L."""
    residual: torch.Tensor
    """(B, C) d (history interaction) before gating."""
    risk: torch.Tensor
    """(B, C) p_risk >= 0."""
    gate: torch.Tensor
    """(B, C) g in (0, 1)."""
    aux: torch.Tensor
    """(B, C, 3) predicted [V / 1.5 m3, F / 100 kN, R / 0.5 m3]."""


class DecisionHead(nn.Module):
    """Score = local score + gated (history residual - calibrated force/failure penalty)."""

    def __init__(self, local_dim: int = 52, history_dim: int = 36, config: DecisionConfig | None = None):
        super().__init__()
        self.config = cfg = config or DecisionConfig()
        w, h = cfg.width, cfg.hidden
        self.local_proj = nn.Linear(local_dim, w)
        self.history_proj = nn.Linear(history_dim, w)
        self.context_proj = nn.Linear(12, w)
        self.local_score = nn.Sequential(nn.Linear(2 * w, h), nn.SiLU(), nn.Linear(h, 1))
        self.interaction = nn.Linear(w, 1)
        self.gate = nn.Linear(w, 1)
        self.aux = nn.Sequential(nn.Linear(3 * w, h), nn.SiLU(), nn.Linear(h, 3))
        self.risk_scale = nn.Parameter(torch.zeros(2))  # softplus -> weights of F/100 and R/1 (calibrated)

    @staticmethod
    def context(action: torch.Tensor) -> torch.Tensor:
        """(B, C, 12) candidate action features and their deviation from the state's candidate mean."""
        a = action_features(action)
        return torch.cat([a, a - a.mean(1, keepdim=True)], -1)

    def forward(self, feats: DecisionFeatures, history: torch.Tensor | None = None) -> DecisionOutput:
        """Scores (B, C); ``history`` replaces ``feats.history`` (e.g. the wrong history)."""
        hist = feats.history if history is None else history
        l = F.silu(self.local_proj(feats.local))  # noqa: E741  (B, C, w)
        h = F.silu(self.history_proj(hist))
        c = F.silu(self.context_proj(self.context(feats.action)))
        s_local = self.local_score(torch.cat([l, c], -1))[..., 0]
        d = self.interaction(h * c)[..., 0]
        aux = F.softplus(self.aux(torch.cat([l, h, c], -1)))  # (B, C, 3) non-negative [V, F, R] / scales
        k = F.softplus(self.risk_scale)
        risk = k[0] * aux[..., 1] * AUX_SCALES[1] / 100.0 + k[1] * aux[..., 2] * AUX_SCALES[2]  # F / 100 kN, R / 1 m3
        g = torch.sigmoid(self.gate(h))[..., 0]
        return DecisionOutput(s_local + g * (d - risk), s_local, d, risk, g, aux)


@torch.no_grad()
def select(head: DecisionHead, feats: DecisionFeatures) -> torch.Tensor:
    """(B,) index of the highest-scoring candidate of each state."""
    return head(feats).score.argmax(1)
