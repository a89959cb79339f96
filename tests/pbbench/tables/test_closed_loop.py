"""Closed loop in MiniSlope: only the executed scoop changes the world, the oracle realises the best
simulated candidate, episodes are deterministic by seed, the batch a model reads is the
TransitionView's of the same scoops, and `pbbench run closed-loop` works end to end at smoke scale."""

import csv

import numpy as np
import pytest
from conftest import single_thread

from pbbench import runner
from pbbench.cli import main
from pbbench.data import to_torch
from pbbench.models import build_model
from pbbench.models.decision_head import DecisionHead, features_from_batch
from pbbench.protocols import closed_loop as cl
from pbbench.tables import MINISLOPE_NAMES
from pbbench.tables.closed_loop import ORACLE
from pbdata.dataset import TransitionView
from pbdata.generators.minislope import MiniSlopeConfig
from pbdata.schema import Episode, Record
from pbdata.store import Store
from pbdata.utility import utility

CFG = MiniSlopeConfig()
STATE = ("height_m", "support_m", "loosened", "pocket_m")


def _snapshot(w):
    return {k: getattr(w, k).copy() for k in STATE}


def _same(w, snap):
    return all(np.array_equal(getattr(w, k), snap[k]) for k in STATE)


def test_scoring_and_simulating_leave_the_world_bit_identical_and_executing_changes_it():
    w = cl.held_out_world(CFG, 0, 0)
    step = cl.propose(w, CFG, 0, 0, 0, None, [])
    snap = _snapshot(w)
    u = cl.candidate_utilities(step)  # all 7 simulated
    model = build_model("pilebelief").eval()  # untrained: scoring reads the world, never writes it
    b = to_torch(cl.step_batch(step))
    feats = features_from_batch(model, b, b["candidate_action"], wrong=False)
    head = DecisionHead(feats.local.shape[-1], feats.history.shape[-1]).eval()
    scores = cl.ModelPolicy(model, head).scores(step)
    assert u.shape == scores.shape == (7,) and np.isfinite(scores).all()
    assert _same(w, snap)
    res, event = cl.execute(step, 3)
    assert not np.array_equal(w.height_m, snap["height_m"])
    # the executed scoop is the one simulated from the copy: same outcome, same world
    again = cl.simulate(cl.Step(**(vars(step) | {"world": _world_from(snap, w)})), 3)
    np.testing.assert_array_equal(again.outcome, res.outcome)
    assert event["deformation_m"].shape == step.pre_height_m.shape


def _world_from(snap, w):
    c = w.copy()
    for k, v in snap.items():
        getattr(c, k)[...] = v
    return c


def test_oracle_realises_the_best_simulated_candidate_and_never_less_than_random():
    random = cl.RandomPolicy(0)
    seen = []

    def policy(step):
        u = cl.candidate_utilities(step)
        j, r = cl.oracle(step), random(step)
        assert u[j] == u.max() >= u[r]
        seen.append(u.max())
        return j

    trace = []
    out = cl.run_episode(policy, CFG, 0, 1, 6, trace)
    realised = [float(utility(res.outcome, step.candidates[j].to_vector())) for step, j, res in trace]
    np.testing.assert_array_equal(np.float32(realised), np.float32(seen))
    assert out["utility"] == pytest.approx(sum(realised))
    assert out["regret"] == 0 and out["top1"] == 6


def test_step_regret_is_the_best_simulated_utility_minus_the_realised_one():
    trace = []
    out = cl.run_episode(cl.RandomPolicy(5), CFG, 0, 4, 6, trace)
    gaps = []  # the same episode again, every step's candidates simulated before the dig

    random = cl.RandomPolicy(5)

    def policy(step):
        j = random(step)
        u = cl.candidate_utilities(step)
        gaps.append(u.max() - u[j])
        return j

    again = cl.run_episode(policy, CFG, 0, 4, 6, score_steps=False)
    realised = [float(utility(res.outcome, step.candidates[j].to_vector())) for step, j, res in trace]
    assert again["utility"] == out["utility"] == pytest.approx(sum(realised))
    assert out["regret"] == pytest.approx(sum(gaps)) and out["regret"] > 0


def test_episodes_are_deterministic_by_seed():
    def choices(seed):
        trace = []
        out = cl.run_episode(cl.RandomPolicy(seed), CFG, 0, 2, 8, trace)
        out.pop("seconds")
        return out, [j for _, j, _ in trace]

    a, b, c = choices(0), choices(0), choices(1)
    assert a == b
    assert a[1] != c[1]


def test_step_batch_is_the_transition_view_of_the_executed_scoops(tmp_path):
    """The batch a model scores from equals what TransitionView(window="recent", k=3) reads from
    the same scoops stored as an episode (the models were trained on such batches)."""
    trace = []
    cl.run_episode(cl.RandomPolicy(0), CFG, 0, 3, 5, trace)
    recs = []
    for t, (step, j, res) in enumerate(trace, start=1):
        a, ev = step.candidates[j], (trace[t][0].events[-1] if t < len(trace) else None)
        post = np.where(ev["valid"], step.pre_height_m + ev["deformation_m"], np.nan) if ev is not None else \
            np.full(step.pre_height_m.shape, np.nan)
        recs.append(Record({
            "episode_id": 0, "scoop_index": t, "source": "minislope", "scenario": "closed-loop", "scene_seed": 0,
            "material_group": 1400, "collection": "test", "matched_group": -1,
            "pre_height_m": np.where(step.pre_valid, step.pre_height_m, np.nan).astype(np.float32),
            "post_height_m": post.astype(np.float32), "pre_valid": step.pre_valid,
            "post_valid": ev["valid"] if ev is not None else np.zeros_like(step.pre_valid),
            "action_to_world": np.array([a.entry_x_m, a.entry_y_m, a.heading_rad]),
            "action": a.to_vector().astype(np.float32), "outcome": res.outcome.astype(np.float32),
            "outcome_measured": np.ones(4, bool), "valid": True, "failure_reason": ""}, {}))
    with Store.create(tmp_path / "s.zarr", generator="test", config={}) as s:
        s.append([Episode(recs)])
    view = TransitionView(Store.open(tmp_path / "s.zarr"), window="recent", k=3)
    last = trace[-1][0]
    ours, theirs = cl.step_batch(last), view.batch([len(view) - 1])
    for k in ("height_m", "valid", "action", "transform", "hist_mask", "hist_height_m", "hist_valid",
              "hist_deformation_m", "hist_action", "hist_transform", "hist_outcome", "hist_outcome_measured"):
        if k != "action":  # the view's target action is the executed one; the step's is the nominal
            np.testing.assert_allclose(ours[k], theirs[k], rtol=0, atol=1e-6, err_msg=k)


def test_closed_loop_cli_smoke_end_to_end(tmp_path_factory, capsys):
    """`pbbench run closed-loop --scale smoke` (the runner the CLI calls; its table1 models from the
    session's shared root, test_runner.py's) writes md+csv with provenance under the run root; the
    CLI lists it and `all` does not run it."""
    root = tmp_path_factory.getbasetemp() / "bench"
    with single_thread():  # small CPU kernels on a shared machine
        (md,) = runner.run("closed-loop", scale="smoke", progress=False, root=root)
    assert md == root / "smoke" / "closed-loop.md"
    rows = list(csv.DictReader(open(md.with_suffix(".csv"))))
    groups = {row["group"] for row in rows}
    assert groups == {ORACLE, "Local", "ConvGRU", "History Transformer", "PileBelief", "Random feasible"}
    ours = {(row["group"], row["metric"]): float(row["ours"]) for row in rows}
    for g in groups - {ORACLE}:
        # the oracle is greedy per step, so a policy on another path may beat it: the gap is only paired
        assert ours[(g, "utility_gap_to_oracle")] == pytest.approx(ours[(ORACLE, "utility_cum")] - ours[(g, "utility_cum")])
        assert ours[(g, "decisions_per_s")] > 0
    text = md.read_text()
    assert "## Provenance" in text and "decision" in text
    assert main(["run", "--list"]) == 0
    assert "closed-loop" in capsys.readouterr().out
    assert "closed-loop" not in MINISLOPE_NAMES  # `all` runs MINISLOPE_NAMES
