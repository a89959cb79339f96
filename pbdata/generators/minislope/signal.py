"""Signal check of a matched panel: how much within-group outcome variance is explainable.

A current-only model sees identical inputs across a matched group, so its best prediction is
the group mean (within-group R^2 = 0). This check fits linear maps from within-group
deviations of (a) the hidden parameters (an oracle) and (b) the outcomes of the earlier scoops
in the same segment (what a history model can read) to within-group deviations of V and F,
on half of the groups, and reports R^2 on the other half (SPEC §5: report within-group R^2
against the group mean as the panel's signal check).
"""

from __future__ import annotations

import numpy as np

from pbdata.store import Store

ORACLE_SCALARS = ("repose_deg", "cohesion_kpa", "cutting_kpa", "density_kg_m3", "failure_height_m")
ORACLE_CROPS = ("support_depth_m", "loosened")


def _centre(x: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Subtract each group's mean; x (N, D), groups (N,)."""
    out = x.astype(np.float64).copy()
    for g in np.unique(groups):
        m = groups == g
        out[m] -= out[m].mean(0)
    return out


def _heldout_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int) -> float:
    """Fit y ~ x (within-group deviations, ridge-regularised) on half the groups; R^2 on the rest."""
    uniq = np.unique(groups)
    test_groups = np.random.default_rng(seed).permutation(uniq)[: len(uniq) // 2]
    test = np.isin(groups, test_groups)
    xc, yc = _centre(x, groups), _centre(y[:, None], groups)[:, 0]
    scale = xc[~test].std(0) + 1e-12
    xs = xc / scale
    a = xs[~test]
    w = np.linalg.solve(a.T @ a + 1e-3 * len(a) * np.eye(a.shape[1]), a.T @ yc[~test])
    resid = yc[test] - xs[test] @ w
    return float(1.0 - (resid**2).sum() / max((yc[test] ** 2).sum(), 1e-300))


def signal_check(store: Store, seed: int = 0) -> dict[str, float]:
    """Within-group held-out R^2 of V and F from hidden parameters and from earlier outcomes."""
    idx = store.index()
    targets = idx.index[idx["matched_group"] >= 0].to_numpy()
    if len(targets) < 8:
        raise ValueError(f"{store.path}: signal check needs matched targets; this panel has {len(targets)}")
    groups = idx.loc[targets, "matched_group"].to_numpy()
    y = store.read("outcome", targets).astype(np.float64)
    oracle = [store.read_hidden(n, targets)[:, None] for n in ORACLE_SCALARS]
    oracle += [store.read_hidden(n, targets).reshape(len(targets), -1).mean(1, keepdims=True) for n in ORACLE_CROPS]
    x_oracle = np.concatenate(oracle, 1)
    # the outcomes of each target's earlier scoops, oldest first (records are contiguous per episode)
    t_idx = idx.loc[targets, "scoop_index"].to_numpy()
    k = int(t_idx.min()) - 1
    if k < 1:
        raise ValueError(f"{store.path}: targets have no earlier scoops to read")
    # V and F of the earlier scoops: the response evidence (q and R are mostly zero and add only noise)
    hist = store.read("outcome", (targets[:, None] - np.arange(k, 0, -1)[None]).ravel())[:, :2]
    hist = hist.reshape(len(targets), -1)
    out = {}
    for j, name in ((0, "V"), (1, "F")):
        out[f"{name}_r2_oracle"] = _heldout_r2(x_oracle, y[:, j], groups, seed)
        out[f"{name}_r2_history"] = _heldout_r2(hist.astype(np.float64), y[:, j], groups, seed)
    out["groups"] = float(len(np.unique(groups)))
    return out
