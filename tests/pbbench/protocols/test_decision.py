"""Offline decision scores: the App. E utility, regret, top-1 and pairwise accuracy; fitted heads reused."""

from __future__ import annotations

import pytest
import torch

from pbbench.models import build_model
from pbbench.protocols import decision
from pbbench.protocols.decision import decision_metrics
from pbdata.cli import main as pbdata_main
from pbdata.dataset import TransitionView
from pbdata.store import Store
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


@pytest.fixture(scope="module")
def decision_views(tmp_path_factory):
    """Train, calibration and validation states of the smoke decision panel."""
    out = tmp_path_factory.mktemp("dec") / "decision.zarr"
    assert pbdata_main(["generate", "minislope", "--panel", "decision", "--scale", "smoke", "--out", str(out),
                        "--no-progress"]) == 0
    store = Store.open(out)
    idx = store.index()
    return [TransitionView(store, idx.index[idx["split"] == s].to_numpy(), window="recent", k=3)
            for s in ("train", "calibration", "val")]


def test_a_head_fitted_again_on_the_same_inputs_is_reused_with_the_same_scores(decision_views):
    """The second fit of one model's head returns the first; its scores equal a fresh fit's exactly."""
    train, calibration, val = decision_views
    torch.manual_seed(0)
    model = build_model("pilebelief")
    decision._HEADS.clear()
    fresh = decision.regret(model, train, calibration, val, seed=0, epochs=2)
    head = decision.fit_head(model, train, calibration, seed=0, epochs=2)
    assert decision.fit_head(model, train, calibration, seed=0, epochs=2) is head
    assert decision.regret(model, train, calibration, val, seed=0, epochs=2) == fresh
    torch.manual_seed(1)
    assert decision.fit_head(build_model("pilebelief"), train, calibration, seed=0, epochs=2) is not head
    assert decision.fit_head(model, train, calibration, seed=1, epochs=2) is not head
