"""Batch orders of the training stages (paper App. A.3)."""

from __future__ import annotations

import numpy as np

from pbbench.train import group_batches, record_batches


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
