"""Helpers shared by the training tests (a plain module: a conftest.py here would shadow
tests/conftest.py for ``from conftest import ...`` elsewhere)."""

from __future__ import annotations

from pathlib import Path

from synthetic_store import structured_store

from pbbench.train import TensorData
from pbdata.dataset import TransitionView

HISTORY = ("pilebelief", "convgru", "transformer")
SMOKE = dict(local_epochs=6, residual_epochs=4, rollout_epochs=1)
"""Stage epochs of the short trainings in these tests."""


def structured_data(folder: Path) -> TensorData:
    """Six matched groups of four variants with histories of up to three events, as tensors."""
    store = structured_store(folder / "s.zarr", seed=0, groups=6, variants=4, length=4)
    return TensorData.from_view(TransitionView(store, window="recent", k=3))
