"""Scores of the paper: joint error J (Eq. 5), J_real, utility (Eq. 9), regret, Top-1, pairwise;
and the within-group split of the error on matched panels (R^2 within groups, J_within).

numpy in, numpy out; shapes: B targets, A x L = 33 x 25 crop, C = 7 candidates.
"""

from __future__ import annotations

import numpy as np

from pbbench.errors import DataError
from pbdata.utility import utility  # noqa: F401  (re-exported: App. E utility)

J_HEIGHT_SCALE_M = 0.08
J_OUTCOME_SCALES = np.array([1.5, 100.0, 0.5, 0.5])  # [m3, kN, m3, m3], paper Eq. 5
J_REAL_HEIGHT_SCALE_M = 0.1443
J_REAL_VOLUME_SCALE_M3 = 0.2127


def height_mae_m(pred_m: np.ndarray, target_m: np.ndarray, valid: np.ndarray) -> float:
    """Mean |error| over valid cells pooled across targets; (B, A, L) each."""
    v = valid.astype(bool)
    if not v.any():
        raise DataError("height_mae_m: no valid cell")
    return float(np.abs(pred_m - target_m)[v].mean())


def target_height_mae_m(pred_m: np.ndarray, target_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B,) mean |error| over each target's valid cells (0 for a target without one); (B, A, L) each."""
    v = valid.astype(bool)
    return np.where(v, np.abs(pred_m - target_m), 0).sum((1, 2)) / np.maximum(v.sum((1, 2)), 1)


def outcome_mae(pred: np.ndarray, target: np.ndarray, measured: np.ndarray | None = None) -> np.ndarray:
    """(4,) per-output MAE over targets whose channel is measured; (B, 4) each."""
    m = np.ones_like(target, bool) if measured is None else measured.astype(bool)
    err = np.where(m, np.abs(pred - target), 0.0)
    return err.sum(0) / np.maximum(m.sum(0), 1)


def joint_error(e_height_m: float, e_outcome: np.ndarray) -> float:
    """J = 0.5 (e_H / 0.08 m + 0.25 sum_j e_rj / c_j), c = [1.5 m3, 100 kN, 0.5 m3, 0.5 m3]."""
    return float(0.5 * (e_height_m / J_HEIGHT_SCALE_M + 0.25 * np.sum(np.asarray(e_outcome) / J_OUTCOME_SCALES)))


def joint_error_real(e_height_m: float, e_volume_m3: float) -> float:
    """J_real = 0.5 (e_H / 0.1443 m + e_V / 0.2127 m3) (paper App. D)."""
    return float(0.5 * (e_height_m / J_REAL_HEIGHT_SCALE_M + e_volume_m3 / J_REAL_VOLUME_SCALE_M3))


def within_group_mask(groups: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Entries valid in every member of their matched group; valid (B, ...), groups (B,) int ids.

    Rows of group id < 0 (unmatched records) and groups of one member (no within-group
    variation) are False throughout.
    """
    g = np.asarray(groups)
    v = np.asarray(valid, bool)
    _, inv, counts = np.unique(g, return_inverse=True, return_counts=True)
    invalid = np.zeros((len(counts),) + v.shape[1:], np.int64)  # (G, ...) members invalid at an entry
    np.add.at(invalid, inv, ~v)
    keep_row = ((g >= 0) & (counts[inv] >= 2)).reshape((-1,) + (1,) * (v.ndim - 1))  # (B, 1, ...)
    return (invalid[inv] == 0) & keep_row


def _group_mean(x: np.ndarray, groups: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each row's group mean of x (B, ...) over the members where ``mask``; 0 where no member is."""
    _, inv = np.unique(np.asarray(groups), return_inverse=True)
    shape = (inv.max() + 1,) + x.shape[1:]
    sums, counts = np.zeros(shape), np.zeros(shape)
    np.add.at(sums, inv, np.where(mask, x, 0.0))
    np.add.at(counts, inv, mask)
    return (sums / np.maximum(counts, 1))[inv]


def within_group_r2(pred: np.ndarray, target: np.ndarray, groups: np.ndarray,
                    valid: np.ndarray | None = None) -> float:
    """R^2 = 1 - SSE_within / SS_within of pred against target, each centred by its own group mean.

    pred, target, valid: (B, ...) (e.g. (B,) for an outcome channel, (B, A, L) for dH); pooled
    over the entries valid in every member of the group (``within_group_mask``). 0 for a
    predictor that is constant within each group (the best current-only model), 1 for a perfect
    one, negative where the within-group part of the prediction adds error; NaN when the targets
    do not vary within any group.
    """
    m = within_group_mask(groups, np.ones(target.shape, bool) if valid is None else valid)
    pc = pred - _group_mean(pred, groups, m)
    tc = target - _group_mean(target, groups, m)
    ss = float((tc[m] ** 2).sum())
    return 1.0 - float(((pc - tc)[m] ** 2).sum()) / ss if ss > 0 else float("nan")


def group_mean_corrected(pred: np.ndarray, target: np.ndarray, groups: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """pred (B, ...) with its group mean replaced by the targets' group mean where ``mask``.

    pred - mean_group(pred) + mean_group(target): the between-group error removed, the
    within-group part of the prediction kept. ``mask`` from ``within_group_mask``.
    """
    return np.where(mask, pred - _group_mean(pred, groups, mask) + _group_mean(target, groups, mask), pred)


def within_group_joint_error(delta_m: np.ndarray, target_delta_m: np.ndarray, target_valid: np.ndarray,
                             outcome: np.ndarray, target_outcome: np.ndarray, target_measured: np.ndarray,
                             groups: np.ndarray) -> float:
    """J_within: J of the group-mean-corrected predictions, the error only history (belief) can remove.

    delta_m, target_delta_m, target_valid: (B, A, L); outcome, target_outcome, target_measured:
    (B, 4); groups: (B,) matched-group ids. Cells and outcome channels count where valid (measured)
    in every member of the group. A predictor constant within each group scores the J of the
    groups' target means; a perfect one scores 0.
    """
    mh = within_group_mask(groups, target_valid)  # (B, A, L)
    mr = within_group_mask(groups, target_measured)  # (B, 4)
    if not mh.any():
        raise DataError("within_group_joint_error: no cell valid in every member of a group of two or more")
    e_h = height_mae_m(group_mean_corrected(delta_m, target_delta_m, groups, mh), target_delta_m, mh)
    e_r = outcome_mae(group_mean_corrected(outcome, target_outcome, groups, mr), target_outcome, mr)
    return joint_error(e_h, e_r)


def decision_scores(score: np.ndarray, true_utility: np.ndarray) -> dict[str, float]:
    """Regret, Top-1 and pairwise accuracy of predicted scores (B, C) against true utilities (B, C).

    regret = U(oracle best) - U(selected); Top-1 = selected is an oracle best; pairwise = share of
    candidate pairs with distinct true utility whose order the scores reproduce (ties in score
    count half).
    """
    b = np.arange(len(score))
    selected = score.argmax(1)
    best = true_utility.max(1)
    regret = best - true_utility[b, selected]
    top1 = np.isclose(true_utility[b, selected], best)
    i, j = np.triu_indices(score.shape[1], 1)
    du = true_utility[:, i] - true_utility[:, j]
    ds = score[:, i] - score[:, j]
    distinct = du != 0
    agree = np.where(ds == 0, 0.5, (np.sign(du) == np.sign(ds)).astype(float))
    pairwise = agree[distinct].mean() if distinct.any() else float("nan")
    return {"regret": float(regret.mean()), "top1": float(top1.mean()), "pairwise": float(pairwise)}
