"""Schema versions: the committed tiny store opens, `pbdata migrate` copies or upgrades it, the
registry runs its chain, unknown versions are one-line errors (exit 2) and nothing is written."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata import migrate
from pbdata.cli import main
from pbdata.errors import StoreError
from pbdata.schema import SCHEMA_VERSION
from pbdata.store import Store, content_hash, zip_store

DATA = Path(__file__).resolve().parents[1] / "data"
TINY = DATA / "store-1.0.zip"  # schema version 1.0, made by make_tiny_store (tests/data/README.md)


def make_tiny_store(path: Path) -> Store:
    """The committed tiny store's recipe: two 2-scoop episodes (scoop 2 of episode 1 invalid)."""
    rng = np.random.default_rng(20)
    with Store.create(path, generator="test", config={"recipe": "tests/pbdata/test_migrate.py make_tiny_store"},
                      hidden_fields=HIDDEN, planned_units=1, planned_records=4) as s:
        s.append([make_episode(rng, 0, 2), make_episode(rng, 1, 2, invalid=(2,))], units_done=1)
    return Store.open(path)


def _set_version(path: Path, version: str) -> None:
    doc = json.loads((path / "zarr.json").read_text())
    doc["attributes"]["pilebelief"]["schema_version"] = version
    (path / "zarr.json").write_text(json.dumps(doc))


def _unzip(tmp_path: Path) -> Path:
    with zipfile.ZipFile(TINY) as z:
        z.extractall(tmp_path / "tiny.zarr")
    return tmp_path / "tiny.zarr"


def test_committed_tiny_store_opens():
    """The committed store reads (fields, index, validate) at its version."""
    store = Store.open(TINY)
    assert store.meta["schema_version"] == "1.0" and store.n_records == 4 and store.n_episodes == 2
    assert store.validate() == [] and store.complete and list(store.index()["valid"]) == [True, True, True, False]


def test_committed_tiny_store_matches_its_recipe(tmp_path):
    """While 1.0 is current, the recipe rebuilds the committed store's content hash."""
    if SCHEMA_VERSION != "1.0":
        pytest.skip("the committed store is of an older version now; test_migrate covers it")
    assert make_tiny_store(tmp_path / "t.zarr").content_hash == Store.open(TINY).content_hash


def test_migrate_current_version_is_a_copy(tmp_path, capsys):
    """`pbdata migrate` of a current store (here the zip) copies it: equal hash, source untouched, provenance."""
    before = TINY.read_bytes()
    assert main(["migrate", str(TINY), "--out", str(tmp_path / "new.zarr")]) == 0
    assert f"already schema version {SCHEMA_VERSION}, copied unchanged" in capsys.readouterr().out
    new, old = Store.open(tmp_path / "new.zarr"), Store.open(TINY)
    assert new.content_hash == old.content_hash and new.validate() == []
    assert new.index().equals(old.index())
    (prov,) = new.meta["provenance"]
    assert prov["operation"] == "migrate" and prov["parents"][0]["content_hash"] == old.content_hash
    assert TINY.read_bytes() == before


def test_migrate_chain_runs_in_order(tmp_path, monkeypatch):
    """A synthetic 0.8 -> 0.9 -> 1.0 chain: steps run in order on a copy, the hash is recomputed under
    the new version, and the source (of version 0.8) stays as it was."""
    src = _unzip(tmp_path)
    _set_version(src, "0.8")
    before = (src / "zarr.json").read_bytes()
    with pytest.raises(StoreError, match=r"schema version 0.8, this pbdata reads 1.0; upgrade it with `pbdata migrate"):
        Store.open(src)
    ran = []

    def step(name):
        def fn(group, meta):
            ran.append((name, meta["schema_version"]))
            return dict(meta, note=[*meta.get("note", []), name])
        return fn

    monkeypatch.setitem(migrate.MIGRATIONS, "0.8", ("0.9", step("a")))
    monkeypatch.setitem(migrate.MIGRATIONS, "0.9", (SCHEMA_VERSION, step("b")))
    new, versions = migrate.migrate(src, tmp_path / "new.zarr")
    assert versions == ["0.8", "0.9", SCHEMA_VERSION] and ran == [("a", "0.8"), ("b", "0.9")]
    assert new.meta["note"] == ["a", "b"] and new.meta["schema_version"] == SCHEMA_VERSION
    assert new.content_hash == content_hash(new.read_digests()) == Store.open(TINY).content_hash
    assert new.validate() == [] and new.meta["provenance"][-1]["from_version"] == "0.8"
    assert (src / "zarr.json").read_bytes() == before


def test_failed_step_leaves_nothing(tmp_path, monkeypatch):
    """A step that raises leaves neither --out nor its temporary copy."""
    src = _unzip(tmp_path)
    _set_version(src, "0.9")

    def broken(group, meta):
        raise StoreError("step failed")

    monkeypatch.setitem(migrate.MIGRATIONS, "0.9", (SCHEMA_VERSION, broken))
    with pytest.raises(StoreError, match="step failed"):
        migrate.migrate(src, tmp_path / "out" / "new.zarr")
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize("case", ["future", "unknown", "exists", "zip_out", "url_out", "missing"])
def test_migrate_bad_input_is_one_line_exit_2(tmp_path, capsys, case):
    """Unknown or future versions, an existing --out, a zip or URL --out, a missing store: exit 2, one line."""
    src = _unzip(tmp_path)
    out = tmp_path / "new.zarr"
    if case in ("future", "unknown"):
        _set_version(src, "9.0" if case == "future" else "beta")
    if case == "exists":
        out.mkdir()
    out_arg = {"zip_out": str(tmp_path / "n.zip"), "url_out": "memory://n.zarr"}.get(case, str(out))
    src_arg = str(tmp_path / "nothing.zarr") if case == "missing" else str(src)
    assert main(["migrate", src_arg, "--out", out_arg]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pbdata: error: ") and "\n" not in err
    expect = {"future": "schema version 9.0 cannot be migrated", "unknown": "schema version beta cannot be migrated",
              "exists": "already exists", "zip_out": "zip and URL stores are read-only",
              "url_out": "zip and URL stores are read-only", "missing": "no such store"}[case]
    assert expect in err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["tiny.zarr"] + (["new.zarr"] if case == "exists" else []))


def test_newer_store_names_a_newer_release(tmp_path):
    """Opening a store of a newer version says to use the release that wrote it, not migrate."""
    src = _unzip(tmp_path)
    _set_version(src, "9.0")
    with pytest.raises(StoreError, match="schema version 9.0, this pbdata reads 1.0; it was written by another pbdata"):
        Store.open(src)


if __name__ == "__main__":  # rebuild the committed store (see tests/data/README.md for the command)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        store = make_tiny_store(Path(d) / "s.zarr")
        zip_store(store.path, DATA / f"store-{SCHEMA_VERSION}.zip")
    print(DATA / f"store-{SCHEMA_VERSION}.zip", store.content_hash)
