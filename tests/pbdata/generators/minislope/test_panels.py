"""MiniSlope panels: matched groups, determinism, panel structure, learnability, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pbdata import generate
from pbdata.cli import main as pbdata_main
from pbdata.generators.minislope import panels
from pbdata.store import Store


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """Every panel at smoke scale, generated once through the CLI."""
    root = tmp_path_factory.mktemp("panels")
    out = {}
    for panel in panels.PANELS:
        path = root / f"{panel}.zarr"
        assert pbdata_main(["generate", "minislope", "--panel", panel, "--scale", "smoke", "--out", str(path),
                            "--no-progress"]) == 0
        out[panel] = Store.open(path)
    return out


@pytest.mark.parametrize("panel", panels.PANELS)
def test_every_smoke_panel_hash_is_golden(stores, panel):
    """The content hash of each smoke panel is pinned (test_portable_data.py says why it holds on every CPU)."""
    golden = json.loads((Path(__file__).parents[1] / "golden_hashes.json").read_text())["smoke"]
    assert stores[panel].content_hash == golden[panel]


@pytest.mark.parametrize("panel", panels.PANELS)
def test_every_panel_validates(stores, panel):
    """Each smoke panel is a valid store with the sizes the panel declares."""
    store = stores[panel]
    assert store.validate() == []
    idx = store.index()
    sizes = panels.sizes(panel, "smoke")
    targets = idx[idx.matched_group >= 0] if panel in ("ablation", "tiles", "decision", "ambiguity") else None
    if targets is not None:
        got = targets.groupby("split").size().to_dict()
        want = {k: (-(-v // panels.GROUP_SIZE) * panels.GROUP_SIZE if panel != "ambiguity" else 2)
                for k, v in sizes.items()}
        assert got == want


@pytest.mark.parametrize("panel", ["ablation", "tiles", "decision"])
def test_matched_groups_identical_inputs_different_outcomes(stores, panel):
    """Within a matched group the current crop, mask and action are identical to the bit,
    while outcomes and hidden response differ."""
    store = stores[panel]
    idx = store.index()
    targets = idx[idx.matched_group >= 0]
    for _, grp in targets.groupby("matched_group"):
        rec = grp.index.to_numpy()
        assert len(rec) == panels.GROUP_SIZE
        for name in ("pre_height_m", "pre_valid", "action", "action_to_world"):
            a = store.read(name, rec)
            assert all(np.array_equal(a[0], x, equal_nan=True) for x in a[1:]), name
        v = store.read("outcome", rec)[:, 0]
        assert np.ptp(v) > 0.0
        assert np.ptp(store.read_hidden("cutting_kpa", rec)) > 0.0
        assert not np.array_equal(store.read("post_height_m", rec)[0], store.read("post_height_m", rec)[1],
                                  equal_nan=True) or np.ptp(store.read("outcome", rec)[:, 1]) > 0


def test_history_records_precede_targets(stores):
    """A matched target is the last scoop of its episode, after HISTORY_SCOOPS history scoops."""
    idx = stores["ablation"].index()
    t = idx[idx.matched_group >= 0]
    assert (t.scoop_index == panels.HISTORY_SCOOPS + 1).all()
    assert (idx[idx.matched_group < 0].scoop_index <= panels.HISTORY_SCOOPS).all()


def test_same_seed_same_hash_other_seed_differs(tmp_path, stores):
    """Generation is deterministic by seed."""
    a = generate.run(panels.plan("decision", "smoke", 0), tmp_path / "a.zarr", progress=False)
    assert a.content_hash == stores["decision"].content_hash
    b = generate.run(panels.plan("decision", "smoke", 1), tmp_path / "b.zarr", progress=False)
    assert b.content_hash != a.content_hash


def test_tiles_validation_clusters_disjoint(stores):
    """Eight validation geometry-position clusters, none used in training."""
    idx = stores["tiles"].index()
    train = set(idx[idx.split == "train"].scenario)
    val = set(idx[idx.split == "val"].scenario)
    assert len(val) == 8 and not train & val


def test_decision_candidates_share_the_pre_action_world(stores):
    """7 candidates per state; candidate 0 is the executed action and carries its outcome."""
    store = stores["decision"]
    idx = store.index()
    rec = idx.index[idx.matched_group >= 0].to_numpy()
    acts, outs = store.read("candidate_action", rec), store.read("candidate_outcome", rec)
    assert acts.shape == (len(rec), 7, 8)
    np.testing.assert_array_equal(acts[:, 0], store.read("action", rec))
    np.testing.assert_array_equal(outs[:, 0], store.read("outcome", rec))
    # all candidates start at the same entry and heading; their parameters differ
    np.testing.assert_array_equal(acts[:, :, [0, 1, 6, 7]], np.repeat(acts[:, :1, [0, 1, 6, 7]], 7, 1))
    assert (np.ptp(outs[:, :, 0], axis=1) > 0).all()


def test_revisit_pairs_share_disturbance_and_target(stores):
    """Validation pairs: same first scoop and target action, gaps 1 and 20."""
    store = stores["revisit"]
    idx = store.index()
    val = idx[idx.split == "val"]
    for _, grp in val.groupby("scene_seed"):
        eps = [g for _, g in grp.groupby("episode_id")]
        assert sorted(len(e) for e in eps) == [1 + 1 + 1, 1 + 20 + 1]
        firsts = store.read("action", [e.index[0] for e in eps])
        lasts = store.read("action", [e.index[-1] for e in eps])
        np.testing.assert_array_equal(firsts[0], firsts[1])
        np.testing.assert_array_equal(lasts[0], lasts[1])
        # the revisit re-enters the disturbed region
        np.testing.assert_allclose(lasts[0][6:], firsts[0][6:])


def test_ambiguity_pair_meets_fig1(stores):
    """Identical crop and action; bucket volumes differ by >= 0.3 m3; deformation and best candidate differ."""
    store = stores["ambiguity"]
    idx = store.index()
    rec = idx.index[idx.matched_group >= 0].to_numpy()
    assert len(rec) == 2
    for name in ("pre_height_m", "pre_valid", "action"):
        a = store.read(name, rec)
        assert np.array_equal(a[0], a[1], equal_nan=True)
    v = store.read("outcome", rec)[:, 0]
    assert abs(v[0] - v[1]) >= 0.3
    d = np.nan_to_num(store.read("post_height_m", rec) - store.read("pre_height_m", rec))
    assert np.abs(d[0] - d[1]).max() > 0.02
    u = panels.utility(store.read("candidate_outcome", rec), store.read("candidate_action", rec))
    assert u[0].argmax() != u[1].argmax()


def test_rollout_episodes_carry_measured_evidence_then_five_steps(stores):
    """Rollout episodes open with the measured evidence scoops, then the five rollout steps; the
    store records how many are evidence, and the protocol starts after them."""
    from pbbench.protocols.rollout import episode_steps, measured_scoops

    store = stores["rollout"]
    idx = store.index()
    assert (idx.groupby("episode_id").size() == panels.ROLLOUT_MEASURED + panels.ROLLOUT_SCOOPS).all()
    assert idx.groupby("episode_id").scoop_index.min().eq(1).all()
    assert measured_scoops(store) == panels.ROLLOUT_MEASURED >= 3
    steps = episode_steps(store, panels.ROLLOUT_SCOOPS)
    assert (idx.loc[steps[0], "scoop_index"] == panels.ROLLOUT_MEASURED + 1).all()


def test_matched_variants_share_the_reference_surface_before_the_target(monkeypatch):
    """Every variant (not only variant 0) carries the group's reference heights on every cell the
    target crop reads, after its own history; its history sweeps keep off those cells."""
    from pbdata.generators.minislope.config import MiniSlopeConfig

    builder = panels._Builder(MiniSlopeConfig(), "ablation", 0)
    seen = []
    restore = builder._restore_reference

    def check(w, mask, reference):
        seen.append(float(np.abs(w.height_m - reference)[mask].max()))  # what the history changed there
        restore(w, mask, reference)
        np.testing.assert_array_equal(w.height_m[mask], reference[mask])

    monkeypatch.setattr(builder, "_restore_reference", check)
    episodes = builder._unit_ablation(0, "train", 0, panels.GROUP_SIZE)
    assert len(seen) == len(episodes) == panels.GROUP_SIZE
    # the history left the target's view nearly untouched before the reference was set
    assert max(seen) < 0.3


def test_hidden_state_is_not_a_data_field(stores):
    """Material parameters live only in hidden/."""
    store = stores["ablation"]
    assert {"repose_deg", "cohesion_kpa", "cutting_kpa", "density_kg_m3", "support_depth_m"} <= set(store.hidden_fields)
    assert not set(store.hidden_fields) & set(store.fields)


def test_worker_count_does_not_change_the_bytes(tmp_path, stores):
    """One process and two processes write the same content hash."""
    one = generate.run(panels.plan("ablation", "smoke", 0), tmp_path / "one.zarr", progress=False, workers=1)
    two = generate.run(panels.plan("ablation", "smoke", 0), tmp_path / "two.zarr", progress=False, workers=2)
    assert one.content_hash == two.content_hash == stores["ablation"].content_hash


def test_panel_is_learnable_from_hidden_state_and_history(tmp_path):
    """Within matched groups, an oracle given the hidden parameters, and a linear read of the
    earlier outcomes, both predict V and F better than the group mean (R^2 > 0 held out)."""
    from pbdata.generators.minislope.signal import signal_check

    store = generate.run(panels.plan("ablation", "smoke", 3, split_sizes={"train": 160}), tmp_path / "s.zarr",
                         progress=False)
    s = signal_check(store)
    assert s["groups"] == 40
    # panel seeds 3 and 4: V oracle 0.60 / 0.42, F oracle 0.71 / 0.57, V history 0.41 / 0.39, F history
    # 0.66 / 0.65; the ridge fits go through BLAS, whose last bits vary by CPU, far below these margins
    assert s["V_r2_oracle"] > 0.2 and s["F_r2_oracle"] > 0.2
    assert s["V_r2_history"] > 0.15 and s["F_r2_history"] > 0.3


@pytest.mark.parametrize("panel, split_sizes", [
    ("rollout", {"val": 2}), ("sequential", {"train": 1}), ("tiles", {"train": 4, "val": 4}),
    ("decision", {"val": 4}), ("revisit", {"val": 1}),
])
def test_planned_record_count_equals_the_records_written(tmp_path, panel, split_sizes):
    """A finished store holds exactly the plan's records and units, and reads as complete."""
    plan = panels.plan(panel, "smoke", seed=0, split_sizes=split_sizes)
    store = generate.run(plan, tmp_path / "s.zarr", progress=False, workers=1)
    assert store.n_records == plan.record_count == store.planned_records
    assert store.units_done == plan.unit_count == store.planned_units and store.complete is True


def test_revisit_training_units_leave_the_record_count_open():
    """Training revisit gaps are drawn, so the plan names units only."""
    assert panels.plan("revisit", "smoke").record_count is None


@pytest.mark.parametrize("seed", [-1, 1.5])
def test_plan_refuses_a_seed_numpy_cannot_take(seed):
    """A negative or non-integer seed is a ValueError naming it, before any unit is built."""
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        panels.plan("rollout", "smoke", seed=seed)
