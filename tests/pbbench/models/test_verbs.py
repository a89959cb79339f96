"""The shared verbs behave the same way for all four models (belief semantics, App. A.4)."""

from __future__ import annotations

import pytest
import torch
from conftest import single_thread
from worldmodel_helpers import HISTORY, NAMES, make_models

from pbbench.models import MODELS, build_model, model_class, parameter_counts, rollout
from pbbench.models.synthetic import random_batch
from pbbench.models.types import Event, Obs, events_from_batch, imagined_event, obs_from_batch, render_obs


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


def _no_history(batch):
    return {**batch, "hist_mask": torch.zeros_like(batch["hist_mask"])}


def test_registry_knows_four_models():
    """The registry maps the four names to classes and rejects unknown names."""
    assert set(MODELS) == set(NAMES)
    assert {model_class(n).name for n in NAMES} == set(NAMES)
    with pytest.raises(ValueError, match="unknown model"):
        model_class("gru")
    with pytest.raises(ValueError, match="unknown keys"):
        build_model("pilebelief", config={"topk": 3})


def test_parameter_counts_are_small():
    """Every model reports its counts; history parts are small and the prior is shared."""
    counts = parameter_counts()
    print(counts)
    assert len({c["prior"] for c in counts.values()}) == 1
    assert counts["local"]["history"] == 0
    assert all(0 < counts[n]["history"] < 100_000 for n in HISTORY)


@pytest.mark.parametrize("name", HISTORY)
def test_empty_history_equals_local(models, batch, name):
    """Empty history reproduces the Local prediction bit for bit (predict and predict_batch)."""
    local, model = models["local"], models[name]
    with torch.no_grad():
        want = local.predict_batch(_no_history(batch))
        got = model.predict_batch(_no_history(batch))
        got2 = model.predict(obs_from_batch(batch), batch["action"], model.init_belief(4))
    for a, b, c in zip(want, got, got2):
        assert torch.equal(a, b) and torch.equal(a, c)


@pytest.mark.parametrize("name", HISTORY)
def test_history_changes_predictions_of_rows_that_have_it(models, batch, name):
    """A row with history gets a correction; a row without history stays exactly Local."""
    mask = batch["hist_mask"].clone()
    mask[0] = False
    b = {**batch, "hist_mask": mask}
    with torch.no_grad():
        local = models["local"].predict_batch(b)
        pred = models[name].predict_batch(b)
    assert torch.equal(pred.delta_m[0], local.delta_m[0]) and torch.equal(pred.outcome[0], local.outcome[0])
    assert not torch.equal(pred.outcome[1:], local.outcome[1:])


@pytest.mark.parametrize("name", NAMES)
def test_imagine_leaves_measured_state_unchanged(models, batch, name):
    """imagine advances a copy; the measured belief is bit-for-bit unchanged and still predicts the same."""
    model = models[name]
    obs = obs_from_batch(batch)
    with torch.no_grad():
        measured = model.belief_from_batch(batch, track_height=True)
        before = measured.clone()
        first = model.predict(obs, batch["action"], measured)
        pred, imagined = model.imagine(measured, obs, batch["action"])
        pred2, imagined2 = model.imagine(imagined, obs, batch["action"])
        again = model.predict(obs, batch["action"], measured)
    assert measured.equal(before)
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    assert all(torch.equal(a, b) for a, b in zip(first, pred))
    assert torch.equal(imagined.imagined_count, measured.imagined_count + 1)
    assert torch.equal(imagined2.event_count, measured.event_count + 2)


@pytest.mark.parametrize("name", NAMES)
def test_candidates_read_the_same_pre_action_state(models, batch, name):
    """Scoring candidates one after another neither writes nor depends on the order."""
    model = models[name]
    obs = obs_from_batch(batch)
    cands = [random_batch(4, seed=s)["action"] for s in range(3)]
    with torch.no_grad():
        belief = model.belief_from_batch(batch)
        forward = [model.predict(obs, a, belief) for a in cands]
        backward = [model.predict(obs, a, belief) for a in reversed(cands)][::-1]
        stacked = model.predict(Obs(*(t.repeat(3, *[1] * (t.dim() - 1)) for t in obs)), torch.cat(cands),
                                belief.map(lambda t: t.repeat(3, *[1] * (t.dim() - 1))))
    for f, b in zip(forward, backward):
        assert all(torch.equal(x, y) for x, y in zip(f, b))
    torch.testing.assert_close(stacked.outcome, torch.cat([f.outcome for f in forward]), rtol=1e-5, atol=1e-6)


def test_all_models_receive_identical_events(models, batch):
    """predict_batch hands every model the same event tensors, in the same order."""
    seen = {}
    for name in NAMES:
        model = models[name]
        calls = []
        original = type(model).write_events

        def spy(belief, events, imagined=False, _orig=original, _m=model, _calls=calls):
            _calls.extend(events)
            return _orig(_m, belief, events, imagined)

        model.write_events = spy
        try:
            with torch.no_grad():
                model.predict_batch(batch)
        finally:
            del model.write_events
        seen[name] = calls
    ref = seen["pilebelief"]
    assert len(ref) == 3
    for name in NAMES:
        assert len(seen[name]) == len(ref)
        for a, b in zip(seen[name], ref):
            assert all(torch.equal(x, y) for x, y in zip(a, b))
    for a, b in zip(ref, events_from_batch(batch)):
        assert all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("name", NAMES)
def test_batched_writes_equal_sequential_writes(models, batch, name):
    """write_events (batched across events where a model can) equals writing events one by one."""
    model = models[name]
    mask = batch["hist_mask"].clone()
    mask[1, 2:] = False  # rows with different history lengths
    mask[2] = False
    b = {**batch, "hist_mask": mask}
    events = events_from_batch(b)
    with torch.no_grad():
        batched = model.write_events(model.init_belief(4, track_height=False), events)
        one_by_one = model.init_belief(4, track_height=False)
        for ev in events:
            one_by_one = model.write(one_by_one, ev)
        pa = model.predict(obs_from_batch(b), b["action"], batched)
        pb = model.predict(obs_from_batch(b), b["action"], one_by_one)
    ta, tb = batched.tensors(), one_by_one.tensors()
    assert ta.keys() == tb.keys()
    for k in ta:
        torch.testing.assert_close(ta[k], tb[k], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(pa.outcome, pb.outcome, rtol=1e-5, atol=1e-6)


def _sequence(n_steps: int, batch_size: int = 2, seed: int = 0) -> list[tuple[Obs, torch.Tensor, Event]]:
    """A random sequence of (obs, action, completed event) per step."""
    b = random_batch(batch_size, k=n_steps, seed=seed)
    steps = []
    for ev in events_from_batch(b):
        steps.append((Obs(ev.height_m, ev.valid, ev.transform), ev.action, ev))
    return steps


@pytest.mark.parametrize("name", HISTORY)
def test_future_outcome_changes_no_earlier_prediction(models, name):
    """Perturbing the outcome of event t changes no prediction made at steps <= t."""
    model = models[name]
    steps = _sequence(5)

    def run(perturb_at: int | None):
        belief, preds = model.init_belief(2), []
        for t, (obs, action, ev) in enumerate(steps):
            preds.append(model.predict(obs, action, belief))
            if t == perturb_at:
                ev = ev._replace(outcome=ev.outcome * 3 + 1, deformation_m=ev.deformation_m - 0.2)
            belief = model.write(belief, ev)
        return preds

    with torch.no_grad():
        clean, dirty = run(None), run(2)
    for t in range(3):
        assert all(torch.equal(a, b) for a, b in zip(clean[t], dirty[t]))
    assert not torch.equal(clean[3].outcome, dirty[3].outcome)


@pytest.mark.parametrize("name", NAMES)
def test_rollout_keeps_measured_belief_and_starts_local(models, batch, name):
    """rollout's first step equals Local, later steps read the imagined world height."""
    model = models[name]
    obs = obs_from_batch(batch)
    acts = [batch["action"]] * 3
    tfs = [batch["transform"]] * 3
    with torch.no_grad():
        measured = model.belief_from_batch(batch, track_height=True)
        before = measured.clone()
        preds, final = rollout(model, measured, obs, acts, tfs)
        local = models["local"].predict(obs, batch["action"], models["local"].init_belief(4))
    assert measured.equal(before)
    assert torch.equal(preds[0].delta_m, local.delta_m)
    assert torch.equal(final.imagined_count, before.imagined_count + 3)
    assert len(preds) == 3


def test_write_refreshes_and_advances_world_height(models, batch):
    """Observed cells take the observation, deformation adds to them, unseen cells keep their state."""
    model = models["local"]
    ev = events_from_batch(batch)[0]
    with torch.no_grad():
        b1 = model.write(model.init_belief(4), ev)
        post = render_obs(b1, ev.transform)
    known = post.valid & ev.valid
    err = (post.height_m - (ev.height_m + ev.deformation_m)).abs()[known]
    # nearest-cell averaging of a noisy random crop; spread over random_batch seeds 0..9: known
    # fraction 0.944..0.956, median error 0.036..0.041 m
    assert known.float().mean() > 0.8
    assert err.median() < 0.1
    assert not b1.world_known[:, 0, 0, 0].any()  # the world corner was never observed
    # imagined events are counted separately from measured ones
    pred = model.predict(Obs(ev.height_m, ev.valid, ev.transform), ev.action, b1)
    b2 = model.write(b1, imagined_event(Obs(ev.height_m, ev.valid, ev.transform), ev.action, pred), imagined=True)
    assert b2.imagined_count.tolist() == [1] * 4 and b2.event_count.tolist() == [2] * 4


def test_history_models_share_verbs_on_a_batch_without_height_tracking():
    """predict_batch works for every history model with a belief that skips world height."""
    b = random_batch(3)
    for name in HISTORY:
        model = build_model(name)
        belief = model.belief_from_batch(b)
        assert belief.world_height_m is None
        pred = model.predict_batch(b)
        assert pred.delta_m.shape == (3, 33, 25) and pred.outcome.shape == (3, 4)
