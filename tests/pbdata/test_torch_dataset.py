"""`pbdata.torch.TransitionDataset`: DataLoader batches equal TransitionView.batch bit for bit, in the
main process and in fork and spawn workers, with the store reopened in each worker; no hang."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import scene_seed_store

torch = pytest.importorskip("torch")
from torch.utils.data import DataLoader  # noqa: E402

from pbdata.dataset import TransitionView  # noqa: E402
from pbdata.errors import SchemaError, StoreError  # noqa: E402
from pbdata.store import Store  # noqa: E402
from pbdata.torch import TransitionDataset, collate, measure  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
# Wall-clock limit of a loader run in a subprocess: a deadlocked worker or main process fails the
# test instead of hanging CI (a healthy run takes a few seconds, spawn workers import torch).
HANG_LIMIT_S = 180


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return scene_seed_store(tmp_path_factory.mktemp("torch_ds"))


def assert_bitwise_equal(got: dict, want: dict) -> None:
    """Same keys in the same order, same dtype and shape, same bytes."""
    assert list(got) == list(want)
    for key, a in want.items():
        t, a = got[key], np.asarray(a)
        assert isinstance(t, torch.Tensor), key
        assert t.dtype == torch.from_numpy(a).dtype and tuple(t.shape) == a.shape, key
        assert t.numpy().tobytes() == np.ascontiguousarray(a).tobytes(), key


@pytest.mark.parametrize("window,k,in_memory,collate_fn", [("recent", 3, False, None), ("first", 2, True, collate),
                                                           ("all", 5, False, collate), ("none", 1, True, None),
                                                           ("recent", 3, True, collate)])
def test_loader_batches_equal_the_view_in_the_main_process(store, window, k, in_memory, collate_fn):
    """With num_workers=0 and a shuffled order, each batch equals TransitionView.batch of its rows,
    read from zarr or from fields held in memory, with default_collate or pbdata.torch.collate."""
    ds = TransitionDataset(store.path, window=window, k=k, in_memory=in_memory)
    view = TransitionView(store, window=window, k=k)
    np.testing.assert_array_equal(ds.history, view.history)
    order = np.random.default_rng(3).permutation(len(ds))
    loader = DataLoader(ds, batch_size=16, sampler=order.tolist(), collate_fn=collate_fn)
    n = 0
    for i, b in enumerate(loader):
        assert_bitwise_equal(b, view.batch(order[16 * i:16 * (i + 1)]))
        n += len(b["record"])
    assert n == len(view) == store.n_records - 1  # the one invalid record is no target


def test_one_item_is_a_batch_row_and_records_select_targets(store):
    """ds[i] is row i of the view's batch without the batch axis; records= picks the targets."""
    ds = TransitionDataset(store, records=np.arange(40, 80), window="recent", k=3)
    view = TransitionView(store, records=np.arange(40, 80), window="recent", k=3)
    b = view.batch([5])
    item = ds[5]
    assert_bitwise_equal({k: v[None] for k, v in item.items()}, b)
    assert item["record"].shape == () and item["hist_height_m"].shape == (3, 33, 25)
    assert_bitwise_equal(ds[-1], {k: v[0] for k, v in view.batch([len(view) - 1]).items()})
    with pytest.raises(IndexError):
        ds[len(ds)]
    items = [ds[i] for i in (4, 9)]  # a plain list of items (no batched read) goes to default_collate
    assert_bitwise_equal(collate(items), view.batch([4, 9]))


def test_pickling_drops_the_open_store_and_the_copy_reopens_it(store, monkeypatch):
    """A pickled dataset holds no Store (pickling one fails here); its copy opens one on first read."""
    ds = TransitionDataset(store.path)
    ds[0]  # the main process has read the store

    def refuse(self, protocol):
        raise AssertionError("an open Store was pickled")

    monkeypatch.setattr(Store, "__reduce_ex__", refuse)
    copy = pickle.loads(pickle.dumps(ds))
    in_memory = TransitionDataset(store.path, in_memory=True)
    in_memory[0]  # its fields are now held in memory: they stay behind too
    memory_copy = pickle.loads(pickle.dumps(in_memory))
    monkeypatch.undo()
    assert copy._view is None and memory_copy._view is None
    assert_bitwise_equal(copy[7], ds[7])
    assert_bitwise_equal(memory_copy[7], ds[7])
    assert copy._view.store is not ds._view.store
    assert len(pickle.dumps(in_memory)) < len(pickle.dumps(ds)) + 1000


def test_a_forked_process_reopens_the_store(store, monkeypatch):
    """A dataset that finds another process id (a fork worker) opens its own Store."""
    ds = TransitionDataset(store.path)
    before = ds.view.store
    monkeypatch.setattr(os, "getpid", lambda: -1)
    assert ds.view.store is not before
    assert_bitwise_equal(ds[3], {k: v[0] for k, v in TransitionView(store).batch([3]).items()})


def test_a_rewritten_store_stops_the_worker(store):
    """A worker that finds another content hash than the dataset saw raises one StoreError line."""
    worker_copy = pickle.loads(pickle.dumps(TransitionDataset(store.path)))
    worker_copy.content_hash = "0" * 64  # as if the store had been regenerated after pickling
    with pytest.raises(StoreError, match="content hash .* differs.*make a new TransitionDataset") as e:
        worker_copy[0]
    assert "\n" not in str(e.value)


def test_bad_window_budget_or_path_is_one_line(store, tmp_path):
    """An unknown window, a budget < 1 and a missing store each raise one line naming the fix."""
    cases = [(dict(store=store.path, window="latest"), SchemaError, "history window must be one of none, first"),
             (dict(store=store.path, k=0), SchemaError, "k must be an integer >= 1, got 0"),
             (dict(store=tmp_path / "missing.zarr"), StoreError, "no such store; create it with `pbdata generate")]
    for kwargs, error, match in cases:
        with pytest.raises(error, match=match) as e:
            TransitionDataset(**kwargs)
        assert "\n" not in str(e.value)


LOADER_SCRIPT = textwrap.dedent("""
    import sys, threading
    import numpy as np, torch
    from torch.utils.data import DataLoader
    from pbdata.dataset import TransitionView
    from pbdata.store import Store
    from pbdata.torch import TransitionDataset, collate

    path, context, window = sys.argv[1], sys.argv[2], sys.argv[3]
    k, epochs, in_memory = int(sys.argv[4]), int(sys.argv[5]), sys.argv[6] == "1"
    store = Store.open(path)
    view = TransitionView(store, window=window, k=k)
    ds = TransitionDataset(store, window=window, k=k, in_memory=in_memory)
    view.batch(np.arange(len(view)))  # the main process has read the store: zarr's IO thread runs
    ds[0]  # and the dataset holds an open store that fork workers inherit
    assert any(t.name == "zarr_io" for t in threading.enumerate()), "zarr's IO thread is not running"
    for epoch in range(epochs):  # workers start anew each epoch: a round of forks (or spawns) each
        order = np.random.default_rng(epoch).permutation(len(ds))
        collate_fn = collate if (epoch + in_memory) % 2 else None  # fork: default, then ours; spawn: ours
        loader = DataLoader(ds, batch_size=16, sampler=order.tolist(), num_workers=2,
                            multiprocessing_context=context, timeout=60, collate_fn=collate_fn)
        seen = 0
        for i, b in enumerate(loader):
            want = view.batch(order[16 * i:16 * (i + 1)])
            assert list(b) == list(want), (list(b), list(want))
            for key, a in want.items():
                t = b[key]
                assert t.dtype == torch.from_numpy(a).dtype, key
                assert t.numpy().tobytes() == np.ascontiguousarray(a).tobytes(), key
            seen += len(b["record"])
            view.batch(order[:4])  # the main process keeps reading while workers run
        assert seen == len(view), (seen, len(view))
    print("ok", len(view))
""")


@pytest.mark.parametrize("context,window,k,epochs,in_memory",
                         [("fork", "recent", 3, 2, False), ("spawn", "all", 4, 1, True)])
def test_two_workers_match_the_view_after_the_main_process_read_the_store(store, context, window, k, epochs,
                                                                          in_memory):
    """num_workers=2 under fork (after the main process read the store) and spawn (pickled, fields held
    in memory): every batch equals TransitionView.batch bit for bit; run in a subprocess under a
    wall-clock limit and a DataLoader timeout, so a deadlock fails instead of hanging."""
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    try:
        r = subprocess.run([sys.executable, "-c", LOADER_SCRIPT, str(store.path), context, window,
                            str(k), str(epochs), str(int(in_memory))],
                           capture_output=True, text=True, env=env, timeout=HANG_LIMIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"DataLoader with {context} workers hung: no result within {HANG_LIMIT_S} s")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["ok", str(store.n_records - 1)]


def test_measure_reports_samples_per_second_per_worker_count(store):
    """measure() gives a positive samples/s for 0 and 2 workers."""
    rates = measure(store.path, seconds=0.3, workers=(0, 2), batch_size=16, in_memory=True)
    assert set(rates) == {0, 2} and all(r > 0 for r in rates.values())


def test_no_other_pbdata_module_imports_torch():
    """Importing every pbdata module except pbdata.torch (and the torch relaxation kernel, loaded
    lazily by the perf module) leaves torch unloaded."""
    code = textwrap.dedent("""
        import importlib, pkgutil, sys
        import pbdata
        skip = {"pbdata.torch", "pbdata.generators.minislope.relax_torch"}
        for m in pkgutil.walk_packages(pbdata.__path__, "pbdata."):
            if m.name not in skip:
                importlib.import_module(m.name)
        print(sorted(m for m in sys.modules if m.split(".")[0] == "torch")[:3])
    """)
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]"
