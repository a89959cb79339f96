"""Store round trips, content hash, bad input and refusal to overwrite."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import HIDDEN, make_episode
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbdata.errors import SchemaError, StoreError
from pbdata.schema import CROP_SHAPE, FIELD_BY_NAME, Record
from pbdata.store import Store


def _write(path, episodes, **kw):
    with Store.create(path, generator="test", config={"k": 1}, hidden_fields=HIDDEN, **kw) as s:
        s.append(episodes)
    return Store.open(path)


def _tree_bytes(path):
    return {p: (path / p).read_bytes() for p in sorted(os.listdir(path)) if (path / p).is_file()} | {
        str(p.relative_to(path)): p.read_bytes() for p in path.rglob("*") if p.is_file()
    }


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lengths=st.lists(st.integers(1, 6), min_size=1, max_size=5), seed=st.integers(0, 2**31 - 1))
def test_round_trip_preserves_every_field(tmp_path_factory, lengths, seed):
    """Write random episodes, read every field and hidden field back bit for bit."""
    rng = np.random.default_rng(seed)
    episodes = [make_episode(rng, i, n, invalid=(2,) if n > 2 else ()) for i, n in enumerate(lengths)]
    path = tmp_path_factory.mktemp("rt") / "s.zarr"
    store = _write(path, episodes)
    assert store.n_records == sum(lengths) and store.n_episodes == len(lengths)
    records = [r for ep in episodes for r in ep.records]
    for name in store.fields:
        got = store.read(name)
        want = np.stack([r.values[name] for r in records])
        if FIELD_BY_NAME[name].dtype == "str":
            assert list(got) == list(want)
        else:
            np.testing.assert_array_equal(got, want)  # NaN == NaN here
            assert got.dtype == FIELD_BY_NAME[name].np_dtype
    for name in HIDDEN:
        np.testing.assert_array_equal(store.read_hidden(name), np.stack([r.hidden[name] for r in records]))
    assert store.validate() == []
    sel = [len(records) - 1, 0]
    np.testing.assert_array_equal(store.read("pre_valid", sel), np.stack([records[i]["pre_valid"] for i in sel]))


def test_content_hash_is_independent_of_batching_and_time(tmp_path, rng):
    """Identical data hash equal whether written in one batch or several; changed data differs."""
    eps = [make_episode(np.random.default_rng(i), i, 3) for i in range(4)]
    a = _write(tmp_path / "a.zarr", eps)
    with Store.create(tmp_path / "b.zarr", generator="test", config={"k": 1}, hidden_fields=HIDDEN) as s:
        s.append(eps[:1])
        s.append(eps[1:3])
        s.append(eps[3:])
    b = Store.open(tmp_path / "b.zarr")
    assert a.content_hash == b.content_hash
    eps2 = [make_episode(np.random.default_rng(i + (i == 2)), i, 3) for i in range(4)]
    assert _write(tmp_path / "c.zarr", eps2).content_hash != a.content_hash


def test_index_has_scalar_fields_and_outcomes(tmp_path, rng):
    """The index is a DataFrame of scalar fields plus named outcome columns."""
    store = _write(tmp_path / "s.zarr", [make_episode(rng, 0, 3), make_episode(rng, 1, 2, material_group=1850)])
    idx = store.index()
    assert len(idx) == 5
    assert {"episode_id", "scoop_index", "material_group", "valid", "bucket_volume_m3", "peak_force_kn"} <= set(idx)
    assert idx.groupby("material_group").size().to_dict() == {1400: 3, 1850: 2}


def test_hidden_group_is_kept_apart(tmp_path, rng):
    """Hidden state lives only under hidden/ and is not a readable data field."""
    store = _write(tmp_path / "s.zarr", [make_episode(rng, 0, 2)])
    assert not set(store.fields) & set(store.hidden_fields)
    with pytest.raises(StoreError, match="no data field 'repose_deg'"):
        store.read("repose_deg")
    assert (tmp_path / "s.zarr" / "hidden" / "repose_deg").is_dir()


# ------------------------------------------------------------------- bad input
def test_record_rejects_wrong_shape_dtype_nan_and_unknown(rng):
    """Validation errors name the field, what was expected and what came."""
    good = make_episode(rng, 0, 1).records[0].values
    with pytest.raises(SchemaError, match=r"field 'pre_height_m': expected shape \(33, 25\), got \(32, 25\)"):
        Record(good | {"pre_height_m": np.zeros((32, 25), np.float32)})
    with pytest.raises(SchemaError, match="field 'pre_valid': expected dtype bool, got float32"):
        Record(good | {"pre_valid": np.ones(CROP_SHAPE, np.float32)})
    with pytest.raises(SchemaError, match="field 'action': NaN not allowed by policy 'forbid'"):
        Record(good | {"action": np.full(8, np.nan, np.float32)})
    with pytest.raises(SchemaError, match="field 'pre_height_m': NaN not allowed by policy 'masked:pre_valid'"):
        Record(good | {"pre_height_m": np.full(CROP_SHAPE, np.nan, np.float32), "pre_valid": np.ones(CROP_SHAPE, bool)})
    with pytest.raises(SchemaError, match="field 'outcome': NaN not allowed by policy 'flagged'"):
        Record(good | {"outcome": np.full(4, np.nan, np.float32), "valid": np.True_})
    with pytest.raises(SchemaError, match="unknown field"):
        Record(good | {"bogus": 1})
    with pytest.raises(SchemaError, match="missing required field"):
        Record({k: v for k, v in good.items() if k != "outcome"})


def test_invalid_record_may_carry_nan_outcomes(rng):
    """A failed scoop is kept with NaN outcomes (never filled with 0)."""
    ep = make_episode(rng, 0, 2, invalid=(2,))
    assert np.isnan(ep.records[1]["outcome"]).all() and not ep.records[1]["valid"]


def test_open_refuses_path_that_is_not_a_store(tmp_path):
    """A missing path, a plain directory and a foreign zarr store each get a clear error."""
    with pytest.raises(StoreError, match="no such store"):
        Store.open(tmp_path / "nope.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(StoreError, match="not a zarr v3 store"):
        Store.open(tmp_path / "plain")
    import zarr

    zarr.open_group(tmp_path / "foreign.zarr", mode="w").create_array("x", shape=(3,), dtype="f4")
    with pytest.raises(StoreError, match="not a pbdata store"):
        Store.open(tmp_path / "foreign.zarr")


def test_open_refuses_other_schema_version(tmp_path, rng):
    """A store of another schema version is refused, naming both versions."""
    path = tmp_path / "s.zarr"
    _write(path, [make_episode(rng, 0, 2)])
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"]["pilebelief"]["schema_version"] = "0.9"
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="schema version 0.9, this pbdata reads 1.0"):
        Store.open(path)


def test_open_refuses_missing_chunk(tmp_path, rng):
    """Deleting a shard file is caught at open, naming the array."""
    path = tmp_path / "s.zarr"
    _write(path, [make_episode(rng, 0, 3)])
    os.remove(path / "records" / "post_height_m" / "c" / "0" / "0" / "0")
    with pytest.raises(StoreError, match="array 'records/post_height_m' is missing chunk file"):
        Store.open(path)


def test_truncated_chunk_is_reported_by_read_and_validate(tmp_path, rng):
    """A truncated shard raises a one-line error on read and a problem line in validate."""
    path = tmp_path / "s.zarr"
    _write(path, [make_episode(rng, 0, 3)])
    shard = path / "records" / "pre_height_m" / "c" / "0" / "0" / "0"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    store = Store.open(path)
    with pytest.raises(StoreError, match="array 'records/pre_height_m' could not be decoded"):
        store.read("pre_height_m")
    problems = store.validate()
    assert problems and all("\n" not in p for p in problems)
    assert any("records/pre_height_m" in p for p in problems)


def test_validate_detects_changed_values(tmp_path, rng):
    """Overwriting committed values behind the store's back breaks the episode digest."""
    path = tmp_path / "s.zarr"
    _write(path, [make_episode(rng, 0, 3), make_episode(rng, 1, 2)])
    import zarr

    arr = zarr.open_array(path / "records" / "outcome", mode="r+")
    arr[3] = np.array([9, 9, 9, 9], np.float32)
    assert Store.open(path).validate() == ["episode 1: content does not match its digest (records 3..4 changed)"]


def test_wrong_record_shape_in_store_is_refused(tmp_path, rng):
    """An array whose per-record shape differs from the schema is refused at open."""
    path = tmp_path / "s.zarr"
    _write(path, [make_episode(rng, 0, 2)])
    import zarr

    shutil.rmtree(path / "records" / "action")
    g = zarr.open_group(path, mode="r+")
    g.create_array("records/action", shape=(2, 6), dtype="float32")
    with pytest.raises(StoreError, match=r"array 'records/action' has record shape \(6,\), schema says \(8,\)"):
        Store.open(path)


def test_create_refuses_existing_store_and_changes_nothing(tmp_path, rng):
    """Creating where a store exists is refused unless resume/overwrite; bytes stay the same."""
    path = tmp_path / "s.zarr"
    _write(path, [make_episode(rng, 0, 2)])
    before = _tree_bytes(path)
    with pytest.raises(StoreError, match="already exists; pass --resume .* or --overwrite"):
        Store.create(path, generator="test", config={"k": 1}, hidden_fields=HIDDEN)
    with pytest.raises(StoreError, match="different config"):
        Store.create(path, generator="test", config={"k": 2}, hidden_fields=HIDDEN, mode="resume")
    assert _tree_bytes(path) == before


def test_overwrite_refuses_a_directory_that_is_not_a_store(tmp_path):
    """--overwrite never deletes something that is not a pbdata store."""
    path = tmp_path / "precious"
    path.mkdir()
    (path / "thesis.tex").write_text("do not delete")
    with pytest.raises(StoreError, match="is not a pbdata store; refusing to touch it"):
        Store.create(path, generator="test", config={}, mode="overwrite")
    assert (path / "thesis.tex").read_text() == "do not delete"


def test_append_rejects_duplicate_episode_ids(tmp_path, rng):
    """Episode ids must increase: a duplicate batch is refused and nothing is committed."""
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, 0, 2)])
        h = s.content_hash
        with pytest.raises(SchemaError, match="episode_id"):
            s.append([make_episode(rng, 0, 2)])
        assert s.content_hash == h and s.n_records == 2


def test_second_writer_is_locked_out(tmp_path, rng):
    """Only one process may write a store (one writer per shard)."""
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, 0, 1)])
        code = (
            "import sys; from pbdata.store import Store; from pbdata.errors import StoreError\n"
            f"from conftest import HIDDEN\ntry:\n Store.create({str(path)!r}, generator='test', config={{}}, "
            "hidden_fields=HIDDEN, mode='resume')\nexcept StoreError as e:\n print(e); sys.exit(3)"
        )
        tests_dir = os.path.dirname(os.path.dirname(__file__))
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=os.environ | {"PYTHONPATH": tests_dir})
        assert r.returncode == 3 and "another process is writing" in r.stdout


def test_import_pbdata_loads_no_heavy_backend():
    """`import pbdata` (and its store/dataset) imports none of torch, newton, warp, rerun."""
    code = ("import sys, pbdata, pbdata.store, pbdata.dataset, pbdata.splits, pbdata.cli\n"
            "print(sorted(m for m in ('torch', 'newton', 'warp', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_planned_units_mark_a_store_partial_until_every_unit_is_committed(tmp_path, rng):
    """A store made with a plan is partial (one line naming the fix) until units_done reaches it."""
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={"k": 1}, hidden_fields=HIDDEN, planned_units=2,
                      planned_records=5) as s:
        s.append([make_episode(rng, 0, 3)], units_done=1)
    store = Store.open(path)
    assert (store.planned_units, store.planned_records, store.complete) == (2, 5, False)
    assert "partial store: 3 of 5 records, 1 of 2 units" in store.partial_problem()
    assert "--resume" in store.partial_problem()
    with Store.create(path, generator="test", config={"k": 1}, hidden_fields=HIDDEN, mode="resume",
                      planned_units=2, planned_records=5) as s:
        s.append([make_episode(rng, 1, 2)], units_done=2)
    store = Store.open(path)
    assert store.complete is True and store.partial_problem() is None and store.validate() == []


def test_store_without_a_plan_opens_with_an_unknown_plan_and_resume_records_it(tmp_path, rng):
    """Stores written before plans were recorded still open (plan unknown); a resume adds the plan."""
    path = tmp_path / "s.zarr"
    old = _write(path, [make_episode(rng, 0, 2)])
    assert "planned" not in old.meta
    assert (old.planned_units, old.planned_records, old.complete, old.partial_problem()) == (None, None, None, None)
    with Store.create(path, generator="test", config={"k": 1}, hidden_fields=HIDDEN, mode="resume", planned_units=3):
        pass
    assert Store.open(path).complete is False


def test_environment_is_recorded_per_run_of_episodes_outside_the_hash(tmp_path, rng):
    """Meta names python, numpy, numba, zarr, torch and the CPU model; the content hash ignores it."""
    eps = [make_episode(np.random.default_rng(i), i, 2) for i in range(3)]
    a = _write(tmp_path / "a.zarr", eps)
    (env,) = a.meta["environment"]
    assert env["episodes"] == [0, 3] and env["cpu"]
    assert {"python", "numpy", "numba", "zarr", "torch"} <= set(env["versions"])
    meta = json.loads((tmp_path / "a.zarr" / "zarr.json").read_text())
    meta["attributes"]["pilebelief"]["environment"][0]["cpu"] = "Another CPU"
    (tmp_path / "a.zarr" / "zarr.json").write_text(json.dumps(meta))
    again = Store.open(tmp_path / "a.zarr")
    assert again.content_hash == a.content_hash and again.validate() == []


def test_create_under_a_file_is_refused_and_writes_nothing(tmp_path):
    """An --out whose parent is a regular file fails in one line (for root too), leaving nothing."""
    (tmp_path / "afile").write_text("x")
    before = sorted(os.listdir(tmp_path))
    for out in (tmp_path / "afile" / "s.zarr", tmp_path / "afile" / "deeper" / "s.zarr"):
        with pytest.raises(StoreError, match=r"afile is a file and not a folder; choose another --out"):
            Store.create(out, generator="test", config={})
    assert sorted(os.listdir(tmp_path)) == before and (tmp_path / "afile").read_text() == "x"


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root may write to a 0o500 folder")
def test_create_under_a_read_only_folder_is_refused(tmp_path):
    """An --out in a folder without write permission fails in one line, leaving nothing."""
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    try:
        with pytest.raises(StoreError, match="is not writable; choose another --out"):
            Store.create(ro / "s.zarr", generator="test", config={})
        assert os.listdir(ro) == []
    finally:
        ro.chmod(0o700)
