"""The transfer study end to end at smoke scale on conftest.py's MPM store (``mpm_store``: three materials,
a 10 m and a 15 m six-scoop segment each): its rows, MPM alone at fraction 1.0 against table4 (in the
same root; run apart, slow), nested subsets, determinism by seed, the pretrained start, and one-line
errors on bad input."""

from __future__ import annotations

import csv

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import MPM_GROUPS, mpm_store

from pbbench import leaderboard as lb
from pbbench import runner
from pbbench.context import RunContext
from pbbench.errors import ConfigError
from pbbench.protocols import mpm
from pbbench.tables import transfer as tr
from pbbench.train.config import TrainConfig
from pbbench.train.data import TensorData
from pbbench.train.mpm import CONDITIONS, MPM_TRAIN, train_fold
from pbbench.train.stages import fine_tune_local
from pbdata.splits import material_folds
from pbdata.store import Store

SMOKE_FRACTIONS = (0.25, 1.0)
"""Two fractions keep the default test's training to 3 folds x 3 trainings (~CPU budget of docs/transfer.md)."""


def _csv(md):
    return {(r["group"], r["metric"]): r for r in csv.DictReader(open(md.with_suffix(".csv")))}


@pytest.fixture(scope="module")
def study(mpm_path, tmp_path_factory):
    """`pbbench run transfer` at smoke scale at SMOKE_FRACTIONS, in the session's shared root (its
    table1 Local checkpoint is reused when test_runner.py trained it in this process)."""
    root = tmp_path_factory.getbasetemp() / "bench"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tr, "FRACTIONS", SMOKE_FRACTIONS)
        (md,) = runner.run("transfer", scale="smoke", progress=False, root=root, stores={"mpm": mpm_path})
    return md, _csv(md)


def test_transfer_rows_cover_every_arm_condition_and_fraction(study):
    md, rows = study
    assert md.name == "transfer.md" and md.parent.name == "smoke"
    arms = (*tr.ARMS, f"{tr.FINE_TUNED} - {tr.MPM_ALONE}")
    expected = {(f"{a}, {c}, fraction {f:g}", m) for a in arms for c in CONDITIONS for f in SMOKE_FRACTIONS
                for m in ("height_mm", "V_l", "F_kn")}
    expected |= {(f"Training records, fraction {f:g}", "train_records") for f in SMOKE_FRACTIONS}
    assert set(rows) == expected
    for key in expected:
        assert np.isfinite(float(rows[key]["ours"])) and rows[key]["n"] == "1", key
    for c in CONDITIONS:  # the paired row is the difference of the two arms' rows (one seed)
        for m in ("height_mm", "V_l", "F_kn"):
            alone, ft = (float(rows[(f"{a}, {c}, fraction 0.25", m)]["ours"]) for a in tr.ARMS)
            assert float(rows[(f"{tr.FINE_TUNED} - {tr.MPM_ALONE}, {c}, fraction 0.25", m)]["ours"]) == pytest.approx(
                ft - alone, abs=1e-9)
    # 3 materials x 12 records; each fold trains on the other 24 valid records
    assert float(rows[("Training records, fraction 1", "train_records")]["ours"]) == 24.0
    assert float(rows[("Training records, fraction 0.25", "train_records")]["ours"]) == 6.0
    prov = lb.read_provenance(md)
    assert set(prov["datasets"]) == {"mpm", "tiles"} and prov["mpm_collection"]["partial"] is None
    layout = prov["config"]["transfer"]["layout"]
    assert layout["pre_height_m_shape"] == [33, 25] and layout["action_shape"] == [8]
    assert layout["outcome_shape"] == [4] and layout["mpm"]["records"] == 36
    assert prov["config"]["transfer"]["fractions"] == list(SMOKE_FRACTIONS)
    assert "PARTIAL" not in md.read_text()


def test_mpm_alone_at_fraction_one_is_table4(study, mpm_path):
    """table4 in the same root reads the folds the study trained: its rows are the MPM-alone fraction 1.0
    rows exactly (test_mpm_alone_at_fraction_one_equals_table4_run_apart trains table4 apart, slow)."""
    md, rows = study
    (t4,) = runner.run("table4", scale="smoke", progress=False, root=md.parents[1], stores={"mpm": mpm_path})
    t4 = _csv(t4)
    for c in CONDITIONS:
        for m in ("height_mm", "V_l", "F_kn"):
            assert float(rows[(f"{tr.MPM_ALONE}, {c}, fraction 1", m)]["ours"]) == float(t4[(c, m)]["ours"]), (c, m)
            assert float(rows[(f"{tr.MPM_ALONE}, {c}, fraction 1", m)]["paper"]) == float(t4[(c, m)]["paper"])


@pytest.mark.slow
def test_mpm_alone_at_fraction_one_equals_table4_run_apart(study, mpm_path, tmp_path):
    """table4 trained from nothing in another root gives the MPM-alone fraction 1.0 rows exactly
    (about 15 s of CPU)."""
    _, rows = study
    (t4,) = runner.run("table4", scale="smoke", progress=False, root=tmp_path, stores={"mpm": mpm_path})
    t4 = _csv(t4)
    for c in CONDITIONS:
        for m in ("height_mm", "V_l", "F_kn"):
            assert float(rows[(f"{tr.MPM_ALONE}, {c}, fraction 1", m)]["ours"]) == float(t4[(c, m)]["ours"]), (c, m)


def test_subsets_are_nested_seeded_and_whole_at_one():
    records = np.arange(100, 160)
    prev = set()
    for f in tr.FRACTIONS:
        sub = tr.nested_subset(records, f, seed=0, held_out=1400)
        assert len(sub) == int(np.ceil(f * 60)) and np.all(np.diff(sub) > 0) and set(sub) <= set(records)
        assert prev <= set(sub)
        prev = set(sub)
    assert np.array_equal(tr.nested_subset(records[::-1], 1.0, 0, 1400), records[::-1])  # fold order kept
    a, b = tr.nested_subset(records, 0.25, 0, 1400), tr.nested_subset(records, 0.25, 0, 1400)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, tr.nested_subset(records, 0.25, 1, 1400))
    assert not np.array_equal(a, tr.nested_subset(records, 0.25, 0, 1475))
    assert len(tr.nested_subset(records, 0.001, 0, 1400)) == 1


def test_fine_tuning_is_deterministic_by_seed(mpm_path, tmp_path_factory):
    """One fold at fraction 0.25 fine-tuned twice per seed: the same errors bit for bit for one seed,
    other errors for another; the pretrained model itself is left unchanged."""
    ctx = RunContext(root=tmp_path_factory.getbasetemp() / "bench", progress=False, store_paths={"mpm": mpm_path})
    store = Store.open(mpm_path)
    idx = store.index()
    fold = material_folds(idx)[0]
    held = fold.test[mpm.target_mask(idx.loc[fold.test])]
    pretrained, _ = tr.pretrained_local(ctx, 0)
    before = {k: v.clone() for k, v in pretrained.state_dict().items()}

    def errors(seed):
        sub = tr.nested_subset(fold.train, 0.25, seed, fold.held_out)
        models = train_fold(store, sub, seed, epoch_scale=0.02, pretrained=pretrained)
        return pd.concat([mpm.target_errors(models[c], store, held, w).assign(condition=c) for c, w in CONDITIONS.items()])

    a, b, other = errors(0), errors(0), errors(1)
    assert a.equals(b)
    assert not a["V_l"].equals(other["V_l"])
    assert all(torch.equal(v, pretrained.state_dict()[k]) for k, v in before.items())


def test_fine_tuning_starts_from_the_pretrained_prior_with_the_mpm_outcome_scales(tmp_path_factory):
    """With no stage-one epoch the fine-tuned prior is the MiniSlope prior's weights exactly, its
    outcome normalisation replaced by the MPM protocol's fixed scales (mean 0)."""
    ctx = RunContext(root=tmp_path_factory.getbasetemp() / "bench", progress=False)
    pretrained, _ = tr.pretrained_local(ctx, 0)
    data = TensorData({"x": torch.zeros(2)})
    cfg = TrainConfig(**{**MPM_TRAIN, "local_epochs": 0})
    tuned = fine_tune_local(pretrained, data, cfg)
    weights = {k: v for k, v in pretrained.state_dict().items() if "outcome_" not in k}
    assert weights and all(torch.equal(v, tuned.state_dict()[k]) for k, v in weights.items())
    assert torch.equal(tuned.prior.outcome_mean, torch.zeros(4))
    assert torch.allclose(tuned.prior.outcome_scale, torch.tensor(MPM_TRAIN["outcome_scales"]))
    assert not torch.allclose(pretrained.prior.outcome_scale, tuned.prior.outcome_scale)  # MiniSlope's own stats


@pytest.mark.parametrize("fractions", [(0.0,), (1.5,), ("half",), ()])
def test_a_bad_fraction_is_a_one_line_error_before_any_work(fractions, tmp_path):
    ctx = RunContext(root=tmp_path, progress=False, store_paths={"mpm": tmp_path / "none.zarr"})
    with pytest.raises(ConfigError) as e:
        tr.transfer_study(ctx, fractions)
    assert len(str(e.value).splitlines()) == 1 and "(0, 1]" in str(e.value)
    assert not any(tmp_path.iterdir())


def test_a_missing_mpm_store_is_a_one_line_error(tmp_path, capsys):
    """`pbbench run transfer --mpm-store MISSING`: exit 2, one line naming the store and the fix, before
    any MiniSlope data is made (in-process: a subprocess costs 5 s of torch import)."""
    from pbbench import cli

    assert cli.main(["run", "transfer", "--mpm-store", str(tmp_path / "no.zarr"), "--no-progress"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "no.zarr: no MPM store" in line and "pbbench run transfer" in line and "pbdata generate mpm" in line
    assert list(tmp_path.iterdir()) == []


def test_a_partial_mpm_store_is_marked_and_kept_out_of_leaderboards(tmp_path, monkeypatch):
    """On a partial collection at paper scale the table goes under runs/paper/ marked PARTIAL, never to
    leaderboards/ (the fold work stubbed: no training, no MiniSlope data)."""
    path = mpm_store(tmp_path / "partial.zarr", planned_units=8, units_done=6)
    frame = pd.DataFrame([{"condition": c, "material_group": g, "source": "mpm-10m-a", "scenario": "sequential",
                           "scene_seed": 0, "collection": "initial", "height_mm": 1.0, "V_l": 2.0, "F_kn": 3.0}
                          for c in CONDITIONS for g in MPM_GROUPS])

    def stub(ctx, fractions):
        errors = {(a, f): {0: frame} for a in tr.ARMS for f in fractions}
        return errors, {"datasets": {"mpm": "x"}, "layout": {}, "pretrained": {}, "train_records": {f: [1.0] for f in fractions}}

    monkeypatch.setattr(tr, "collect_errors", stub)
    monkeypatch.setattr(lb, "LEADERBOARDS", tmp_path / "leaderboards")
    monkeypatch.setattr(lb, "RUNS", tmp_path / "runs")
    (md,) = runner.run("transfer", scale="paper", seeds=1, progress=False, stores={"mpm": path})
    assert md == tmp_path / "runs" / "paper" / "transfer.md"
    assert "PARTIAL collection (6 of 8 units)" in md.read_text()
    assert not (tmp_path / "leaderboards").exists()


@pytest.mark.slow
def test_table1_checkpoint_and_local_only_pretraining_agree(tmp_path):
    """The pretrained prior is table1's Local checkpoint when table1 ran, else the Local prior trained
    alone: the same weights either way (about 12 s of CPU: table1's four models train at smoke scale)."""
    alone, source = tr.pretrained_local(RunContext(root=tmp_path / "a", progress=False), 0)
    assert source == "trained here (local only)"
    ctx = RunContext(root=tmp_path / "b", progress=False)
    ctx.trained(tr.PRETRAIN_PANEL, tr.PRETRAIN_SPLIT, 0, window=tr.PRETRAIN_WINDOW)  # table1's models and key
    assert tr.table1_local_path(ctx, 0).exists()
    loaded, source = tr.pretrained_local(ctx, 0)
    assert source == "table1 checkpoint"
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in alone.state_dict().items())


@pytest.mark.slow
def test_transfer_at_the_registered_fractions(mpm_path, tmp_path):
    (md,) = runner.run("transfer", scale="smoke", progress=False, root=tmp_path, stores={"mpm": mpm_path})
    rows = _csv(md)
    for f in tr.FRACTIONS:
        for a in tr.ARMS:
            assert np.isfinite(float(rows[(f"{a}, Recent three, fraction {f:g}", "height_mm")]["ours"]))
