"""Splits, material folds, history windows and training-split normalisation.

All functions take the store's index (``Store.index()``: one row per record, columns of
the scalar fields) so they never touch arrays they do not need.

History windows (paper App. C.3), for 1-based scoop index t and a budget of k = 3 events::

    H_first(t)  = {1, ..., min(k, t - 1)}
    H_recent(t) = {max(1, t - k), ..., t - 1}
    H_all(t)    = {1, ..., t - 1}          (the full causal stream, for MiniSlope models)

A window is chosen on scoop indices, then events that are not valid are dropped: a history
holds only valid, completed events of the target's own segment that end before it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from pbdata.errors import SchemaError
from pbdata.schema import OUTCOME_NAMES

GROUP_KEYS = ("source", "scenario", "scene_seed")
SPLITS = ("train", "dev", "test")
WINDOWS = ("none", "first", "recent", "all")


def group_ids(index: pd.DataFrame) -> np.ndarray:
    """(N,) int group number per record; one group per (source, scenario, scene_seed)."""
    return index.groupby(list(GROUP_KEYS), sort=True).ngroup().to_numpy()


def segment_split(
    index: pd.DataFrame,
    seed: int = 0,
    fractions: Mapping[str, float] | None = None,
) -> np.ndarray:
    """(N,) split name per record; whole (source, scenario, scene_seed) groups go to one split.

    Groups are shuffled by ``seed`` and assigned greedily so each split's record count
    approaches its fraction. If the store recorded a named assignment (field ``split``),
    use ``named_split`` instead.
    """
    fractions = dict(fractions or {"train": 0.7, "dev": 0.15, "test": 0.15})
    if set(fractions) - set(SPLITS) or not np.isclose(sum(fractions.values()), 1.0):
        raise SchemaError(f"fractions must use names {SPLITS} and sum to 1, got {fractions}")
    gid = group_ids(index)
    n_groups = int(gid.max()) + 1 if len(gid) else 0
    sizes = np.bincount(gid, minlength=n_groups)
    order = np.random.default_rng(seed).permutation(n_groups)
    names = list(fractions)
    targets = np.array([fractions[n] for n in names]) * len(gid)
    filled = np.zeros(len(names))
    assign = np.empty(n_groups, dtype=object)
    for g in order:
        # the split furthest below its target (relative) takes the next group
        k = int(np.argmin(filled / np.maximum(targets, 1e-9)))
        assign[g] = names[k]
        filled[k] += sizes[g]
    return assign[gid] if n_groups else np.array([], dtype=object)


def named_split(index: pd.DataFrame) -> np.ndarray:
    """(N,) split names recorded by the data source; checks groups do not straddle."""
    if "split" not in index:
        raise SchemaError("store has no named split (field 'split'); use segment_split")
    check_grouping(index, index["split"].to_numpy())
    return index["split"].to_numpy()


def check_grouping(index: pd.DataFrame, split: np.ndarray) -> None:
    """Raise if any (source, scenario, scene_seed) group appears in two splits."""
    per_group = pd.Series(split).groupby(group_ids(index)).nunique()
    if (per_group > 1).any():
        g = int(per_group.index[per_group > 1][0])
        raise SchemaError(f"split: group {g} {GROUP_KEYS} straddles splits; assign whole groups")


@dataclasses.dataclass(frozen=True)
class Fold:
    """Leave-one-material-group-out fold: record numbers for training and held-out testing."""

    held_out: int
    train: np.ndarray
    test: np.ndarray


def material_folds(index: pd.DataFrame) -> list[Fold]:
    """One fold per material group: every segment of that group held out (paper App. C.1)."""
    groups = np.sort(index["material_group"].unique())
    mg = index["material_group"].to_numpy()
    records = index.index.to_numpy()
    return [Fold(int(g), records[mg != g], records[mg == g]) for g in groups]


def window(t: int, kind: str, k: int = 3) -> list[int]:
    """Scoop indices of the history window for target scoop ``t`` (1-based), App. C.3."""
    if kind not in WINDOWS:
        raise SchemaError(f"history window must be one of {WINDOWS}, got {kind!r}")
    if t < 1:
        raise SchemaError(f"scoop index must be >= 1, got {t}")
    if kind == "none":
        return []
    if kind == "first":
        return list(range(1, min(k, t - 1) + 1))
    if kind == "recent":
        return list(range(max(1, t - k), t))
    return list(range(1, t))


def history(index: pd.DataFrame, targets: Sequence[int], kind: str, k: int = 3) -> np.ndarray:
    """(T, k) record numbers of each target's history, chronological, padded with -1.

    For ``all`` the window is the whole causal stream, of which the latest ``k`` events are
    kept, so callers bound memory with ``k``. Invalid events are dropped after windowing.
    """
    targets = np.asarray(targets, dtype=np.int64)
    ep = index["episode_id"].to_numpy()
    t_idx = index["scoop_index"].to_numpy()
    valid = index["valid"].to_numpy().astype(bool)
    # record number of (episode, scoop) for lookups; records of an episode are contiguous
    first_of_episode = pd.Series(index.index.to_numpy()).groupby(ep).min()
    out = np.full((len(targets), k), -1, dtype=np.int64)
    for row, r in enumerate(targets):
        base = int(first_of_episode[ep[r]])
        scoops = window(int(t_idx[r]), kind, k if kind != "all" else 10**9)
        chosen = [base + s - 1 for s in scoops if valid[base + s - 1]]
        chosen = chosen[-k:]
        out[row, : len(chosen)] = chosen
    return out


def normalisation_stats(index: pd.DataFrame, train: Sequence[int]) -> dict[str, list[float]]:
    """Outcome mean and std from valid, measured training records only (never dev/test)."""
    sub = index.loc[np.asarray(train)]
    sub = sub[sub["valid"].astype(bool)]
    mean, std = [], []
    for n in OUTCOME_NAMES:
        v = sub[n].to_numpy(dtype=np.float64)
        v = v[np.isfinite(v)]
        mean.append(float(v.mean()) if v.size else 0.0)
        std.append(float(v.std()) if v.size > 1 and v.std() > 0 else 1.0)
    return {"outcome_mean": mean, "outcome_std": std, "count": [int(len(sub))]}
