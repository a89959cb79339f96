"""Helpers shared by the world-model tests (a plain module: a conftest.py here would shadow
tests/conftest.py for ``from conftest import ...`` elsewhere)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from pbbench.models import LocalPrior, WorldModel, build_model

NAMES = ("local", "pilebelief", "convgru", "transformer")
HISTORY = ("pilebelief", "convgru", "transformer")


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Small CPU kernels: one thread avoids oversubscription on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def make_models(seed: int = 0) -> dict[str, WorldModel]:
    """All four models around one seeded prior, in eval mode."""
    torch.manual_seed(seed)
    prior = LocalPrior().eval()
    return {n: build_model(n, prior).eval() for n in NAMES}
