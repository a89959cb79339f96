"""Helpers shared by the world-model tests (a plain module: a conftest.py here would shadow
tests/conftest.py for ``from conftest import ...`` elsewhere)."""

from __future__ import annotations

import torch

from pbbench.models import LocalPrior, WorldModel, build_model

NAMES = ("local", "pilebelief", "convgru", "transformer")
HISTORY = ("pilebelief", "convgru", "transformer")


def make_models(seed: int = 0) -> dict[str, WorldModel]:
    """All four models around one seeded prior, in eval mode."""
    torch.manual_seed(seed)
    prior = LocalPrior().eval()
    return {n: build_model(n, prior).eval() for n in NAMES}
