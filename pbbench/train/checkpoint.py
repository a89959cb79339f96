"""World-model checkpoints (nanoGPT style: weights with the configs that rebuild them) and the
content key of the checkpoint and result caches.

A checkpoint is a ``torch.save`` dict: ``format`` (``CHECKPOINT_FORMAT``), ``model`` (its
name), ``model_config``, ``prior_config``, ``train_config`` (``TrainConfig.to_dict``),
``state_dict`` and ``extra`` (losses, training record count).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from pbbench.models import LocalPrior, WorldModel, build_model
from pbbench.models.local import LocalConfig
from pbbench.train.config import TrainConfig
from pbbench.train.ddp import is_writer

CHECKPOINT_FORMAT = "pbbench-checkpoint/1"


def key_of(*parts: Any) -> str:
    """Short content key of JSON-able parts (16 hex digits of the SHA-256 of their sorted-key JSON)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_checkpoint(path: str | Path, model: WorldModel, cfg: TrainConfig | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write model weights with everything needed to rebuild it (nanoGPT style).

    Under DDP only rank 0 writes; the other ranks hold the same weights and return the path."""
    path = Path(path)
    if not is_writer():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": model.name,
        "model_config": model.config.to_dict(),
        "prior_config": model.prior.config.to_dict(),
        "train_config": cfg.to_dict() if cfg is not None else None,
        "state_dict": model.state_dict(),
        "extra": dict(extra or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[WorldModel, dict[str, Any]]:
    """Rebuild a model from ``save_checkpoint`` output; returns (model in eval mode, payload)."""
    payload = torch.load(Path(path), map_location=device, weights_only=False)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} file (format {payload.get('format')!r})")
    prior = LocalPrior(LocalConfig.from_dict(payload["prior_config"]))
    model = build_model(payload["model"], prior, payload["model_config"], copy_prior=False)
    model.load_state_dict(payload["state_dict"], strict=True)
    if payload["model"] != "local":  # history models, built-in or plug-in, wrap a frozen prior
        model.freeze_prior()
    return model.to(device).eval(), payload
