"""PileBelief memory: sparse reads, FIFOs, gates and the recursive state (App. A.2-A.3)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import single_thread
from worldmodel_helpers import make_models

from pbbench.models import build_model, world_grid
from pbbench.models.synthetic import random_batch
from pbbench.models.types import Event, Obs, events_from_batch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield


@pytest.fixture(scope="module")
def models():
    return make_models()


@pytest.fixture
def batch():
    return random_batch(4, k=3, seed=0)


def _event(deformation, valid=None, transform=(15.0, 15.0, 0.0), outcome=(1.0, 50.0, 0.1, 0.1)):
    B = deformation.shape[0]
    valid = torch.ones(B, 33, 25, dtype=torch.bool) if valid is None else valid
    tf = torch.tensor([transform] * B)
    action = torch.tensor([[math.sin(tf[0, 2]), math.cos(tf[0, 2]), 2.0, 0.4, 1.0, 30.0, tf[0, 0], tf[0, 1]]] * B)
    return Event(torch.zeros(B, 33, 25), valid, deformation, action, tf, torch.tensor([outcome] * B),
                 torch.ones(B, 4, dtype=torch.bool), torch.ones(B, dtype=torch.bool))


def test_topk_keeps_twelve_tiles_with_largest_mean_deformation():
    """Sparse reads keep the 12 active tiles of largest mean |dH|; dense reads keep all."""
    model = build_model("pilebelief")
    d = torch.zeros(1, 33, 25)
    d[0, :, :] = torch.linspace(0.0, -0.5, 33)[:, None]  # deeper cut further along the track
    belief = model.write(model.init_belief(1), _event(d))
    score = world_grid.tile_scores(belief.memory["tile_abs_sum_m"], belief.memory["tile_count"])
    keep = world_grid.topk_tiles(score, 12)
    active = torch.isfinite(score)
    assert int(keep.sum()) == 12 and int(active.sum()) > 12
    assert score[keep].min() >= score[active & ~keep].max()
    model.set_read_mode("dense")
    dense = model.evidence(belief, torch.tensor([[15.0, 15.0, 0.0]]))
    model.set_read_mode("sparse")
    sparse = model.evidence(belief, torch.tensor([[15.0, 15.0, 0.0]]))
    assert (sparse != 0).sum() < (dense != 0).sum()
    assert torch.all(sparse.abs() <= dense.abs() + 1e-6)
    # the kept tiles lie far along the track, where the cut is deepest
    kept = keep.reshape(world_grid.T, world_grid.T).nonzero().float()
    assert kept[:, 1].mean() > 15.0 / world_grid.GRID.tile_m  # x of kept tiles beyond the entry at 15 m


def test_fifo_keeps_three_chronological_events_and_responses():
    """A fourth write drops the oldest event; channels stay oldest-to-newest."""
    model = build_model("pilebelief")
    belief = model.init_belief(1)
    for i in range(4):
        belief = model.write(belief, _event(torch.full((1, 33, 25), -0.1 * (i + 1)), outcome=(float(i), 0, 0, 0)))
    assert belief.memory["responses"][0, :, 0].tolist() == [1.0, 2.0, 3.0]
    per_channel = [float(belief.memory["deformation_m"][0, c].min()) for c in range(3)]
    assert per_channel == sorted(per_channel, reverse=True)  # -0.2, -0.3, -0.4


def test_gates_start_closed_and_residuals_are_bounded():
    """Gates are 0.35 sigmoid(-2.5) at init; terrain corrections stay within 0.35 (0.07 + 0.05) m."""
    model = build_model("pilebelief").eval()
    with torch.no_grad():
        for layer in (model.residual.delta, model.residual.outcome):
            layer.weight.mul_(50)  # blow up the residual pre-activations
            layer.bias.mul_(50)
    heads = build_model("pilebelief").residual
    assert torch.all(heads.delta.weight[[1, 3]] == 0) and torch.all(heads.delta.bias[[1, 3]] == -2.5)
    assert abs(0.35 / (1 + math.exp(2.5)) - 0.0265) < 1e-3
    b = random_batch(4)
    with torch.no_grad():
        local = model.local(Obs(b["height_m"], b["valid"], b["transform"]), b["action"])
        pred = model.predict_normalised(Obs(b["height_m"], b["valid"], b["transform"]), b["action"],
                                        model.belief_from_batch(b), local)
    assert (pred[0] - local.delta_m).abs().max() <= 0.35 * (0.07 + 0.05) + 1e-6
    assert (pred[1] - local.outcome_norm).abs().max() <= 2 * 0.35 + 1e-6


@pytest.mark.parametrize("memory", ["spatial", "global"])
def test_recursive_state_equals_full_replay(memory):
    """Carrying the recursive state matches replaying every prefix on 96 transitions;
    a 12-step sequence costs 12 recurrent updates instead of 66."""
    from pbbench.protocols.persistence import replay_equivalence

    model = build_model("pilebelief", config={"recursive": True, "raw_events": 1, "memory": memory}).eval()
    for p in model.residual_parameters():  # open the gates so the state reaches the prediction
        torch.nn.init.normal_(p, std=0.3)
    r = replay_equivalence(model, random_batch(8, k=12, seed=3))  # 8 sequences x 12 steps
    assert r["transitions"] == 96
    assert r["max_abs_diff_delta_m"] == 0 and r["max_abs_diff_outcome"] == 0
    assert (r["recursive_updates"], r["replay_updates"]) == (12, 66)


def test_recursive_state_changes_predictions():
    """The carried state matters: dropping it (a latest-event-only cache) changes the prediction."""
    model = build_model("pilebelief", config={"recursive": True, "raw_events": 1}).eval()
    for p in model.residual_parameters():
        torch.nn.init.normal_(p, std=0.3)
    b = random_batch(4, k=6, seed=5)
    events = events_from_batch(b)
    obs = Obs(b["height_m"], b["valid"], b["transform"])
    with torch.no_grad():
        full = model.predict(obs, b["action"], model.write_events(model.init_belief(4, track_height=False), events))
        last = model.predict(obs, b["action"], model.write_events(model.init_belief(4, track_height=False), events[-1:]))
    assert not torch.equal(full.delta_m, last.delta_m)


def test_recursive_state_updates_only_supported_tiles():
    """ConvGRU updates are restricted to tiles the event supported."""
    model = build_model("pilebelief", config={"recursive": True})
    belief = model.write(model.init_belief(1), _event(torch.full((1, 33, 25), -0.2)))
    state = belief.memory["state"]
    support = belief.memory["tile_count"][:, -1:] > 0
    assert torch.all(state.abs().sum(1, keepdim=True)[~support] == 0)
    assert state.abs().sum() > 0

