"""World-model checkpoints as ``pbdata.views`` predictors (``pbdata view --model CKPT``).

pbdata never imports pbbench (data flows one way); it finds ``checkpoint_predictor`` through
the ``pilebelief.predictors`` entry point that this package declares in pyproject.toml.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.errors import MissingFileError
from pbbench.train import load_checkpoint


class CheckpointPredictor:
    """``batch (TransitionView keys, numpy) -> (delta_m (B, 33, 25) [m], outcome (B, 4))``."""

    def __init__(self, path: str | Path, device: str = "cpu"):
        self.model, payload = load_checkpoint(path, device)
        self.name, self.device = payload["model"], device

    @torch.no_grad()
    def __call__(self, batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        pred = self.model.predict_batch(to_torch(batch, self.device))
        return pred.delta_m.cpu().numpy(), pred.outcome.cpu().numpy()


def checkpoint_predictor(path: str | Path, device: str = "cpu") -> CheckpointPredictor:
    """Load a ``pbbench.train.save_checkpoint`` file as a predictor.

    Raises FileNotFoundError / ValueError with the path when it is missing or not a checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: no such checkpoint; `pbbench run` writes them under "
                                "runs/<scale>/ckpt/<key>/<model>/seed<s>/model.pt")
    try:
        return CheckpointPredictor(path, device)
    except Exception as e:  # a corrupt or foreign file: torch.load, unpickling or format errors
        # torch's own message for a damaged file is long or misleading ("invalid literal for int()"),
        # so name the file, the kind of failure and the fix instead
        raise MissingFileError(f"{path}: damaged or not a pbbench checkpoint ({type(e).__name__} while loading it); "
                         "pass a model.pt that `pbbench run` wrote under runs/<scale>/ckpt/") from None
