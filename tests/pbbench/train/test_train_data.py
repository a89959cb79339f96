"""Batch orders of the training stages (paper App. A.3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_store import structured_store

from pbbench.train import TensorData, group_batches, outcome_normalisation, record_batches
from pbdata import ops
from pbdata.dataset import TransitionView
from pbdata.store import Store


def test_group_batches_keep_matched_groups_whole():
    """Each batch holds eight whole groups plus a share of the unmatched rows; every row appears once."""
    groups = np.repeat(np.arange(20), 4)
    groups[-8:] = -1  # groups 18 and 19 become unmatched rows
    batches = group_batches(groups, 8, np.random.default_rng(0))
    rows = np.concatenate(batches)
    assert sorted(rows) == list(range(len(groups)))
    assert [len(set(groups[b][groups[b] >= 0])) for b in batches] == [8, 8, 2]
    for b in batches:
        g = groups[b]
        assert all((g == k).sum() == 4 for k in set(g[g >= 0]))
        assert 2 <= (g < 0).sum() <= 3
    plain = group_batches(np.full(10, -1), 8, np.random.default_rng(0), batch_size=4)
    assert [len(b) for b in plain] == [4, 4, 2]


def test_record_batches_visit_every_row_once_in_a_seeded_order():
    """record_batches shuffles all rows into batch_size pieces, the same order for the same rng seed."""
    a = record_batches(10, 4, np.random.default_rng(3))
    b = record_batches(10, 4, np.random.default_rng(3))
    assert [len(x) for x in a] == [4, 4, 2] and sorted(np.concatenate(a)) == list(range(10))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_training_normalisation_reads_the_stats_pbdata_saved(tmp_path, monkeypatch):
    """Targets from a view take their outcome mean/std from the store's saved statistics: the same
    float32 values as computing them from the tensors, and never recomputed once saved."""
    store = structured_store(tmp_path / "s.zarr", seed=0, groups=6, variants=4, length=4)
    smoke_panel = TransitionView(store, np.flatnonzero(store.index()["matched_group"] >= 0), window="recent", k=3)
    data = TensorData.from_view(smoke_panel)
    tensors = TensorData({k: data.tensors[k] for k in ("target_outcome", "target_outcome_measured")})
    stored = data.outcome_stats()
    assert all(torch.equal(a, b) for a, b in zip(stored, tensors.outcome_stats()))
    monkeypatch.setattr(ops, "compute_stats", lambda *a, **k: pytest.fail("recomputed saved statistics"))
    again = outcome_normalisation(smoke_panel.store, smoke_panel.records)
    assert all(torch.equal(a, b) for a, b in zip(stored, again))
    saved = Store.open(smoke_panel.store.path).annotation(ops.STATS_ATTR)
    assert ops.selection_key(smoke_panel.records) in saved["by_selection"]
