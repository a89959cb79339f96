"""Model-facing numpy view of a store: current input, causal history, targets; batched.

Shape letters: B batch, K history events, A = 33 along-track and L = 25 lateral crop samples.
A view reads only ``records/`` fields a deployed model could know before acting, plus the
completed events of its history; ``hidden/`` is never read. Controller parameters that the
store marks invisible (the MPM density-derived target load) are zeroed in current and
historical actions. NaN (invalid cells, unmeasured outcomes) becomes 0 with a mask beside it.

Batch keys and shapes::

    record, episode_id, scoop_index, matched_group        (B,)
    height_m, valid                                        (B, A, L)  pre-action crop
    action (B, 8), transform (B, 3), controller (B, 24)    [controller only if stored]
    hist_mask                                              (B, K)     event present
    hist_height_m, hist_valid, hist_deformation_m          (B, K, A, L)
    hist_action (B, K, 8), hist_transform (B, K, 3), hist_controller (B, K, 24)
    hist_outcome, hist_outcome_measured                    (B, K, 4)
    target_delta_m, target_valid                           (B, A, L)  post - pre
    target_outcome, target_outcome_measured                (B, 4)
    candidate_action (B, 7, 8), candidate_outcome (B, 7, 4)   [decision panels only; labels]
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from pbdata import splits
from pbdata.store import Store

_READ = (
    "pre_height_m",
    "post_height_m",
    "pre_valid",
    "post_valid",
    "action",
    "action_to_world",
    "outcome",
    "outcome_measured",
)


class TransitionView:
    """Targets (valid records by default) with their causal history windows.

    store: an open Store. records: candidate target record numbers (default: all).
    window: ``none | first | recent | all`` (see pbdata.splits); k: history budget.
    """

    def __init__(
        self,
        store: Store,
        records: Sequence[int] | np.ndarray | None = None,
        window: str = "recent",
        k: int = 3,
    ):
        self.store = store
        self.index = store.index()
        records = np.arange(store.n_records) if records is None else np.asarray(records, dtype=np.int64)
        valid = self.index["valid"].to_numpy().astype(bool)
        self.records = records[valid[records]]
        self.window, self.k = window, k
        self.history = splits.history(self.index, self.records, window, k)  # (T, K)
        self.has_controller = "controller" in store.fields
        self.has_candidates = "candidate_action" in store.fields

    def __len__(self) -> int:
        return len(self.records)

    def batch(self, rows: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """Collate targets ``rows`` (positions in this view) into one batch of arrays."""
        rows = np.asarray(rows, dtype=np.int64)
        targets = self.records[rows]  # (B,)
        hist = self.history[rows]  # (B, K)
        need = np.unique(np.concatenate([targets, hist[hist >= 0]]))
        cols = {n: self.store.read(n, need) for n in _READ}
        if self.has_controller:
            visible = self.store.read("controller_visible", need)
            cols["controller"] = np.where(visible, np.nan_to_num(self.store.read("controller", need)), 0.0)
        pos = {int(r): i for i, r in enumerate(need)}
        t = np.array([pos[int(r)] for r in targets])
        h = np.array([[pos.get(int(r), 0) for r in row] for row in hist]).reshape(hist.shape)
        hmask = hist >= 0

        pre_valid, post_valid = cols["pre_valid"], cols["post_valid"]
        pre = np.where(pre_valid, np.nan_to_num(cols["pre_height_m"]), 0).astype(np.float32)
        both = pre_valid & post_valid
        delta = np.where(both, np.nan_to_num(cols["post_height_m"] - cols["pre_height_m"]), 0).astype(np.float32)
        outcome = np.nan_to_num(cols["outcome"]).astype(np.float32)
        measured = cols["outcome_measured"] & ~np.isnan(cols["outcome"])
        m4 = hmask[..., None, None]
        out = {
            "record": targets,
            "episode_id": self.index["episode_id"].to_numpy()[targets],
            "scoop_index": self.index["scoop_index"].to_numpy()[targets],
            "matched_group": self.index["matched_group"].to_numpy()[targets],
            "height_m": pre[t],
            "valid": pre_valid[t],
            "action": cols["action"][t],
            "transform": cols["action_to_world"][t],
            "hist_mask": hmask,
            "hist_height_m": np.where(m4, pre[h], 0),
            "hist_valid": np.where(m4, both[h], False),
            "hist_deformation_m": np.where(m4, delta[h], 0),
            "hist_action": np.where(hmask[..., None], cols["action"][h], 0),
            "hist_transform": np.where(hmask[..., None], cols["action_to_world"][h], 0),
            "hist_outcome": np.where(hmask[..., None], outcome[h], 0),
            "hist_outcome_measured": np.where(hmask[..., None], measured[h], False),
            "target_delta_m": delta[t],
            "target_valid": both[t],
            "target_outcome": outcome[t],
            "target_outcome_measured": measured[t],
        }
        if self.has_candidates:
            out["candidate_action"] = self.store.read("candidate_action", targets)
            out["candidate_outcome"] = self.store.read("candidate_outcome", targets)
        if self.has_controller:
            out["controller"] = cols["controller"][t].astype(np.float32)
            out["hist_controller"] = np.where(hmask[..., None], cols["controller"][h], 0).astype(np.float32)
        return out

    def batches(self, batch_size: int, shuffle: bool = False, seed: int = 0) -> Iterator[dict[str, np.ndarray]]:
        """Yield batches over the whole view; ``shuffle`` permutes with ``seed``."""
        order = np.random.default_rng(seed).permutation(len(self)) if shuffle else np.arange(len(self))
        for i in range(0, len(order), batch_size):
            yield self.batch(order[i : i + batch_size])
