"""pbdata.ops and its CLI: select, merge, export, stats."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from conftest import HIDDEN, make_episode, scene_seed_store

from pbdata import ops, ops_perf
from pbdata.cli import main
from pbdata.dataset import TransitionView
from pbdata.schema import OUTCOME_NAMES
from pbdata.store import Store


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Store:
    return scene_seed_store(tmp_path_factory.mktemp("ops"))


def _small(path, first_id: int, seed: int, n_eps: int = 3) -> Store:
    rng = np.random.default_rng(seed)
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, first_id + e, 4, invalid=(2,) if e == 1 else ()) for e in range(n_eps)])
    return Store.open(path)


def test_select_keeps_history_so_views_match_the_parent(src, tmp_path):
    """Batches of the matched records are the parent's, history windows included."""
    out = ops.select(src.path, tmp_path / "sel.zarr", material_group=[1475], scoop_min=5, scoop_max=6,
                     batch_records=20)
    assert out.validate() == []
    idx, pidx = out.index(), src.index()
    assert set(idx["material_group"]) == {1475} and idx["scoop_index"].max() == 6
    matched = np.flatnonzero(idx["scoop_index"].between(5, 6).to_numpy())
    parent = pidx.reset_index().merge(idx.reset_index(), on=["episode_id", "scoop_index"], suffixes=("_p", ""))
    parent_rows = parent.set_index("record")["record_p"].loc[matched].to_numpy()
    for window in ("recent", "all", "first"):
        a = TransitionView(out, matched, window=window).batch(np.arange(len(matched) - 1))  # one target is invalid
        b = TransitionView(src, parent_rows, window=window).batch(np.arange(len(matched) - 1))
        for key in a:
            if key != "record":
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{window} {key}")
    (step,) = out.meta["provenance"]
    assert step["parents"][0]["content_hash"] == src.content_hash
    assert step["operation"] == "select" and step["arguments"]["material_group"] == [1475]
    assert (out.meta["generator"], out.config) == (src.meta["generator"], src.config)  # reads as its parent's data


def test_select_whole_episodes_keep_their_digests(src, tmp_path):
    """Selected whole episodes carry the parent's digests; batching does not change the hash."""
    a = ops.select(src.path, tmp_path / "a.zarr", source=["src1"])
    b = ops.select(src.path, tmp_path / "b.zarr", source=["src1"], batch_records=9)
    assert a.content_hash == b.content_hash
    starts = src.episode_starts()[:-1]
    keep = np.flatnonzero(src.read("source", starts) == "src1")
    np.testing.assert_array_equal(a.read_digests(), src.read_digests()[keep])


def test_select_split_and_validity(src, tmp_path):
    """--split uses segment_split; --invalid keeps the invalid record's episode up to it."""
    out = ops.select(src.path, tmp_path / "t.zarr", split=["test"])
    names = ops.record_split(src, src.index())
    assert out.n_records == int((names == "test").sum())
    bad = ops.select(src.path, tmp_path / "bad.zarr", valid=False)
    assert bad.n_records == 6 and bad.index()["episode_id"].unique().tolist() == [3]


@pytest.mark.parametrize("argv, message", [
    (["--material-group", "999"], "--material-group 999: not in this store; it holds 1400, 1475, 1550"),
    (["--source", "nowhere"], "--source nowhere: not in this store; it holds src0, src1"),
    (["--split", "nope"], "--split nope: not in this store; it holds dev, test, train"),
    (["--episode", "3", "--scoops", "7:7", "--valid", "--material-group", "1550"], "no record of"),
])
def test_select_bad_input_exits_2_and_writes_nothing(src, tmp_path, capsys, argv, message):
    """Unknown filter values name the valid ones; an empty selection says so."""
    out = tmp_path / "x.zarr"
    assert main(["select", str(src.path), "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, message", [
    (["select", "{src}", "--out", "memory://sel.zarr", "--valid"], "zip and URL stores are read-only"),
    (["select", "{src}", "--out", "{tmp}/sel.zip", "--valid"], "zip and URL stores are read-only"),
    (["merge", "{src}", "{src}", "--out", "memory://m.zarr"], "zip and URL stores are read-only"),
    (["export", "{src}", "--format", "npz", "--out", "memory://t.npz"], "exports are written to local files"),
])
def test_a_url_or_zip_out_is_refused_before_anything_is_written(src, tmp_path, monkeypatch, capsys, argv, message):
    """An --out that names a URL (or, for a store, a zip) is one line, exit 2, and no local folder such as
    "memory:/sel.zarr" (what Path() makes of the URL) appears."""
    monkeypatch.chdir(tmp_path)
    argv = [a.format(src=src.path, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_existing_out_is_refused_without_overwrite(src, tmp_path, capsys):
    """select, merge and export refuse an existing --out (exit 2) and replace it with --overwrite."""
    out = tmp_path / "o.zarr"
    assert main(["select", str(src.path), "--out", str(out), "--episode", "0"]) == 0
    h = Store.open(out).content_hash
    assert main(["select", str(src.path), "--out", str(out), "--episode", "1"]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert Store.open(out).content_hash == h
    assert main(["select", str(src.path), "--out", str(out), "--episode", "1", "--overwrite"]) == 0
    assert Store.open(out).content_hash != h
    assert main(["merge", str(src.path), str(out), "--out", str(out), "--overwrite"]) == 2
    assert "is also an input" in capsys.readouterr().err and Store.open(out).validate() == []
    (tmp_path / "t.npz").write_text("keep")
    assert main(["export", str(src.path), "--format", "npz", "--out", str(tmp_path / "t.npz")]) == 2
    assert (tmp_path / "t.npz").read_text() == "keep"


def test_merge_is_order_independent_and_renames_only_collisions(tmp_path):
    """Same set of episodes -> same hash; colliding ids get fresh ones, recorded with their parent."""
    a = _small(tmp_path / "a.zarr", 0, seed=1)
    b = _small(tmp_path / "b.zarr", 2, seed=2)  # ids 2, 3, 4: id 2 collides
    ab = ops.merge([a.path, b.path], tmp_path / "ab.zarr")
    ba = ops.merge([b.path, a.path], tmp_path / "ba.zarr", batch_records=5)
    assert ab.content_hash == ba.content_hash and ab.validate() == []
    ids = ab.read("episode_id", ab.episode_starts()[:-1])
    assert sorted(ids) == [0, 1, 2, 3, 4, 5] and ab.n_records == 24
    (step,) = ab.meta["provenance"]
    (r,) = step["renamed"]
    assert r["episode_id"] == 2 and r["new_episode_id"] == 5 and r["parent"] in (a.content_hash, b.content_hash)
    assert sorted(p["content_hash"] for p in step["parents"]) == sorted([a.content_hash, b.content_hash])
    aa = ops.merge([a.path, a.path], tmp_path / "aa.zarr")  # the same episodes twice are kept once
    assert aa.content_hash == a.content_hash and aa.meta["provenance"][-1]["duplicates_dropped"] == 3


def _grouped(path, first_id: int, seed: int, label: int) -> Store:
    """Two episodes that form matched group ``label``."""
    rng = np.random.default_rng(seed)
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, first_id + e, 3, matched_group=label) for e in range(2)])
    return Store.open(path)


def test_merge_keeps_unrelated_matched_groups_apart(tmp_path):
    """Two panels that reuse one group label stay two groups; a group met twice (a store merged with
    a selection of itself) stays one; either way in any argument order."""
    a = _grouped(tmp_path / "a.zarr", 0, seed=1, label=7)
    b = _grouped(tmp_path / "b.zarr", 10, seed=2, label=7)
    ab = ops.merge([a.path, b.path], tmp_path / "ab.zarr")
    ba = ops.merge([b.path, a.path], tmp_path / "ba.zarr")
    assert ab.content_hash == ba.content_hash
    idx = ab.index()
    groups = idx[idx["matched_group"] >= 0].groupby("matched_group")["episode_id"].apply(set).to_dict()
    assert sorted(groups) == [7, 8] and sorted(map(sorted, groups.values())) == [[0, 1], [10, 11]]
    (moved,) = ab.meta["provenance"][-1]["regrouped"]
    assert moved["matched_group"] == 7 and moved["new_matched_group"] == 8
    part = ops.select(a.path, tmp_path / "part.zarr", episode=[1])
    again = ops.merge([a.path, part.path], tmp_path / "again.zarr")
    assert again.content_hash == a.content_hash and again.meta["provenance"][-1]["regrouped"] == []


def test_merge_refuses_mixed_schema_versions(tmp_path, capsys):
    """Stores of two schema versions: one line naming both, exit 2, no output."""
    a = _small(tmp_path / "a.zarr", 0, seed=1)
    old = tmp_path / "old.zarr"
    shutil.copytree(a.path, old)
    doc = json.loads((old / "zarr.json").read_text())
    doc["attributes"]["pilebelief"]["schema_version"] = "0.9"
    (old / "zarr.json").write_text(json.dumps(doc))
    assert main(["merge", str(a.path), str(old), "--out", str(tmp_path / "c.zarr")]) == 2
    err = capsys.readouterr().err
    assert "several schema versions" in err and "is 0.9" in err and "pbdata migrate" in err
    assert err.count("\n") == 1 and not (tmp_path / "c.zarr").exists()


@pytest.mark.parametrize("fmt", ["parquet", "npz"])
def test_export_round_trips_table_and_crops(src, tmp_path, fmt):
    """The table equals Store.index() and the actions; the crops equal the store's, bit for bit."""
    out = tmp_path / f"t.{fmt}"
    paths = ops.export(src.path, out, fmt, batch_records=50)
    idx = src.index()
    if fmt == "parquet":
        table = pd.read_parquet(paths[0])
        crops = np.load(paths[1])
    else:
        crops = np.load(paths[0])
        table = pd.DataFrame({k: crops[k] for k in crops.files if crops[k].ndim == 1 and k != "record"})
    for col in idx.columns:
        np.testing.assert_array_equal(table[col].to_numpy(), idx[col].to_numpy(), err_msg=col)
    np.testing.assert_array_equal(table["action_depth_m"].to_numpy(), src.read("action")[:, 3])
    np.testing.assert_array_equal(crops["record"], np.arange(src.n_records))
    for name in ops.CROP_FIELDS:
        np.testing.assert_array_equal(crops[name], src.read(name))
    assert not list(tmp_path.glob(".*partial"))


def test_stats_match_numpy_and_leave_the_hash_alone(src, tmp_path, monkeypatch):
    """Moments are exact; quantiles are within their stated error; saving keeps the content hash."""
    store = ops.select(src.path, tmp_path / "s.zarr", source=["src0"])
    h = store.content_hash
    r = ops.stats(store, "train")
    names = ops.record_split(store, store.index())
    rows = store.index()["valid"].to_numpy().astype(bool) & (names == "train")
    out = store.read("outcome")[rows].astype(np.float64)
    s = r["fields"]["outcome"]
    assert r["records"] == int(rows.sum()) and s["components"] == list(OUTCOME_NAMES)
    np.testing.assert_allclose(s["mean"], out.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["std"], out.std(0), rtol=1e-9)
    np.testing.assert_array_equal(s["min"], out.min(0))
    for q, got in s["quantiles"].items():
        assert np.all(np.abs(np.array(got) - np.quantile(out, float(q), axis=0, method="inverted_cdf")) <= np.array(s["quantile_error"]) + 1e-12)
    pre = store.read("pre_height_m")[rows]
    np.testing.assert_allclose(r["fields"]["pre_height_m"]["mean"], [pre[store.read("pre_valid")[rows]].mean()],
                               rtol=1e-6)
    reopened = Store.open(store.path)
    assert reopened.content_hash == h and reopened.validate() == []
    monkeypatch.setattr(ops, "compute_stats", lambda *a, **k: pytest.fail("recomputed stored stats"))
    assert ops.stats(reopened, "train") == r


def test_streaming_histogram_quantiles_within_bound():
    """Values arriving outside the histogram's range grow it; quantiles stay within one bin."""
    rng = np.random.default_rng(0)
    chunks = [rng.normal(0, 0.01, (500, 2)), rng.normal(5, 3, (500, 2)), rng.exponential(40, (500, 2)) - 100]
    m = ops._Moments(2)
    for c in chunks:
        m.update(c)
    r, x = m.result(), np.concatenate(chunks)
    for q, got in r["quantiles"].items():
        assert np.all(np.abs(np.array(got) - np.quantile(x, float(q), axis=0, method="inverted_cdf")) <= np.array(r["quantile_error"]))
    assert max(r["quantile_error"]) <= 2 * (x.max() - x.min()) / ops.HIST_BINS * 2
    np.testing.assert_allclose(r["std"], x.std(0), rtol=1e-10)


def test_stats_cli_prints_and_saves(src, tmp_path, capsys):
    """`pbdata stats STORE --json` prints the saved statistics."""
    store = ops.select(src.path, tmp_path / "s.zarr", episode=[0, 1])
    assert main(["stats", str(store.path), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == ops.stats(Store.open(store.path), save=False)
    assert main(["stats", str(store.path), "--split", "nope"]) == 2
    assert main(["stats", str(store.path), "--split", "train", "--targets"]) == 0
    rows = ops.selection_rows(Store.open(store.path), "train", targets_only=True)
    assert f"saved under {ops.selection_key(rows)}" in capsys.readouterr().out


def test_replicate_copies_episodes_under_fresh_ids_and_groups(tmp_path):
    """A replica of >= N records repeats the source's episodes whole, ids unique, groups apart,
    and two replicas of disjoint copy ranges merge without a renaming."""
    a = _grouped(tmp_path / "a.zarr", 0, seed=1, label=7)
    big = ops_perf.replicate(a.path, tmp_path / "big.zarr", 20)
    assert big.validate() == [] and big.n_records == 24  # 4 copies of 6 records
    idx = big.index()
    assert idx.groupby("episode_id").size().eq(3).all() and idx["episode_id"].nunique() == 8
    assert idx.groupby("matched_group")["episode_id"].nunique().eq(2).all() and idx["matched_group"].nunique() == 4
    np.testing.assert_array_equal(big.read("pre_height_m", slice(6, 12)), a.read("pre_height_m"))
    other = ops_perf.replicate(a.path, tmp_path / "other.zarr", 20, first_copy=4)
    both = ops.merge([big.path, other.path], tmp_path / "both.zarr")
    assert both.n_records == 48 and both.meta["provenance"][-1]["renamed"] == []
    assert both.meta["provenance"][-1]["regrouped"] == []
