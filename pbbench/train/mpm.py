"""Training of one Newton/MPM fold (paper App. C.2): a local prior, then the recursive PileBelief
around it once per history window (the MPM tables' conditions). The transfer study's fine-tuned arm
(docs/transfer.md) is the same fold with stage one starting from a given local prior (``pretrained``).

Budget ``MPM_TRAIN``: 80 epochs, batch 16, AdamW 2e-4, weight decay 1e-5, clip 5, final epoch;
MAE scales 0.1 m, 0.2 m3, 20 kN (L1: smooth-L1 with a tiny beta); no matched groups in MPM.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pbbench.models import LocalModel, WorldModel
from pbbench.train.checkpoint import save_checkpoint
from pbbench.train.config import TrainConfig, configure_torch
from pbbench.train.data import TensorData
from pbbench.train.stages import fine_tune_local, train_history, train_local
from pbdata.dataset import TransitionView
from pbdata.store import Store

MPM_TRAIN = {
    "models": ("local", "pilebelief"), "local_epochs": 80, "residual_epochs": 80, "rollout_epochs": 0,
    "local_lr": 2e-4, "residual_lr": 2e-4, "batch_size": 16, "weight_decay": 1e-5, "grad_clip": 5.0,
    "outcome_norm": "fixed", "outcome_scales": (0.2, 20.0, 0.2, 0.2), "height_loss_scale_m": 0.1,
    "smooth_l1_beta": 1e-3, "matched_weight": 0.0,
}
"""``TrainConfig`` fields of the MPM budget (App. C.2)."""
MPM_MODEL = {
    # the recursive state: 32 channels on the 1 m tile grid (30 x 30 here; the paper's MPM grid is
    # 32 x 32), one raw event; output bounds 0.18 / 0.12 m
    "recursive": True, "raw_events": 1, "state_channels": 32,
    "residual": {"spatial_bound_m": 0.18, "response_bound_m": 0.12},
}
"""PileBelief config of the MPM protocol."""
CONDITIONS = {"Local": "none", "Fixed first three": "first", "Recent three": "recent"}
"""Table rows -> history window (k = 3); Local is the prior with empty memory."""
K = 3
"""History events per target."""


def train_fold(store: Store, train_records: np.ndarray, seed: int, device: str = "cpu", epoch_scale: float = 1.0,
               out_dir: str | Path | None = None, pretrained: LocalModel | None = None) -> dict[str, WorldModel]:
    """{condition: model} of one fold: one local prior, then the recursive PileBelief trained
    twice around it from the same initialisation and batch order, once per window.

    store: an MPM store (callers check it, e.g. ``RunContext.mpm_store``); checkpoints go to
    ``out_dir/<condition with _ for spaces>/seed<s>/model.pt`` when given. pretrained: a Local model
    (the transfer study's MiniSlope prior) that stage one fine-tunes (``fine_tune_local``: a copy, with
    the same budget, batch order and fixed outcome scales) instead of training a fresh seeded prior;
    the PileBelief stages are the same either way.
    """
    cfg = TrainConfig(seed=seed, device=device, epoch_scale=epoch_scale, model_configs={"pilebelief": MPM_MODEL},
                      **MPM_TRAIN)
    configure_torch(cfg)
    views = {w: TransitionView(store, train_records, window=w, k=K) for w in ("first", "recent")}
    data = {w: TensorData.from_view(v, device) for w, v in views.items()}
    # current inputs only: the window does not matter
    local = train_local(data["recent"], cfg)[0] if pretrained is None else fine_tune_local(pretrained, data["recent"], cfg)
    models = {"Local": local}
    for label, w in CONDITIONS.items():
        if w != "none":
            models[label], _ = train_history("pilebelief", local.prior, data[w], cfg)
    if out_dir is not None:
        extra = {"train_records": len(train_records)} | ({} if pretrained is None else {"pretrained": "minislope local prior"})
        for label, m in models.items():
            save_checkpoint(Path(out_dir) / label.replace(" ", "_") / f"seed{seed}" / "model.pt", m, cfg, extra)
    return models
