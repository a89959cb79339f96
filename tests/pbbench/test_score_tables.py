"""`pbbench score` beyond table1: table3 and table6 on their panels, the MPM tables (4, 7, 8, 9) on a
small schema-valid MPM store, table5 on rendered scans. Each in-repo model's exported predictions
score its own table row to 1e-6; bad keys of the new sets are one-line errors naming the first bad key."""

import csv

import numpy as np
import pytest
from conftest import (
    MPM_GROUPS,
    dated_segments_store,
    drop_first,
    foreign_hash_at,
    mpm_store,
    repeat_last,
    swap_first_two,
)

from pbbench import predictions as pr
from pbbench import runner, score
from pbbench.context import RunContext
from pbbench.errors import DataError, RunError
from pbdata.store import Store


def _table(md):
    with open(md.with_suffix(".csv")) as f:
        return {(r["group"], r["metric"]): float(r["ours"]) for r in csv.DictReader(f)}


def _export(ctx, table, out, models):
    pr.export_targets(table, out / "targets", ctx)
    return {m: score.export_predictions(table, out / "targets", m, 0, out / f"{m}.npz", ctx) for m in models}


@pytest.fixture(scope="module")
def minislope_runs(tmp_path_factory):
    """table3 and table6 at smoke scale (their panels, models and arms: ~7 s of CPU), each table's
    targets and the in-repo predictions over them."""
    root = tmp_path_factory.mktemp("bench36")
    out = {}
    for table, models in (("table3", ("pilebelief",)), ("table6", ("history", "height"))):
        (md,) = runner.run(table, scale="smoke", progress=False, root=root)
        ctx = RunContext(root=root, progress=False)
        out[table] = {"ctx": ctx, "table": _table(md), "files": _export(ctx, table, root / f"{table}-export", models)}
    return out


def test_table3_pilebelief_predictions_reproduce_its_row(minislope_runs):
    """The revisit-trained PileBelief's exported predictions score table3's correct-memory row at both gaps."""
    r = minislope_runs["table3"]
    model, (per,), missing = score.score_files("table3", [r["files"]["pilebelief"]], r["ctx"])
    assert missing == [] and model == "PileBelief (correct memory) (exported, seed 0)"
    for metric in ("height_mm_gap1", "height_mm_gap20"):
        assert per[metric] == pytest.approx(r["table"][("PileBelief (correct memory)", metric)], abs=1e-6), metric


@pytest.mark.parametrize("arm, label", [("history", "+ completed history"), ("height", "Height")])
def test_table6_arm_predictions_reproduce_its_row(minislope_runs, arm, label):
    """An ablation arm trained alone for export has the weights it has among the six: its row to 1e-6."""
    from pbbench.models.ablation import ARM_LABELS

    assert ARM_LABELS[arm] == label
    r = minislope_runs["table6"]
    (per,) = score.score_files("table6", [r["files"][arm]], r["ctx"])[1]
    for metric in ("J", "height_mm", "V_m3", "F_kn"):
        assert per[metric] == pytest.approx(r["table"][(label, metric)], abs=1e-6), metric


@pytest.fixture(scope="module")
def mpm_run(tmp_path_factory, monkeypatch_module):
    """conftest.py's ``mpm_store`` (three materials, a 10 m and a 15 m segment each; ~13 s of CPU to
    train the folds), table4, 7, 8, 9 run on it, table4's targets and the Local and Recent three
    predictions, exported from the folds' checkpoints (training is stubbed to fail while exporting)."""
    base = tmp_path_factory.mktemp("mpm-score")
    path = mpm_store(base / "mpm.zarr")
    root = base / "runs"
    tables = {t: _table(runner.run(t, scale="smoke", progress=False, root=root, stores={"mpm": path})[0])
              for t in ("table4", "table7", "table8", "table9")}
    ctx = RunContext(root=root, progress=False, store_paths={"mpm": path})

    def no_training(*a, **k):
        raise AssertionError("export-predictions retrained a fold whose checkpoint table4 saved")

    monkeypatch_module.setattr(score, "train_fold", no_training)
    files = _export(ctx, "table4", base, ("local", "pilebelief"))
    monkeypatch_module.undo()
    return {"ctx": ctx, "tables": tables, "files": files, "path": path}


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


@pytest.mark.parametrize("table", ["table4", "table8", "table9"])
@pytest.mark.parametrize("model, row", [("local", "Local"), ("pilebelief", "Recent three")])
def test_mpm_fold_predictions_reproduce_the_mpm_rows(mpm_run, table, model, row):
    """table4's targets, predicted by each fold's model, score table4 (all), table8 (added) and table9
    (15 m) rows of Local and Recent three to 1e-6 from one file."""
    (per,) = score.score_files(table, [mpm_run["files"][model]], mpm_run["ctx"])[1]
    assert set(per) == {"height_mm", "V_l", "F_kn"}
    for metric, v in per.items():
        assert v == pytest.approx(mpm_run["tables"][table][(row, metric)], abs=1e-6), (table, metric)


def test_table7_is_scored_per_material_beside_the_committed_rows(mpm_run):
    """table7: one row per held-out material group and metric, each printed above that group's committed rows."""
    rows, text = score.score("table7", [mpm_run["files"]["pilebelief"]], mpm_run["ctx"], label="mine")
    committed = mpm_run["tables"]["table7"]
    assert {(r.group, r.metric) for r in rows} == {(f"{g} mine", m) for g in MPM_GROUPS
                                                   for m in ("height_mm", "V_l", "F_kn")}
    for r in rows:
        g = r.group.split(" ")[0]
        assert r.values[0] == pytest.approx(committed[(f"{g} Recent three", r.metric)], abs=1e-6)
    block = text.split("| **1400 mine** | V_l |")[1].split("| **")[0]
    assert "| 1400 Local | V_l |" in block and "1625" not in block


def test_mpm_targets_name_each_targets_fold(mpm_run):
    """Every MPM target carries the material group its model is trained without; the manifest lists each
    fold's training records, none of them of the held-out group."""
    manifest, arrays = pr.read_targets(mpm_run["files"]["local"].parent / "targets")
    a = arrays["mpm"]
    idx = Store.open(mpm_run["path"]).index()
    np.testing.assert_array_equal(a["heldout_group"], idx.loc[a["record"], "material_group"].to_numpy())
    assert (idx.loc[a["record"], "scoop_index"] >= 5).all() and not set(a) & set(pr.LABEL_KEYS)
    folds = manifest["sets"]["mpm"]["train"]["records"]
    assert set(folds) == {f"fold{g}" for g in MPM_GROUPS}
    for g in MPM_GROUPS:
        assert g not in set(idx.loc[folds[f"fold{g}"], "material_group"])


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """Six segments rendered as scans and imported (2 train, 2 dev, 2 held out), table5 at smoke scale
    (~3 s of CPU), its targets and Local's and PileBelief's predictions (retrained: table5 keeps no weights)."""
    from pbdata import cli as pbdata_cli

    base = tmp_path_factory.mktemp("real-score")
    dated_segments_store(base / "s.zarr")
    scans, data = base / "scans", base / "real.zarr"
    assert pbdata_cli.main(["render-scans", str(base / "s.zarr"), "--out", str(scans), "--angular-step-deg", "1.0",
                            "--no-progress"]) == 0
    assert pbdata_cli.main(["import-scans", str(scans), "--out", str(data), "--split-segments", "2:2:2",
                            "--no-progress"]) == 0
    root = base / "runs"
    (md,) = runner.run("table5", scale="smoke", stores={"scans": data}, root=root, progress=False)
    ctx = RunContext(root=root, progress=False, store_paths={"scans": data})
    return {"ctx": ctx, "table": _table(md), "files": _export(ctx, "table5", base, ("local", "pilebelief"))}


@pytest.mark.parametrize("model, row", [("local", "Local"), ("pilebelief", "PileBelief")])
def test_table5_predictions_reproduce_its_rows(real_run, model, row):
    """Local and PileBelief, trained and dev-selected as table5 does, score its held-out rows to 1e-6."""
    (per,) = score.score_files("table5", [real_run["files"][model]], real_run["ctx"])[1]
    assert set(per) == {"height_mm", "volume_m3", "J_real"}
    for metric, v in per.items():
        assert v == pytest.approx(real_run["table"][(row, metric)], abs=1e-6), metric


def test_real_targets_hold_the_real_data_interface(real_run):
    """The scan targets are the held-out split through the interface: no actions, history over the current crop."""
    _, arrays = pr.read_targets(real_run["files"]["local"].parent / "targets")
    a = arrays["real"]
    assert not a["action"].any() and not a["hist_action"].any()
    present = a["hist_mask"]
    np.testing.assert_array_equal(a["hist_transform"][present],
                                  np.broadcast_to(a["transform"][:, None], present.shape + (3,))[present])


@pytest.mark.parametrize("edit, message", [
    (swap_first_two, r"key \(store {h}, record {r1}\) is out of order at row 0"),
    (drop_first, r"key \(store {h}, record {r0}\) is missing"),
    (repeat_last, r"key \(store {h}, record {rl}\) appears twice"),
    (foreign_hash_at(1), r"key \(store ffffffffffffffff, record {r1}\) is of another store"),
], ids=["shuffled", "missing", "duplicated", "foreign-hash"])
@pytest.mark.parametrize("run, table, name", [("mpm_run", "table4", "mpm"), ("real_run", "table5", "real")])
def test_bad_keys_of_the_new_sets_name_the_first_bad_key(request, tmp_path, run, table, name, edit, message):
    """Shuffled, missing, duplicated or foreign-hash keys of the MPM and scan sets: one line naming the first."""
    r = request.getfixturevalue(run)
    _, sets = pr.read_predictions(r["files"]["local"])
    rec, h = sets[name]["record"], sets[name]["store_hash"][0][:16]
    bad = pr.write_predictions(tmp_path / "bad.npz", {name: edit(dict(sets[name]))}, model="edited")
    with pytest.raises(DataError) as e:
        score.score_files(table, [bad], r["ctx"])
    assert len(str(e.value).splitlines()) == 1 and f"[{name}]" in str(e.value)
    assert e.match(message.format(h=h, r0=rec[0], r1=rec[1], rl=rec[-1]))


def test_tables_without_predictions_name_the_scorable_ones(minislope_runs, tmp_path):
    """fig-persistence and closed-loop are no prediction targets: one line naming them and the scorable
    tables; export-predictions names the in-repo models of a table."""
    ctx = minislope_runs["table3"]["ctx"]
    for table in ("fig-persistence", "closed-loop"):
        with pytest.raises(RunError) as e:
            pr.export_targets(table, tmp_path / table, ctx)
        assert len(str(e.value).splitlines()) == 1 and str(e.value).startswith(f"'{table}': not a table scored")
        assert "table1, table2, table3, table6" in str(e.value) and "table4, table5, table7, table8, table9" in str(e.value)
    with pytest.raises(RunError, match="--model local: not an in-repo model of table3; one of pilebelief"):
        score.export_predictions("table3", tmp_path, "local", 0, tmp_path / "x.npz", ctx)


def test_table5_report_prints_values_not_the_difference_rows(real_run):
    """table5's report shows each condition's J_real beside ours, never the `X - PileBelief` differences."""
    _, text = score.score("table5", [real_run["files"]["pilebelief"]], real_run["ctx"], label="mine")
    assert "| **mine** | J_real |" in text and "| Local | J_real |" in text and "| PileBelief | J_real |" in text
    assert " - PileBelief |" not in text
