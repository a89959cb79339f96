"""Real excavation (paper Sec. 5.6.2, App. D): the real-data interface, its controls, segment-equal
errors and J_real.

The interface: the current pre-excavation crop and up to three completed interactions, each
encoded in its own scoop's local frame, and no planned-action parameters. Concretely every action
vector (current and historical) is zeroed, and every history event is laid over the current crop
(its transform replaced by the target's), so a model sees what happened in the last scoops'
frames as temporal context, not where they were; controller parameters are dropped.

Controls (App. D): *zero history* keeps the events present but zeroes their standardized
evidence (deformation and response features), so the trained correction branches run on zeros
with their biases, unlike the empty-history path; *matched shuffled history* gives each target
the completed history of another segment from the same acquisition date, of the same length, at
the record whose current crop is closest in statistics (``shuffled_history``).

Errors are per target — height: mean |dH_pred - dH| over cells valid before and after [m];
bucket: |V_pred - V| [m3] — averaged within each segment, then equally over segments
(``segment_mean``), and J_real = 0.5 (e_H / 0.1443 m + e_V / 0.2127 m3).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd
import torch

from pbbench.errors import DataError
from pbbench.protocols import predicted_batches
from pbbench.protocols.metrics import joint_error_real, target_height_mae_m
from pbdata.dataset import TransitionView

K = 3
"""Completed interactions a model receives."""


def interface(batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The real-data interface applied to a ``TransitionView`` batch (module docstring).

    action (B, 8) and hist_action (B, K, 8) become zeros; hist_transform (B, K, 3) becomes the
    target's transform where an event is present; controller keys are dropped.
    """
    out = {k: v for k, v in batch.items() if k not in ("controller", "hist_controller")}
    out["action"] = np.zeros_like(batch["action"])
    out["hist_action"] = np.zeros_like(batch["hist_action"])
    present = batch["hist_mask"][..., None]
    out["hist_transform"] = np.where(present, batch["transform"][:, None, :], 0.0).astype(batch["hist_transform"].dtype)
    return out


class RealView(TransitionView):
    """A ``TransitionView`` (recent window, k = 3) that serves the real-data interface; ``history``
    (T, K) replaces the causal history matrix (the shuffled control)."""

    def __init__(self, store, records, history: np.ndarray | None = None, k: int = K):
        super().__init__(store, records, window="recent", k=k)
        if history is not None:
            history = np.asarray(history, dtype=np.int64)
            if history.shape != self.history.shape:
                raise DataError(f"history must have shape {self.history.shape}, got {history.shape}")
            self.history = history

    def batch(self, rows) -> dict[str, np.ndarray]:
        return interface(super().batch(rows))


def zero_evidence(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The zero-history control: events stay present and valid, their deformation and outcomes
    (hence the response features, outcome / c) are zero."""
    return batch | {"hist_deformation_m": torch.zeros_like(batch["hist_deformation_m"]),
                    "hist_outcome": torch.zeros_like(batch["hist_outcome"])}


def crop_statistics(view: TransitionView) -> np.ndarray:
    """(T, 2) mean and standard deviation of each target's valid current-crop heights [m]."""
    out = np.zeros((len(view), 2))
    for i in range(0, len(view), 256):
        rows = np.arange(i, min(len(view), i + 256))
        b = TransitionView.batch(view, rows)
        for j, (h, v) in enumerate(zip(b["height_m"], b["valid"])):
            x = h[v.astype(bool)]
            out[rows[j]] = (x.mean(), x.std()) if x.size else (np.nan, np.nan)
    return out


def shuffled_history(view: TransitionView, pool: TransitionView | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """(T, K) matched shuffled histories for the targets of ``view``, and counts of how they were matched.

    Donors are the targets of ``pool`` (default ``view``; table5 passes every valid record of the
    store: a completed history is an input, whichever split its segment trains or tests) in another
    segment with at least n completed events of their own, for a target with n > 0; preferred in this
    order: same acquisition date (``collection``) and exactly n events, same date and more, any date
    and exactly n, any date and more. Within the first non-empty tier the donor's current-crop mean
    and spread are closest to the target's (sum of differences over their spreads across the pool;
    ties to the lower record number). The donor's last n events become the target's history, so a
    target's own segment never supplies it. Targets without history keep an empty one. Counts: per
    tier, "none" (no donor at all) and "no_history".
    """
    pool = view if pool is None else pool
    index = view.index
    ep, col = index["episode_id"].to_numpy(), index["collection"].astype(str).to_numpy()
    seg_t, date_t = ep[view.records], col[view.records]
    seg_p, date_p = ep[pool.records], col[pool.records]
    len_t, len_p = (view.history >= 0).sum(1), (pool.history >= 0).sum(1)
    stats_t, stats_p = crop_statistics(view), crop_statistics(pool)
    scale = np.nanstd(stats_p, 0)
    scale = np.where(scale > 0, scale, 1.0)
    order = np.argsort(pool.records, kind="stable")  # ties go to the lower record number
    seg_p, date_p, len_p, stats_p = seg_p[order], date_p[order], len_p[order], stats_p[order]
    out = np.full_like(view.history, -1)
    counts = dict.fromkeys(("same_date_same_length", "same_date_longer", "any_date_same_length", "any_date_longer",
                            "none", "no_history"), 0)
    for t in range(len(view)):
        n = len_t[t]
        if n == 0:
            counts["no_history"] += 1
            continue
        other, same = seg_p != seg_t[t], date_p == date_t[t]
        exact, longer = len_p == n, len_p > n
        d = np.nan_to_num(np.abs(stats_p - stats_t[t]) / scale, nan=np.inf).sum(1)
        for tier, mask in (("same_date_same_length", other & same & exact), ("same_date_longer", other & same & longer),
                           ("any_date_same_length", other & exact), ("any_date_longer", other & longer)):
            if mask.any():
                donor = order[np.flatnonzero(mask)[np.argmin(d[mask])]]
                events = pool.history[donor]
                out[t, :n] = events[events >= 0][-n:]
                counts[tier] += 1
                break
        else:
            counts["none"] += 1
    return out, counts


def segment_mean(errors: pd.DataFrame, metric: str) -> float:
    """Mean of ``metric`` within each segment (``episode_id``), then equally over segments."""
    if errors.empty:
        raise DataError("segment_mean: no targets")
    return float(errors.groupby("episode_id", sort=True)[metric].mean().mean())


def per_segment(errors: pd.DataFrame, metric: str) -> pd.Series:
    """Mean of ``metric`` per segment (``episode_id``), sorted by segment."""
    return errors.groupby("episode_id", sort=True)[metric].mean()


@torch.no_grad()
def target_errors(model, view: TransitionView, device: str = "cpu", intervene=None) -> pd.DataFrame:
    """Per-target errors: record, episode_id, height_m (valid-cell MAE of dH), volume_m3 (|V error|, NaN
    where V was not logged)."""

    rows = []
    for b, pred in predicted_batches(model, view, device, 64, intervene):
        rows.append(prediction_errors(b, pred.delta_m.cpu().numpy(), pred.outcome.cpu().numpy()))
    return pd.concat(rows, ignore_index=True)


def prediction_errors(labels: Mapping[str, np.ndarray], delta_m: np.ndarray, outcome: np.ndarray) -> pd.DataFrame:
    """Per-target errors of predicted dH ``delta_m`` (T, A, L) and ``outcome`` (T, 4; only V is scored)
    against ``labels`` (``record``, ``episode_id`` and the ``target_*`` of a ``RealView`` batch), as
    ``target_errors`` returns them; ``pbbench score`` uses it too."""
    h = target_height_mae_m(delta_m, labels["target_delta_m"], labels["target_valid"])
    # a target without a logged bucket volume has no volume error (NaN: left out of its segment's mean)
    vol = np.where(labels["target_outcome_measured"][:, 0], np.abs(outcome[:, 0] - labels["target_outcome"][:, 0]),
                   np.nan)
    return pd.DataFrame({"record": labels["record"], "episode_id": labels["episode_id"], "height_m": h,
                         "volume_m3": vol})


def scores(errors: pd.DataFrame) -> dict[str, float]:
    """Segment-equal height_mm, volume_m3 and J_real of per-target errors."""
    h, v = segment_mean(errors, "height_m"), segment_mean(errors, "volume_m3")
    return {"height_mm": 1000.0 * h, "volume_m3": v, "J_real": joint_error_real(h, v)}
