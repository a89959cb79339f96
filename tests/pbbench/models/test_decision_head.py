"""Candidate-scoring head: shared pre-action state, its features and the score's parts (paper App. E)."""

from __future__ import annotations

import pytest
import torch
from conftest import single_thread
from worldmodel_helpers import NAMES

from pbbench.models import build_model, obs_from_batch
from pbbench.models.decision_head import DecisionHead, candidate_features, features_from_batch, select
from pbbench.models.synthetic import random_batch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield


def candidates(B: int, C: int = 7, seed: int = 0) -> torch.Tensor:
    """(B, C, 8) candidate actions of random batches."""
    return random_batch(B * C, seed=seed)["action"].reshape(B, C, 8)


@pytest.mark.parametrize("name", NAMES)
def test_every_candidate_reads_the_same_pre_action_belief(name):
    """Candidate features equal features computed one candidate at a time from the same belief."""
    model = build_model(name).eval()
    batch = random_batch(2, seed=1)
    cands = candidates(2, 3)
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


def test_features_from_batch_with_wrong_history():
    """features_from_batch gives (B, C, 52) local and (B, C, 36) history features and a wrong-history variant from another state."""
    model = build_model("pilebelief").eval()
    batch = random_batch(3, seed=2)
    feats = features_from_batch(model, batch, candidates(3, 7))
    assert feats.local.shape == (3, 7, 52) and feats.wrong_history.shape == (3, 7, 36)
    assert not torch.equal(feats.history, feats.wrong_history)


def test_score_decomposes_into_local_gated_residual_and_risk():
    """score = S_L + g (d - p_risk) with p_risk >= 0 and g in (0, 1); select takes each state's best."""
    torch.manual_seed(0)
    head = DecisionHead()
    with torch.no_grad():
        head.risk_scale.fill_(0.5)  # a calibrated head's penalty is on
        feats = features_from_batch(build_model("pilebelief").eval(), random_batch(4, seed=3), candidates(4, 7, seed=3))
        out = head(feats)
    torch.testing.assert_close(out.score, out.local_score + out.gate * (out.residual - out.risk))
    assert torch.all(out.risk > 0) and torch.all((out.gate > 0) & (out.gate < 1))
    assert torch.equal(select(head, feats), out.score.argmax(1))
