"""Candidate scoring head: utility, metrics, shared pre-action state, training (paper App. E)."""

from __future__ import annotations

import pytest
import torch

from pbbench.decision import (
    DecisionConfig,
    DecisionFeatures,
    calibrate,
    candidate_features,
    decision_loss,
    decision_metrics,
    evaluate_head,
    features_from_batch,
    select,
    train_decision_head,
    utility,
)
from pbbench.models import build_model
from pbbench.models.base import obs_from_batch
from pbbench.models.synthetic import random_batch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small CPU kernels: one thread avoids oversubscription on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _candidates(B: int, C: int = 7, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = random_batch(B * C, seed=seed)["action"].reshape(B, C, 8)
    return a + 0 * torch.rand(1, generator=g)


def test_utility_matches_the_paper_formula():
    """U = V - 0.22 F/100 - 0.18 R - 0.055 travel - 0.04 speed."""
    outcome = torch.tensor([[2.0, 50.0, 0.3, 0.5]])
    action = torch.tensor([[0.0, 1.0, 3.0, 0.4, 1.5, 30.0, 10.0, 10.0]])
    want = 2.0 - 0.22 * 0.5 - 0.18 * 0.5 - 0.055 * 3.0 - 0.04 * 1.5
    torch.testing.assert_close(utility(outcome, action), torch.tensor([want]))


def test_metrics_regret_top1_pairwise():
    """Perfect scores give zero regret and full accuracy; reversed scores give the worst."""
    util = torch.tensor([[0.1, 0.5, 0.3], [1.0, 0.0, 0.2]])
    assert decision_metrics(util, util) == {"regret": 0.0, "top1": 1.0, "pairwise": 1.0}
    worst = decision_metrics(-util, util)
    assert worst["top1"] == 0.0 and worst["pairwise"] == 0.0
    assert worst["regret"] == pytest.approx(((0.5 - 0.1) + (1.0 - 0.0)) / 2)


@pytest.mark.parametrize("name", ("local", "pilebelief", "convgru", "transformer"))
def test_every_candidate_reads_the_same_pre_action_belief(name):
    """Candidate features equal features computed one candidate at a time from the same belief."""
    model = build_model(name).eval()
    batch = random_batch(2, seed=1)
    cands = _candidates(2, 3)
    obs = obs_from_batch(batch)
    belief = model.belief_from_batch(batch)
    before = belief.clone()
    loc, hist = candidate_features(model, obs, belief, cands)
    assert loc.shape == (2, 3, 52) and hist.shape == (2, 3, 36)
    assert belief.equal(before)
    for c in range(3):
        l1, h1 = model.decision_features(obs, cands[:, c], belief)
        torch.testing.assert_close(loc[:, c], l1, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(hist[:, c], h1, rtol=1e-5, atol=1e-6)
    if name == "local":
        assert torch.all(hist == 0)


def _toy_problem(B=48, C=7, seed=0):
    """Features where only the history tells whether deep or shallow candidates are best.

    V = 0.6 + 2.5 m (depth - 0.4 m) with a per-state factor m whose sign alternates from state
    to state and which only the history carries; the local features see the action alone, so
    they cannot rank the candidates, and the wrong history (the previous state's) always has
    the opposite sign, so it reverses the ranking.
    """
    g = torch.Generator().manual_seed(seed)
    action = _candidates(B, C, seed)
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
    feats, outcome = _toy_problem()
    cfg = DecisionConfig(epochs=40, lr=1e-2)
    head, history = train_decision_head(feats, outcome, cfg)
    util = utility(outcome, feats.action)
    with torch.no_grad():
        right = evaluate_head(head, feats, outcome)
        wrong = decision_metrics(head(feats, feats.wrong_history).score, util)
    random_regret = float((util.max(1).values[:, None] - util).mean())  # expected regret of a uniform pick
    # Margins measured with _toy_problem(seed=s) and DecisionConfig(epochs=40, lr=1e-2, seed=s),
    # spread over 12 seeds (s = 0..11): final / first epoch loss 0.003..0.008; regret 0.000..0.000
    # against a random pick's 0.32..0.42; pairwise right - wrong 0.64..0.74 (right 0.87..0.92).
    # A head that ignored the history would give right - wrong = 0 exactly.
    assert history[-1]["total"] < 0.2 * history[0]["total"]
    assert right["regret"] < 0.5 * random_regret
    assert right["pairwise"] - wrong["pairwise"] > 0.3
    assert select(head, feats).shape == (48,)


def test_score_decomposes_into_local_gated_residual_and_risk():
    """score = S_L + g (d - p_risk) with p_risk >= 0; calibration changes only the risk scales."""
    feats, outcome = _toy_problem(B=16)
    head, _ = train_decision_head(feats, outcome, DecisionConfig(epochs=5))
    out = head(feats)
    torch.testing.assert_close(out.score, out.local_score + out.gate * (out.residual - out.risk))
    assert torch.all(out.risk >= 0) and torch.all((out.gate > 0) & (out.gate < 1))
    before = {k: v.clone() for k, v in head.state_dict().items()}
    calibrate(head, feats, outcome)
    changed = [k for k, v in head.state_dict().items() if not torch.equal(v, before[k])]
    assert changed == ["risk_scale"]
    terms = decision_loss(head, feats, utility(outcome, feats.action), outcome)
    assert set(terms) == {"total", "utility", "classification", "aux", "paired"}


def test_features_from_batch_with_wrong_history():
    """features_from_batch gives (B, C, 52) local and (B, C, 36) history features and a wrong-history variant from another state."""
    model = build_model("pilebelief").eval()
    batch = random_batch(3, seed=2)
    feats = features_from_batch(model, batch, _candidates(3, 7))
    assert feats.local.shape == (3, 7, 52) and feats.wrong_history.shape == (3, 7, 36)
    assert not torch.equal(feats.history, feats.wrong_history)
