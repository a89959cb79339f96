"""The store's decoded-chunk cache: reads equal uncached reads bit for bit, the byte budget holds,
a writer's growing last chunk is never served stale, and errors read as without the cache."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata.errors import StoreError
from pbdata.store import CHUNK_CACHE_ENV, RECORD_CHUNK, Store

N_RECORDS = 150  # chunks of 64: two whole chunks and a partial last one of 22 records
CROP_CHUNK_BYTES = RECORD_CHUNK * 33 * 25 * 4  # one decoded chunk of pre_height_m (float32)


@pytest.fixture(scope="module")
def path(tmp_path_factory):
    rng = np.random.default_rng(3)
    p = tmp_path_factory.mktemp("chunk_cache") / "s.zarr"
    with Store.create(p, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, e, 10, invalid=(4,) if e % 3 == 0 else ()) for e in range(N_RECORDS // 10)])
    return p


def assert_same(got: np.ndarray, want: np.ndarray) -> None:
    """Same dtype, shape and bytes (text: the same str objects' values)."""
    assert got.dtype == want.dtype and got.shape == want.shape
    if want.dtype == object:
        assert got.tolist() == want.tolist()
    else:
        assert got.tobytes() == want.tobytes()


def test_cached_reads_equal_uncached_reads_for_every_field(path):
    """Random record lists (unsorted, duplicated, one record, empty, all reversed) and slices, read
    several times so chunks are missed, admitted and hit: every data and hidden field equals the
    read with the cache off."""
    cached, plain = Store.open(path), Store.open(path, chunk_cache_bytes=0)
    assert plain.chunk_cache is None and cached.chunk_cache is not None
    rng = np.random.default_rng(0)
    sels = [rng.integers(0, N_RECORDS, int(rng.integers(1, 90))) for _ in range(6)]
    sels += [np.array([N_RECORDS - 1]), np.array([], np.int64), np.arange(N_RECORDS)[::-1],
             [5, 5, 140, 3, 64, 63, 149, 5], slice(None), slice(60, 70), slice(149, 20, -7)]
    for _repeat in range(3):
        for sel in sels:
            for name in cached.fields:
                assert_same(cached.read(name, sel), plain.read(name, sel))
            for name in cached.hidden_fields:
                assert_same(cached.read_hidden(name, sel), plain.read_hidden(name, sel))
    assert len(cached.chunk_cache) == 3 * (len(cached.fields) + len(cached.hidden_fields))  # every chunk held
    got = cached.read("outcome", [1, 2])
    got[:] = 99.0  # a read is the caller's own array, never a cached chunk
    assert_same(cached.read("outcome", [1, 2]), plain.read("outcome", [1, 2]))
    for bad in ([-1], [0, N_RECORDS]):
        with pytest.raises(StoreError) as with_cache:
            cached.read("outcome", bad)
        with pytest.raises(StoreError) as without:
            plain.read("outcome", bad)
        assert str(with_cache.value) == str(without.value)
        assert f"record numbers must be in [0, {N_RECORDS})" in str(with_cache.value)


def test_budget_bounds_the_held_bytes_and_lru_evicts(path):
    """A single pass (every record once, in batches that split chunks) keeps nothing; a budget of
    2.5 crop chunks keeps the two most recently used."""
    store = Store.open(path, chunk_cache_bytes=int(2.5 * CROP_CHUNK_BYTES))
    cache = store.chunk_cache
    for lo in range(0, N_RECORDS, 50):  # a streaming pass: chunks 0 and 1 asked for twice, no record again
        store.read("pre_height_m", np.arange(lo, lo + 50)[::3])
        store.read("pre_height_m", np.arange(lo, lo + 50)[1::3])
    assert len(cache) == 0 and cache.nbytes == 0
    for r in (3, 65):  # a record asked for again: its chunk (0, then 1) is read whole and kept
        store.read("pre_height_m", [r])
    assert len(cache) == 2 and cache.nbytes == 2 * CROP_CHUNK_BYTES
    store.read("pre_height_m", [0])  # chunk 0 becomes the most recently used
    store.read("pre_valid", [3])
    store.read("pre_valid", [3, 4])  # a small chunk joins: 2 crop chunks + 64 * 825 bool bytes fit
    assert cache.nbytes == 2 * CROP_CHUNK_BYTES + RECORD_CHUNK * 33 * 25 <= cache.max_bytes
    big = [2 * RECORD_CHUNK + 1]
    store.read("pre_height_m", big)
    store.read("pre_height_m", big)  # chunk 2 (22 records) in: chunk 1, the least recently used, out
    assert cache.get(("records/pre_height_m", 1, 2 * RECORD_CHUNK)) is None
    assert cache.get(("records/pre_height_m", 0, RECORD_CHUNK)) is not None
    assert cache.get(("records/pre_height_m", 2, N_RECORDS)) is not None
    assert cache.nbytes <= cache.max_bytes
    assert cache.nbytes == sum(a.nbytes for a, _ in cache._chunks.values())
    tiny = Store.open(path, chunk_cache_bytes=CROP_CHUNK_BYTES // 2)  # no crop chunk fits: reads go uncached
    for _ in range(3):
        assert_same(tiny.read("post_height_m", [1, 70, 2]), store.read("post_height_m", [1, 70, 2]))
    assert tiny.chunk_cache.get(("records/post_height_m", 0, RECORD_CHUNK)) is None


def test_writer_rereads_its_growing_last_chunk(tmp_path):
    """A writable store that cached its partial last chunk reads the records appended after it."""
    rng = np.random.default_rng(4)
    first = [make_episode(rng, e, 10) for e in range(7)]  # 70 records: chunk 1 holds 6
    more = [make_episode(rng, 7 + e, 5) for e in range(2)]  # 10 more land in chunk 1
    with Store.create(tmp_path / "w.zarr", generator="test", config={}, hidden_fields=HIDDEN) as w:
        w.append(first)
        for _ in range(2):
            np.testing.assert_array_equal(w.read("scoop_index", [69, 64]), [10, 5])
        assert w.chunk_cache.get(("records/scoop_index", 1, 70)) is not None
        w.append(more)
        got = w.read("scoop_index", np.arange(64, 80))
        got_crop = w.read("pre_height_m", [79, 64])
    want = np.array([r.values["scoop_index"] for ep in first + more for r in ep.records])[64:80]
    np.testing.assert_array_equal(got, want)
    reopened = Store.open(tmp_path / "w.zarr", chunk_cache_bytes=0)
    assert_same(got_crop, reopened.read("pre_height_m", [79, 64]))


def test_corrupt_chunk_error_reads_as_without_the_cache(tmp_path):
    """A truncated shard: the same one-line StoreError on the first (partial) and second (whole
    chunk) cached read as on an uncached read."""
    rng = np.random.default_rng(5)
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, 0, 5)])
    shard = path / "records" / "pre_height_m" / "c" / "0" / "0" / "0"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(StoreError) as without:
        Store.open(path, chunk_cache_bytes=0).read("pre_height_m", [3, 1])
    want = str(without.value)
    assert "array 'records/pre_height_m' could not be decoded" in want and "\n" not in want
    cached = Store.open(path)
    for _ in range(2):
        with pytest.raises(StoreError) as with_cache:
            cached.read("pre_height_m", [3, 1])
        assert str(with_cache.value) == want
    assert len(cached.chunk_cache) == 0


def test_budget_from_the_environment_and_bad_budgets(path, monkeypatch):
    """PBDATA_CHUNK_CACHE_MIB sets the default budget (0: off); a bad value is a one-line error."""
    monkeypatch.setenv(CHUNK_CACHE_ENV, "0")
    assert Store.open(path).chunk_cache is None
    monkeypatch.setenv(CHUNK_CACHE_ENV, "1.5")
    assert Store.open(path).chunk_cache.max_bytes == 3 << 19
    assert Store.open(path, chunk_cache_bytes=1000).chunk_cache.max_bytes == 1000  # the keyword wins
    monkeypatch.setenv(CHUNK_CACHE_ENV, "lots")
    with pytest.raises(StoreError, match=f"{CHUNK_CACHE_ENV}='lots': expected a number of MiB >= 0"):
        Store.open(path)
    monkeypatch.delenv(CHUNK_CACHE_ENV)
    assert Store.open(path).chunk_cache.max_bytes == 256 << 20
    with pytest.raises(StoreError, match="chunk_cache_bytes must be an integer >= 0"):
        Store.open(path, chunk_cache_bytes=-1)


def test_dataset_workers_reopen_with_the_same_budget(path):
    """A pickled TransitionDataset (a spawn worker's copy) opens its own store and cache, of the
    budget of the store it was made from."""
    pytest.importorskip("torch")
    from pbdata.torch import TransitionDataset

    ds = TransitionDataset(Store.open(path, chunk_cache_bytes=5 << 20), window="recent", k=2)
    worker = pickle.loads(pickle.dumps(ds))
    b = worker.batch([0, 3, 3])
    assert worker.view.store.chunk_cache.max_bytes == 5 << 20
    assert worker.view.store is not ds.view.store
    off = pickle.loads(pickle.dumps(TransitionDataset(Store.open(path, chunk_cache_bytes=0), window="recent", k=2)))
    assert off.view.store.chunk_cache is None
    for key, t in off.batch([0, 3, 3]).items():
        assert t.dtype == b[key].dtype and t.numpy().tobytes() == b[key].numpy().tobytes()


def test_worker_batches_travel_as_one_shared_block(path):
    """In a worker, ``collate`` copies the batch into one shared-memory block (each key a view of
    it) with the bytes, dtypes and shapes of the batch read."""
    pytest.importorskip("torch")
    from pbdata.torch import TransitionDataset, _shared_batch

    batch = TransitionDataset(path, window="all", k=3).batch([0, 5, 9, 2])
    shared = _shared_batch(batch)
    assert list(shared) == list(batch)
    block = {t.untyped_storage().data_ptr() for t in shared.values()}
    assert len(block) == 1 and all(t.is_shared() and t.is_contiguous() for t in shared.values())
    for key, t in batch.items():
        got = shared[key]
        assert got.dtype == t.dtype and got.shape == t.shape
        assert got.numpy().tobytes() == t.numpy().tobytes()
        assert got.storage_offset() * got.element_size() % 64 == 0


def test_dataset_over_a_url_store_reopens_it_by_its_url(path):
    """A TransitionDataset made from a file:// URL keeps the URL, so a worker's copy reopens it."""
    pytest.importorskip("torch")
    from pbdata.torch import TransitionDataset

    url = path.resolve().as_uri()  # file:///...
    ds = TransitionDataset(url, window="recent", k=2)
    worker = pickle.loads(pickle.dumps(ds))
    assert worker.path == url
    want = TransitionDataset(path, window="recent", k=2).batch([1, 4])
    for key, t in worker.batch([1, 4]).items():
        assert t.numpy().tobytes() == want[key].numpy().tobytes()
