"""Offline decision scores: the App. E utility, regret, top-1 and pairwise accuracy."""

from __future__ import annotations

import pytest
import torch

from pbbench.protocols.decision import decision_metrics
from pbdata.utility import utility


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
