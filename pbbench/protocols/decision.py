"""Offline decision: regret, Top-1, pairwise over 7 candidates (paper App. E).

A head per world model (``pbbench.models.decision_head``) is trained on the training states and
calibrated on the calibration states (``pbbench.train.train_decision_head``, ``calibrate``), then
evaluated here on the validation states; candidates of a state read one pre-action belief.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models.decision_head import DecisionConfig, DecisionFeatures, DecisionHead, features_from_batch
from pbbench.protocols.metrics import decision_scores
from pbbench.train import calibrate, train_decision_head
from pbdata.dataset import TransitionView
from pbdata.utility import utility


def decision_metrics(score: torch.Tensor, util: torch.Tensor) -> dict[str, float]:
    """Regret, top-1 accuracy and pairwise ordering accuracy of scores (B, C) against utilities (B, C)."""
    return decision_scores(score.detach().cpu().numpy(), util.detach().cpu().numpy())


@torch.no_grad()
def evaluate_head(head: DecisionHead, feats: DecisionFeatures, candidate_outcome: torch.Tensor) -> dict[str, float]:
    """Regret, top-1 and pairwise accuracy of the head's choices against simulated outcomes (B, C, 4)."""
    return decision_metrics(head(feats).score, utility(candidate_outcome, feats.action))


def _features(model, view: TransitionView, device: str, intervene=None):
    b = to_torch(view.batch(np.arange(len(view))), device)
    if intervene is not None:
        b = intervene(dict(b))
    with torch.no_grad():
        feats = features_from_batch(model, b, b["candidate_action"].float())
    return feats, b["candidate_outcome"].float()


_HEADS: dict[str, DecisionHead] = {}
"""Heads fitted in this process by ``_head_key``: table1 and fig-decision fit one head per (model,
seed) from the same features; the second reuses the first (fitting is deterministic, so the numbers
are those of fitting again)."""


def _head_key(model, train: TransitionView, calibration: TransitionView, seed: int, device: str,
              epochs: int | None) -> str:
    """Everything a fitted head depends on: the model's class, weights, buffers and read mode, both
    views' store, records and history window, the seed, device and epochs."""
    h = hashlib.sha256(f"{type(model).__qualname__}|{getattr(model, 'read_mode', '')}|{model.training}".encode())
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    for view in (train, calibration):
        h.update(f"{view.store.content_hash}|{view.window}|{view.k}".encode())
        h.update(np.asarray(view.records, dtype=np.int64).tobytes())
    h.update(f"{seed}|{device}|{epochs}".encode())
    return h.hexdigest()


def fit_head(model, train: TransitionView, calibration: TransitionView, seed: int, device: str = "cpu",
             epochs: int | None = None) -> DecisionHead:
    """``model``'s decision head trained on ``train`` and calibrated on ``calibration`` (App. E);
    a head this process fitted on the same inputs is returned again (``_HEADS``)."""
    key = _head_key(model, train, calibration, seed, device, epochs)
    if key not in _HEADS:
        cfg = DecisionConfig(seed=seed, **({} if epochs is None else {"epochs": epochs}))
        head, _ = train_decision_head(*_features(model, train, device), cfg)
        _HEADS[key] = calibrate(head, *_features(model, calibration, device))
    return _HEADS[key]


def regret(model, train: TransitionView, calibration: TransitionView, val: TransitionView, seed: int,
           device: str = "cpu", epochs: int | None = None, intervene=None) -> dict[str, float]:
    """Train, calibrate and evaluate one decision head for ``model``; ``intervene`` corrupts the
    validation evidence only (the head and world model stay fixed)."""
    return regret_variants(model, train, calibration, val, seed, device, epochs, {"": intervene})[""]


def regret_variants(model, train: TransitionView, calibration: TransitionView, val: TransitionView, seed: int,
                    device: str = "cpu", epochs: int | None = None,
                    variants: dict | None = None) -> dict[str, dict[str, float]]:
    """One head trained and calibrated once, evaluated on the validation states under each of
    ``variants`` ({name: intervention or None}); {name: regret, top1, pairwise}."""
    head = fit_head(model, train, calibration, seed, device, epochs)
    out = {}
    for name, fn in (variants or {"": None}).items():
        f_val, o_val = _features(model, val, device, fn)
        out[name] = evaluate_head(head, f_val, o_val)
    return out
