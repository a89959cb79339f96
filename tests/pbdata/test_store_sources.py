"""Stores read from a directory, a zip and fsspec URLs alike; zips and URLs refuse writes; the lock."""

from __future__ import annotations

import shutil
import subprocess
import uuid
import zipfile

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata.errors import StoreError
from pbdata.migrate import migrate
from pbdata.store import Store, zip_store

fsspec = pytest.importorskip("fsspec")  # zarr's FsspecStore needs it (installed with torch and zarr's extras)


@pytest.fixture(scope="module")
def directory_store(tmp_path_factory) -> Store:
    path = tmp_path_factory.mktemp("src") / "s.zarr"
    rng = np.random.default_rng(3)
    with Store.create(path, generator="test", config={"k": 1}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, i, 3, invalid=(2,) if i == 1 else ()) for i in range(3)])
    return Store.open(path)


def _same_store(got: Store, want: Store) -> None:
    """Equal content hash, index, every field and hidden field, and a full validate."""
    assert got.content_hash == want.content_hash and got.n_records == want.n_records
    assert got.index().equals(want.index())
    for name in want.fields:
        a, b = got.read(name), want.read(name)
        assert list(a) == list(b) if a.dtype == object else np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    for name in want.hidden_fields:
        np.testing.assert_array_equal(got.read_hidden(name), want.read_hidden(name))
    np.testing.assert_array_equal(got.read("pre_height_m", [4, 0]), want.read("pre_height_m", [4, 0]))
    assert got.validate() == []


@pytest.mark.parametrize("compression", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED])
def test_zip_store_reads_as_the_directory(directory_store, tmp_path, compression):
    """zip_store packs a store; Store.open reads the zip (stored or deflated entries) as the directory."""
    z = zip_store(directory_store.path, tmp_path / "s.zip", compression=compression)
    with zipfile.ZipFile(z) as f:
        assert "zarr.json" in f.namelist() and not any(n.endswith(".writer.lock") for n in f.namelist())
    _same_store(Store.open(z), directory_store)


def test_zip_made_with_the_zip_tool_reads(directory_store, tmp_path):
    """The documented `cd STORE && zip -r -0 ../S.zip .` reads too; a zip holding the folder is a one-line error."""
    if shutil.which("zip") is None:
        pytest.skip("no zip tool")
    src = directory_store.path
    subprocess.run(["zip", "-qr", "-0", str(tmp_path / "a.zip"), ".", "-x", ".writer.lock"], cwd=src, check=True)
    _same_store(Store.open(tmp_path / "a.zip"), directory_store)
    subprocess.run(["zip", "-qr", str(tmp_path / "b.zip"), src.name], cwd=src.parent, check=True)
    with pytest.raises(StoreError, match=r"no zarr.json at its root \(zip from inside the store"):
        Store.open(tmp_path / "b.zip")


def test_fsspec_urls_read_as_the_directory(directory_store):
    """file:// and memory:// URLs open through zarr's FsspecStore and read as the directory."""
    _same_store(Store.open(directory_store.path.resolve().as_uri()), directory_store)
    fs, root = fsspec.filesystem("memory"), f"/t{uuid.uuid4().hex[:8]}/s.zarr"
    fs.put(str(directory_store.path), root, recursive=True)
    try:
        _same_store(Store.open(f"memory://{root}"), directory_store)
        fs.rm(f"{root}/records/valid/c/0", recursive=True)  # a shard gone: a key check, not a Path check
        with pytest.raises(StoreError, match="array 'records/valid' is missing chunk file records/valid/c/0"):
            Store.open(f"memory://{root}")
    finally:
        fs.rm(root.rsplit("/", 1)[0], recursive=True)


def test_bad_sources_are_one_line_errors(tmp_path):
    """A missing URL store, a file that is not a zip, an unknown protocol: one line each, naming the thing."""
    for bad, match in [(f"memory:///nothing{uuid.uuid4().hex[:8]}.zarr", "no zarr.json"),
                       ("nosuchproto://x.zarr", "cannot open this URL"),
                       (tmp_path / "f.txt", "a file but not a zip")]:
        if not isinstance(bad, str):
            bad.write_text("x")
        with pytest.raises(StoreError, match=match) as e:
            Store.open(bad)
        assert "\n" not in str(e.value) and str(bad) in str(e.value)


@pytest.mark.parametrize("out", ["memory://w.zarr", "file:///tmp/w.zarr", "w.zip"])
def test_writes_to_zip_or_url_are_refused(tmp_path, out):
    """Store.create on a zip or URL: one line naming the store and the fix; nothing is written."""
    target = out if "://" in out else tmp_path / out
    with pytest.raises(StoreError, match="zip and URL stores are read-only; write to a directory") as e:
        Store.create(target, generator="test", config={})
    assert str(target) in str(e.value) and "zip_store" in str(e.value) and "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == [] and not fsspec.filesystem("memory").exists("/w.zarr")


def test_lock_is_released_for_the_next_writer(tmp_path, rng):
    """filelock keeps the one-writer rule within a process too, and a closed writer frees the store."""
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, 0, 1)])
        with pytest.raises(StoreError, match="another process is writing this store; wait for it or stop it"):
            Store.create(path, generator="test", config={}, hidden_fields=HIDDEN, mode="resume")
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN, mode="resume") as s:
        s.append([make_episode(rng, 1, 1)])
    assert Store.open(path).n_episodes == 2


def test_migrate_reads_a_url_source(directory_store, tmp_path):
    """pbdata migrate copies from an fsspec URL into a directory, key by key, with the same hash."""
    fs, root = fsspec.filesystem("memory"), f"/m{uuid.uuid4().hex[:8]}/s.zarr"
    fs.put(str(directory_store.path), root, recursive=True)
    try:
        new, versions = migrate(f"memory://{root}", tmp_path / "new.zarr")
    finally:
        fs.rm(root.rsplit("/", 1)[0], recursive=True)
    assert len(versions) == 1 and not (tmp_path / "new.zarr" / ".writer.lock").exists()
    _same_store(new, directory_store)


def test_annotations_sit_beside_the_data_and_keep_its_hash(tmp_path, rng):
    """annotate writes a root attribute outside the hash, is seen by other handles, survives the
    writer's next commit, and is refused on zips, for the reserved name and while a writer runs."""
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as w:
        w.append([make_episode(rng, 0, 2)])
        w.annotate("note", {"by": "writer"})
        w.append([make_episode(rng, 1, 2)])
        with pytest.raises(StoreError, match="another process is writing"):
            Store.open(path).annotate("note", 1)
    s = Store.open(path)
    assert s.annotation("note") == {"by": "writer"} and s.annotation("absent") is None
    h = s.content_hash
    s.annotate("note", [1, 2])
    assert Store.open(path).annotation("note") == [1, 2] and Store.open(path).content_hash == h
    assert Store.open(path).validate() == []
    with pytest.raises(StoreError, match="reserved"):
        s.annotate("pilebelief", {})
    z = Store.open(zip_store(path, tmp_path / "s.zip"))
    assert z.annotation("note") == [1, 2]
    with pytest.raises(StoreError, match="read-only"):
        z.annotate("note", 3)
