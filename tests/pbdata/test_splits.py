"""Splits, material folds, history windows (App. C.3), leakage, training-only statistics."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import scene_seed_store

from pbdata import splits


@pytest.fixture
def store(tmp_path):
    return scene_seed_store(tmp_path)


@pytest.mark.parametrize(
    "t, first, recent",
    [(1, [], []), (2, [1], [1]), (3, [1, 2], [1, 2]), (4, [1, 2, 3], [1, 2, 3]),
     (5, [1, 2, 3], [2, 3, 4]), (6, [1, 2, 3], [3, 4, 5]), (7, [1, 2, 3], [4, 5, 6]), (8, [1, 2, 3], [5, 6, 7])],
)
def test_windows_match_appendix_c(t, first, recent):
    """H_first = {1..min(3,t-1)}, H_recent = {max(1,t-3)..t-1}; they coincide at t = 4."""
    assert splits.window(t, "first") == first
    assert splits.window(t, "recent") == recent
    assert splits.window(t, "all") == list(range(1, t))


def test_segment_split_keeps_groups_whole_and_is_deterministic(store):
    """No (source, scenario, scene_seed) group straddles splits; same seed, same split."""
    idx = store.index()
    split = splits.segment_split(idx, seed=3)
    splits.check_grouping(idx, split)
    assert set(split) == {"train", "dev", "test"}
    np.testing.assert_array_equal(split, splits.segment_split(idx, seed=3))
    assert not np.array_equal(split, splits.segment_split(idx, seed=4))
    # 12 scene seeds of 16 records each; greedy filling of 0.7 / 0.15 / 0.15 gives 8 / 2 / 2 groups
    # for every seed (an integer count, so no margin is needed)
    assert [int((split == n).sum()) for n in ("train", "dev", "test")] == [128, 32, 32]


def test_check_grouping_rejects_a_straddling_split(store):
    """A split that separates the two segments of one scene seed is refused."""
    idx = store.index()
    split = np.where(idx["episode_id"] == 0, "train", "test")
    with pytest.raises(ValueError, match="straddles"):
        splits.check_grouping(idx, split)


def test_material_folds_hold_out_each_group_entirely(store):
    """Leave-one-material-group-out: test = all of one group, train = the rest."""
    idx = store.index()
    folds = splits.material_folds(idx)
    assert [f.held_out for f in folds] == [1400, 1475, 1550]
    for f in folds:
        assert set(idx.loc[f.test, "material_group"]) == {f.held_out}
        assert f.held_out not in set(idx.loc[f.train, "material_group"])
        assert len(f.train) + len(f.test) == len(idx)


@pytest.mark.parametrize("kind", ["first", "recent", "all"])
def test_history_is_causal_valid_and_within_segment(store, kind):
    """A history never holds its target, a later event, an invalid event or another segment."""
    idx = store.index()
    targets = np.arange(len(idx))
    hist = splits.history(idx, targets, kind, k=3)
    for r, row in zip(targets, hist):
        h = row[row >= 0]
        assert r not in h
        assert (idx.loc[h, "episode_id"] == idx.loc[r, "episode_id"]).all()
        assert (idx.loc[h, "scoop_index"] < idx.loc[r, "scoop_index"]).all()
        assert idx.loc[h, "valid"].all()
        assert np.all(np.diff(idx.loc[h, "scoop_index"].to_numpy()) > 0)
    # episode 3 has scoop 6 invalid: recent window of scoop 8 = {5, 6, 7} -> {5, 7}
    r8 = int(idx.index[(idx.episode_id == 3) & (idx.scoop_index == 8)][0])
    got = splits.history(idx, [r8], "recent")[0]
    assert list(idx.loc[got[got >= 0], "scoop_index"]) == [5, 7]


def test_normalisation_uses_training_records_only(store):
    """Statistics change when only dev/test outcomes change, never otherwise."""
    idx = store.index()
    split = splits.segment_split(idx, seed=0)
    train = idx.index[split == "train"]
    stats = splits.normalisation_stats(idx, train)
    idx2 = idx.copy()
    idx2.loc[split != "train", "bucket_volume_m3"] = 1e6
    assert splits.normalisation_stats(idx2, train) == stats
    idx2.loc[train[:5], "bucket_volume_m3"] = 1e6
    assert splits.normalisation_stats(idx2, train) != stats
