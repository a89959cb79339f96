"""Evaluation protocols of the paper's tables; each a module (SPEC §7)."""
from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch

from pbbench.data import to_torch
from pbdata.dataset import TransitionView
from pbdata.errors import StoreError


def require_store(store, generator: str, needed_by: str, whole: bool = True) -> None:
    """Raise StoreError unless ``store`` was made by ``generator`` and (``whole``) holds its whole plan.

    generator: a store's exact generator ("minislope/tiles": generator and panel), or a prefix
    ending in "/" ("mpm/": any MPM preset). A store made before plans were recorded passes the
    completeness check (its plan is unknown); a partial one never does, since its targets are a
    prefix of the plan's and its scores would not be the protocol's.
    """

    made_by = store.meta.get("generator", "")
    fits = made_by.startswith(generator) if generator.endswith("/") else made_by == generator
    if not fits:
        want = f"{generator}*" if generator.endswith("/") else generator
        make = ("`pbdata generate mpm --out PATH`" if generator.startswith("mpm")
                else f"`pbdata generate minislope --panel {generator.split('/', 1)[1]} --out PATH`")
        raise StoreError(f"{store.path}: a store of generator {made_by!r}, not {want} (required by {needed_by}); "
                         f"pass one made with {make}")
    if whole and (partial := store.partial_problem()) is not None:
        raise StoreError(f"{partial}; refusing to score it for {needed_by}")


def predicted_batches(model, view: TransitionView, device: str = "cpu", batch_size: int = 64,
                      intervene: Callable[[dict], dict] | None = None) -> Iterator[tuple[dict[str, np.ndarray], object]]:
    """(numpy batch, ``model.predict_batch`` of it) for each batch of ``view``'s targets in order, in
    eval mode and without gradients. ``intervene`` edits the torch batch before prediction (evidence
    interventions); the numpy batch, whose targets are scored, is never edited."""
    model.eval()
    for b in view.batches(batch_size):
        batch = to_torch(b, device)
        if intervene is not None:
            batch = intervene(dict(batch))
        with torch.no_grad():  # left before the yield: grad mode is global, the caller's loop keeps its own
            pred = model.predict_batch(batch)
        yield b, pred
