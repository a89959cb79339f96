"""MPM tables end to end on a small schema-valid store, and the paper's recorded checks
(App. C.2): reloaded checkpoints reproduce predictions; future and out-of-window outcomes change
no prediction; at the fourth scoop H_first == H_recent, so each checkpoint predicts identically."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from conftest import HIDDEN, MPM_GROUPS, mpm_episode, mpm_store

from pbbench import runner
from pbbench.context import RunContext
from pbbench.data import to_torch
from pbbench.errors import RunError
from pbbench.protocols import mpm
from pbbench.train.mpm import CONDITIONS, K, train_fold
from pbdata.dataset import TransitionView
from pbdata.errors import StoreError
from pbdata.schema import Episode, Record
from pbdata.store import Store


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


@pytest.mark.parametrize("name", ["table4", "table7", "table8", "table9"])
def test_mpm_tables_end_to_end(mpm_path, root, name):
    md = runner.run(name, scale="smoke", progress=False, root=root, stores={"mpm": mpm_path})[0]
    rows = {(r["group"], r["metric"]): r for r in csv.DictReader(open(md.with_suffix(".csv")))}
    conditions = {"table9": ("Local", "In-view history", "Recent three")}.get(
        name, ("Local", "Fixed first three", "Recent three"))
    if name == "table7":
        conditions = tuple(f"{g} {c}" for g in MPM_GROUPS for c in CONDITIONS) + ("Local - Recent three",)
    for c in conditions:
        for m in ("height_mm", "V_l", "F_kn"):
            assert np.isfinite(float(rows[(c, m)]["ours"])), (c, m)
    assert '"mpm"' in md.read_text() and '"mpm_collection"' in md.read_text()
    if name == "table7":  # the per-material bar figure comes with it
        from PIL import Image

        png = root / "smoke" / "figures" / "fig_mpm_materials.png"
        assert png.stat().st_size > 10_000 and Image.open(png).size[0] > 800
        assert "table7" in (root / "smoke" / "figures" / "fig_mpm_materials.txt").read_text()


def test_missing_mpm_store_is_a_one_line_error(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run", "table4", "--mpm-store", str(tmp_path / "no.zarr")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no MPM store" in lines[0] and "pbdata generate mpm" in lines[0]
    readers = "table4, table7, table8, table9 and transfer"  # every name whose `--list` line names mpm
    assert f"({readers} reads it)" in lines[0]
    with pytest.raises(RunError) as e:  # no --mpm-store: the default path, likewise
        RunContext(root=tmp_path, progress=False).mpm_store()
    assert len(str(e.value).splitlines()) == 1 and f"no MPM store ({readers} read it)" in str(e.value)


def _pbbench(*args, runs):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "pbbench.cli", *args], capture_output=True, text=True,
                          env=os.environ | {"PBBENCH_RUNS": str(runs)})


def test_a_store_of_another_generator_is_refused(tmp_path):
    """table4 on a MiniSlope store is one line naming both generators and the fix, exit 2, nothing written."""
    rng = np.random.default_rng(0)
    path = tmp_path / "rollout.zarr"
    with Store.create(path, generator="minislope/rollout", config={}, hidden_fields=HIDDEN) as s:
        s.append([mpm_episode(rng, 0, 1400, "mpm-10m-a", "initial")])
    runs = tmp_path / "runs"
    for name in ("table4", "table7", "table8", "table9"):
        r = _pbbench("run", name, "--mpm-store", str(path), "--no-progress", runs=runs)
        assert r.returncode == 2
        (line,) = r.stderr.strip().splitlines()
        assert "generator 'minislope/rollout', not mpm/*" in line and "pbdata generate mpm" in line
    assert not runs.exists()
    with pytest.raises(StoreError, match="not mpm/"):
        mpm.target_errors(None, Store.open(path), np.arange(1), "recent")


def test_a_partial_mpm_store_is_scored_under_runs_never_in_leaderboards(tmp_path, monkeypatch):
    """A partial MPM collection (a GPU window's) is scored at paper scale, but its table goes under
    runs/paper/ marked partial, never to leaderboards/ (fold errors stubbed: no training)."""
    import pandas as pd

    from pbbench import leaderboard as lb
    from pbbench.tables import mpm as mpm_tables

    path = mpm_store(tmp_path / "partial.zarr", planned_units=8, units_done=6)
    errors = pd.DataFrame([{"condition": c, "material_group": g, "source": "mpm-10m-a", "scenario": "sequential",
                            "scene_seed": 0, "collection": "initial", "height_mm": 1.0, "V_l": 2.0, "F_kn": 3.0}
                           for c in CONDITIONS for g in MPM_GROUPS])
    monkeypatch.setattr(mpm_tables, "fold_errors", lambda ctx: {0: errors})
    monkeypatch.setattr(lb, "LEADERBOARDS", tmp_path / "leaderboards")
    monkeypatch.setattr(lb, "RUNS", tmp_path / "runs")
    (md,) = runner.run("table4", scale="paper", seeds=1, progress=False, stores={"mpm": path})
    assert md == tmp_path / "runs" / "paper" / "table4.md"
    assert "PARTIAL collection (6 of 8 units)" in md.read_text() and "partial store: 36 records" in md.read_text()
    assert not (tmp_path / "leaderboards").exists()


@pytest.fixture(scope="module")
def fold_models(mpm_path, tmp_path_factory):
    store = Store.open(mpm_path)
    idx = store.index()
    train = idx.index[idx["material_group"] != 1400].to_numpy()
    out = tmp_path_factory.mktemp("ckpt")
    return store, train_fold(store, train, seed=0, epoch_scale=0.02, out_dir=out), out


def test_reloaded_fold_checkpoints_reproduce_predictions(fold_models):
    from pbbench.train import load_checkpoint

    store, models, out = fold_models
    idx = store.index()
    held = idx.index[(idx["material_group"] == 1400) & mpm.target_mask(idx)].to_numpy()
    for label, window in CONDITIONS.items():
        again, _ = load_checkpoint(out / label.replace(" ", "_") / "seed0" / "model.pt")
        a = mpm.target_errors(models[label], store, held, window)
        b = mpm.target_errors(again, store, held, window)
        assert a.equals(b)


def _predict(model, store, records, window):
    b = to_torch(TransitionView(store, records, window=window, k=K).batch(np.arange(len(records))))
    with torch.no_grad():
        return model.predict_batch(b)


def test_fourth_scoop_first_and_recent_windows_coincide(fold_models):
    store, models, _ = fold_models
    idx = store.index()
    fourth = idx.index[idx["scoop_index"] == 4].to_numpy()
    for label in ("Fixed first three", "Recent three"):
        a, b = _predict(models[label], store, fourth, "first"), _predict(models[label], store, fourth, "recent")
        assert torch.equal(a.delta_m, b.delta_m) and torch.equal(a.outcome, b.outcome)
    fifth = idx.index[idx["scoop_index"] == 5].to_numpy()  # from the fifth scoop on they differ
    a, b = _predict(models["Recent three"], store, fifth, "first"), _predict(models["Recent three"], store, fifth, "recent")
    assert not torch.equal(a.outcome, b.outcome)


def test_future_and_out_of_window_outcomes_change_no_prediction(fold_models, mpm_path, tmp_path):
    """Perturb the outcomes of the target itself, later scoops and scoop 1 (outside the recent
    window of scoop 5): Recent three's predictions at scoop 5 do not move."""
    store, models, _ = fold_models
    idx = store.index()
    target = idx.index[idx["scoop_index"] == 5].to_numpy()
    before = _predict(models["Recent three"], store, target, "recent")
    rng = np.random.default_rng(1)
    eps = []
    for eid in sorted(idx["episode_id"].unique()):
        recs = []
        for r in idx.index[idx["episode_id"] == eid]:
            values = {f: store.read(f, [r])[0] for f in store.fields}
            if values["scoop_index"] in (1, 5, 6):
                values["outcome"] = (values["outcome"] + rng.random(4).astype(np.float32) * 5).astype(np.float32)
            recs.append(Record(values, {k: store.read_hidden(k, [r])[0] for k in store.hidden_fields}))
        eps.append(Episode(recs))
    path = tmp_path / "perturbed.zarr"
    with Store.create(path, generator="mpm/test", config={"scale": "test"}, hidden_fields=HIDDEN) as s:
        s.append(eps)
    after = _predict(models["Recent three"], Store.open(path), target, "recent")
    assert torch.equal(before.delta_m, after.delta_m) and torch.equal(before.outcome, after.outcome)
