"""Scores of the paper: joint error J (Eq. 5), J_real, utility (Eq. 9), regret, Top-1, pairwise.

numpy in, numpy out; shapes: B targets, A x L = 33 x 25 crop, C = 7 candidates.
"""

from __future__ import annotations

import numpy as np

from pbdata.utility import utility  # noqa: F401  (re-exported: App. E utility)

J_HEIGHT_SCALE_M = 0.08
J_OUTCOME_SCALES = np.array([1.5, 100.0, 0.5, 0.5])  # [m3, kN, m3, m3], paper Eq. 5
J_REAL_HEIGHT_SCALE_M = 0.1443
J_REAL_VOLUME_SCALE_M3 = 0.2127


def height_mae_m(pred_m: np.ndarray, target_m: np.ndarray, valid: np.ndarray) -> float:
    """Mean |error| over valid cells pooled across targets; (B, A, L) each."""
    v = valid.astype(bool)
    if not v.any():
        raise ValueError("height_mae_m: no valid cell")
    return float(np.abs(pred_m - target_m)[v].mean())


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
