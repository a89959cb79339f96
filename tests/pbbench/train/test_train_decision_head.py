"""Training and calibration of the candidate-scoring head on frozen features (paper App. E)."""

from __future__ import annotations

import pytest
import torch
from conftest import single_thread

from pbbench.models.decision_head import DecisionConfig, DecisionFeatures, select
from pbbench.models.synthetic import random_batch
from pbbench.protocols.decision import decision_metrics, evaluate_head
from pbbench.train import calibrate, decision_loss, train_decision_head
from pbdata.utility import utility


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield


def toy_problem(B=48, C=7, seed=0):
    """Features where only the history tells whether deep or shallow candidates are best.

    V = 0.6 + 2.5 m (depth - 0.4 m) with a per-state factor m whose sign alternates from state
    to state and which only the history carries; the local features see the action alone, so
    they cannot rank the candidates, and the wrong history (the previous state's) always has
    the opposite sign, so it reverses the ranking.
    """
    g = torch.Generator().manual_seed(seed)
    action = random_batch(B * C, seed=seed)["action"].reshape(B, C, 8)
    sign = torch.ones(B, 1)
    sign[1::2] = -1.0
    m = sign * (0.5 + torch.rand(B, 1, generator=g))  # (B, 1)
    travel, depth = action[..., 2], action[..., 3]
    V = 0.6 + 2.5 * m * (depth - 0.4) + 0.05 * torch.randn(B, C, generator=g)
    F = 60 * depth
    R = 0.1 * travel
    outcome = torch.stack([V, F, 0.1 * V, R], -1)
    local = torch.randn(B, C, 52, generator=g) * 0.1
    local[..., :6] = action[..., :6]
    history = torch.zeros(B, C, 36)
    history[..., 0] = m
    wrong = history.roll(1, 0)
    return DecisionFeatures(local, history, action, wrong), outcome


def test_head_trains_and_uses_history():
    """Training lowers the loss, selection beats random, and the correct history beats a wrong one."""
    feats, outcome = toy_problem()
    cfg = DecisionConfig(epochs=40, lr=1e-2)
    head, history = train_decision_head(feats, outcome, cfg)
    util = utility(outcome, feats.action)
    with torch.no_grad():
        right = evaluate_head(head, feats, outcome)
        wrong = decision_metrics(head(feats, feats.wrong_history).score, util)
    random_regret = float((util.max(1).values[:, None] - util).mean())  # expected regret of a uniform pick
    # Margins measured with toy_problem(seed=s) and DecisionConfig(epochs=40, lr=1e-2, seed=s),
    # spread over 12 seeds (s = 0..11): final / first epoch loss 0.003..0.008; regret 0.000..0.000
    # against a random pick's 0.32..0.42; pairwise right - wrong 0.64..0.74 (right 0.87..0.92).
    # A head that ignored the history would give right - wrong = 0 exactly.
    assert history[-1]["total"] < 0.2 * history[0]["total"]
    assert right["regret"] < 0.5 * random_regret
    assert right["pairwise"] - wrong["pairwise"] > 0.3
    assert select(head, feats).shape == (48,)


def test_calibration_changes_only_the_risk_scales():
    """calibrate fits risk_scale alone; the loss has its five terms and the score keeps its parts."""
    feats, outcome = toy_problem(B=16)
    head, _ = train_decision_head(feats, outcome, DecisionConfig(epochs=5))
    out = head(feats)
    torch.testing.assert_close(out.score, out.local_score + out.gate * (out.residual - out.risk))
    before = {k: v.clone() for k, v in head.state_dict().items()}
    calibrate(head, feats, outcome)
    changed = [k for k, v in head.state_dict().items() if not torch.equal(v, before[k])]
    assert changed == ["risk_scale"]
    assert all(p.requires_grad for p in head.parameters())
    terms = decision_loss(head, feats, utility(outcome, feats.action), outcome)
    assert set(terms) == {"total", "utility", "classification", "aux", "paired"}
