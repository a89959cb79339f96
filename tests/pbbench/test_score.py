"""Predictions as data: exported targets, prediction files, `pbbench score` on table1 at smoke scale;
the Local model's exported predictions give table1's own row; bad keys are one-line errors."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import drop_first, foreign_hash_at, repeat_last, swap_first_two

from pbbench import predictions as pr
from pbbench import runner, score
from pbbench.context import RunContext
from pbbench.errors import DataError, RunError


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """table1 at smoke scale in the session's shared root (test_runner.py's: its models train once),
    its targets exported and the Local model's predictions over them."""
    root = tmp_path_factory.getbasetemp() / "bench"
    (md,) = runner.run("table1", scale="smoke", progress=False, root=root)
    ctx = RunContext(root=root, progress=False)
    out = tmp_path_factory.mktemp("predictions")
    pr.export_targets("table1", out / "targets", ctx)
    local = score.export_predictions("table1", out / "targets", "local", 0, out / "local.npz", ctx)
    with open(md.with_suffix(".csv")) as f:
        table = {(r["group"], r["metric"]): float(r["ours"]) for r in csv.DictReader(f)}
    return {"root": root, "ctx": ctx, "targets": out / "targets", "local": local, "table": table}


def _rewrite(bench, path, edit, only=("onestep",)):
    """A copy of the Local predictions (sets ``only``) with ``edit`` applied to the onestep set's arrays."""
    model, sets = pr.read_predictions(bench["local"])
    sets = {k: v for k, v in sets.items() if k in only}
    sets["onestep"] = edit(dict(sets["onestep"]))
    return pr.write_predictions(path, sets, model="edited")


def test_local_predictions_reproduce_table1(bench):
    """Local's predictions written over the exported targets score table1's J1, J1:5 and regret to 1e-6."""
    model, per_file, missing = score.score_files("table1", [bench["local"]], bench["ctx"])
    assert missing == [] and len(per_file) == 1
    for metric in ("J1", "J1:5", "regret", "top1", "pairwise", "J_within"):
        assert per_file[0][metric] == pytest.approx(bench["table"][("Local", metric)], abs=1e-6), metric
    assert {"height_mm", "V_m3", "F_kn", "q_m3", "R_m3"} <= set(per_file[0])


def test_exported_targets_hold_inputs_and_keys_but_no_labels(bench):
    """Every set's file has the keys and inputs of its protocol, and no target or candidate outcome."""
    manifest, arrays = pr.read_targets(bench["targets"])
    assert set(manifest["sets"]) == {"onestep", "rollout", "decision"}
    ctx = bench["ctx"]
    for name, a in arrays.items():
        assert not set(a) & set(pr.LABEL_KEYS)
        panel = manifest["sets"][name]["store"]["panel"]
        assert set(a["store_hash"].tolist()) == {ctx.store(panel).content_hash}
        assert manifest["sets"][name]["rows"] == len(a["record"])
    assert arrays["onestep"]["height_m"].shape == (len(arrays["onestep"]["record"]), 33, 25)
    assert arrays["onestep"]["hist_deformation_m"].shape[1] == 3
    e = len(arrays["rollout"]["record"])
    assert arrays["rollout"]["action"].shape == (e, 5, 8) and arrays["rollout"]["step_record"].shape == (e, 5)
    assert (arrays["rollout"]["step_record"][:, 0] == arrays["rollout"]["record"]).all()
    assert arrays["decision"]["candidate_action"].shape[1:] == (7, 8)
    train = manifest["sets"]["onestep"]["train"]["records"]["train"]
    assert train == ctx.records("tiles", "train").tolist()
    with pytest.raises(RunError, match="already holds exported targets"):
        pr.export_targets("table1", bench["targets"], ctx)


def test_two_seeds_make_a_t_interval_and_a_missing_set_is_left_out(bench, tmp_path):
    """Two files are two seeds (n = 2, the leaderboard's t interval); a file answering only the
    one-step set scores J1 and says J1:5 and regret were not predicted."""
    one = _rewrite(bench, tmp_path / "a.npz", lambda s: s)
    shifted = _rewrite(bench, tmp_path / "b.npz", lambda s: s | {"delta_m": s["delta_m"] + 0.01})
    rows, text = score.score("table1", [one, shifted], bench["ctx"], label="mine")
    j1 = next(r for r in rows if r.metric == "J1")
    assert j1.values[0] == pytest.approx(bench["table"][("Local", "J1")], abs=1e-6)
    assert j1.values[1] != j1.values[0] and j1.summary()["n"] == 2
    assert j1.summary()["interval"] == "t over 2 seeds (df 1)"
    assert {r.metric for r in rows} == {m for m, s, _ in score.TABLE_METRICS["table1"] if s == "onestep"}
    assert "Not predicted (their metrics are left out): rollout, decision." in text
    assert "| **mine** | J1 |" in text and "| Local | J1 |" in text


def _unknown(s):
    r = s["record"].copy()
    r[3] = -1
    return s | {"record": r}


@pytest.mark.parametrize("edit, message", [
    (swap_first_two, r"key \(store {h}, record {r1}\) is out of order at row 0"),
    (drop_first, r"key \(store {h}, record {r0}\) is missing"),
    (repeat_last, r"key \(store {h}, record {rl}\) appears twice"),
    (foreign_hash_at(2), r"key \(store ffffffffffffffff, record {r2}\) is of another store"),
    (_unknown, r"key \(store {h}, record -1\) is not a target of onestep"),
], ids=["shuffled", "missing", "duplicated", "foreign-hash", "not-a-target"])
def test_bad_keys_are_one_line_errors_naming_the_first_bad_key(bench, tmp_path, edit, message):
    """Shuffled, missing, duplicated, foreign-hash or unknown keys: a DataError naming the first bad key."""
    _, sets = pr.read_predictions(bench["local"])
    rec, h = sets["onestep"]["record"], sets["onestep"]["store_hash"][0][:16]
    bad = _rewrite(bench, tmp_path / "bad.npz", edit)
    with pytest.raises(DataError) as e:
        score.score_files("table1", [bad], bench["ctx"])
    assert len(str(e.value).splitlines()) == 1
    assert e.match(message.format(h=h, r0=rec[0], r1=rec[1], r2=rec[2], rl=rec[-1]))


def test_score_cli_exits_2_with_one_line(bench, tmp_path):
    """`pbbench score` on a file with a missing key: one stderr line, exit 2 (docs/predictions.md runs the
    successful commands)."""
    bad = _rewrite(bench, tmp_path / "bad.npz", drop_first)
    env = os.environ | {"PBBENCH_RUNS": str(bench["root"])}
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "score", "table1", str(bad)], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("pbbench: error: ") and "is missing" in r.stderr


def _record_at(bench, i):
    return int(pr.read_predictions(bench["local"])[1]["onestep"]["record"][i])


def test_prediction_file_format_errors(bench, tmp_path):
    """A file of another format, a wrong shape or a NaN is a one-line error naming the entry."""
    path = tmp_path / "plain.npz"
    np.savez(path, **{"onestep/record": np.arange(3)})
    with pytest.raises(DataError, match="format '', not 'pilebelief-predictions/1'"):
        score.score_files("table1", [path], bench["ctx"])
    wrong = _rewrite(bench, tmp_path / "shape.npz", lambda s: s | {"outcome": s["outcome"][:, :3]})
    with pytest.raises(DataError, match=r"onestep/outcome has shape \[\d+, 3\], expected \[\d+, 4\]"):
        score.score_files("table1", [wrong], bench["ctx"])
    nan = _rewrite(bench, tmp_path / "nan.npz", lambda s: s | {"delta_m": np.where(
        np.arange(len(s["record"]))[:, None, None] == 4, np.nan, s["delta_m"])})
    with pytest.raises(DataError, match=rf"record {_record_at(bench, 4)}\) is not finite"):
        score.score_files("table1", [nan], bench["ctx"])
    with pytest.raises(DataError, match="already exists"):
        _rewrite(bench, wrong, lambda s: s)
    with pytest.raises(RunError, match="not a table scored from predictions"):
        score.score_files("fig-persistence", [bench["local"]], bench["ctx"])


def test_manifest_is_json_with_the_prediction_fields(bench):
    """The manifest names the prediction format and, per set, the arrays to predict with their shapes."""
    m = json.loads((bench["targets"] / "manifest.json").read_text())
    assert m["prediction_format"] == pr.PREDICTIONS_FORMAT and m["table"] == "table1" and m["scale"] == "smoke"
    assert m["sets"]["onestep"]["predict"]["delta_m"][0] == [33, 25]
    assert m["sets"]["rollout"]["predict"]["outcome"][0] == [5, 4]
    assert m["sets"]["decision"]["predict"]["score"][0] == [7]


def test_one_file_scores_every_table_of_its_sets(bench):
    """table1's file also scores table2 (its one-step set), fig-rollout and fig-decision with table1's values."""
    t = bench["table"]
    (per,) = score.score_files("table2", [bench["local"]], bench["ctx"])[1]
    assert per["J"] == pytest.approx(t[("Local", "J1")], abs=1e-6)
    (per,) = score.score_files("fig-rollout", [bench["local"]], bench["ctx"])[1]
    assert per["J_1:5"] == pytest.approx(t[("Local", "J1:5")], abs=1e-6) and len(per) == 5
    (per,) = score.score_files("fig-decision", [bench["local"]], bench["ctx"])[1]
    assert per["regret"] == pytest.approx(t[("Local", "regret")], abs=1e-6)
