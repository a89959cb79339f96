"""Fine-tuning of a MiniSlope-trained local prior on one Newton/MPM fold (the transfer study,
docs/transfer.md).

The fine-tuned arm differs from ``pbbench.train.mpm.train_fold`` in one thing: stage one starts
from a local prior trained on MiniSlope instead of a fresh seeded one. Everything else is the MPM
protocol's: budget ``MPM_TRAIN`` (80 epochs at AdamW 2e-4, batch 16, ...), the same batch order
(``derive_seed(seed, "local", "batches")``), the same loss, the recursive PileBelief of
``MPM_MODEL`` trained around the fine-tuned prior from its own seeded initialisation, once per
history window. Outcomes are normalised by the MPM protocol's fixed scales (mean 0; 0.2 m3,
20 kN, 0.2 m3, 0.2 m3): the pretrained outcome head's normalised outputs are re-read in MPM
units, so both arms minimise the same loss on the same targets.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from pbbench.models import LocalModel, WorldModel
from pbbench.train.checkpoint import save_checkpoint
from pbbench.train.config import TrainConfig, configure_torch, derive_seed
from pbbench.train.data import TensorData, record_batches
from pbbench.train.mpm import CONDITIONS, MPM_MODEL, MPM_TRAIN, K
from pbbench.train.stages import adamw, local_step, train_history
from pbdata.dataset import TransitionView
from pbdata.store import Store


def fine_tune_local(pretrained: LocalModel, data: TensorData, cfg: TrainConfig) -> LocalModel:
    """A copy of ``pretrained`` trained by stage one of ``cfg`` on ``data`` (``pretrained`` is untouched).

    The copy's outcome normalisation is set to ``cfg``'s fixed scales first (``cfg.outcome_norm``
    must be "fixed": a statistic of the new data would differ between the arms' folds only by name,
    and the MPM protocol uses none)."""
    if cfg.outcome_norm != "fixed":
        raise ValueError(f"fine_tune_local: outcome_norm must be 'fixed' (the MPM protocol's), got {cfg.outcome_norm!r}")
    model = copy.deepcopy(pretrained).to(cfg.device)
    model.prior.set_outcome_normalisation(torch.zeros(4), torch.tensor(cfg.outcome_scales))
    for p in model.prior.parameters():
        p.requires_grad_(True)
    model.train()
    opt = adamw(model.prior.parameters(), cfg.local_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, "local", "batches"))  # train_local's batch order
    for _epoch in range(cfg.epochs("local")):
        for b in record_batches(len(data), cfg.batch_size, rng):
            local_step(model, data.rows(b), opt, cfg)
    model.eval()
    return model


def fine_tune_fold(store: Store, train_records: np.ndarray, seed: int, pretrained: LocalModel, device: str = "cpu",
                   epoch_scale: float = 1.0, out_dir: str | Path | None = None) -> dict[str, WorldModel]:
    """{condition: model} of one fold as ``train_fold`` makes them, the local prior fine-tuned from
    ``pretrained`` (a MiniSlope Local model) instead of trained from a fresh initialisation.

    Checkpoints go to ``out_dir/<condition with _ for spaces>/seed<s>/model.pt`` when given."""
    cfg = TrainConfig(seed=seed, device=device, epoch_scale=epoch_scale, model_configs={"pilebelief": MPM_MODEL},
                      **MPM_TRAIN)
    configure_torch(cfg)
    data = {w: TensorData.from_view(TransitionView(store, train_records, window=w, k=K), device)
            for w in ("first", "recent")}
    local = fine_tune_local(pretrained, data["recent"], cfg)  # current inputs only: the window does not matter
    models: dict[str, WorldModel] = {"Local": local}
    for label, w in CONDITIONS.items():
        if w != "none":
            models[label], _ = train_history("pilebelief", local.prior, data[w], cfg)
    if out_dir is not None:
        for label, m in models.items():
            save_checkpoint(Path(out_dir) / label.replace(" ", "_") / f"seed{seed}" / "model.pt", m, cfg,
                            {"train_records": len(train_records), "pretrained": "minislope local prior"})
    return models
