"""Paper-style figures from stores (matplotlib, Agg): the ambiguity pair (Fig. 1) and a terrain
transition with removal and deposition (Fig. 5b style). Each is saved as PNG and PDF with the
command that made it in the PNG metadata and a sidecar ``.txt``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pbdata.store import Store
from pbdata.utility import utility

DELTA_LIMIT_M = 0.4  # colour range of dH maps: blue removal, orange deposition


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _delta_cmap():
    from matplotlib.colors import LinearSegmentedColormap

    return LinearSegmentedColormap.from_list("removal_deposition", ["#1f4e9c", "#f7f7f7", "#e8761b"])


def _save(fig, out: Path, command: str) -> list[Path]:
    out.parent.mkdir(parents=True, exist_ok=True)
    png, pdf = out.with_suffix(".png"), out.with_suffix(".pdf")
    fig.savefig(png, dpi=130, metadata={"Software": command})
    fig.savefig(pdf)
    out.with_suffix(".txt").write_text(command + "\n")
    _plt().close(fig)
    return [png, pdf]


def _targets(store: Store) -> np.ndarray:
    idx = store.index()
    return idx.index[idx["matched_group"] >= 0].to_numpy()


def ambiguity(store: Store, out: Path, command: str) -> list[Path]:
    """Fig. 1: identical current crop and action, different hidden response and history ->
    different bucket volume, deformation and best candidate."""
    plt = _plt()
    rec = _targets(store)[:2]
    pre, post = store.read("pre_height_m", rec), store.read("post_height_m", rec)
    outcome = store.read("outcome", rec)
    util = utility(store.read("candidate_outcome", rec), store.read("candidate_action", rec))
    fig, ax = plt.subplots(1, 4, figsize=(13, 3.4), constrained_layout=True)
    im = ax[0].imshow(pre[0].T, origin="lower", cmap="terrain")
    ax[0].set_title("current crop (identical in A and B)")
    fig.colorbar(im, ax=ax[0], label="height [m]")
    for j, name in enumerate("AB"):
        d = np.nan_to_num(post[j] - pre[j])
        im = ax[1 + j].imshow(d.T, origin="lower", cmap=_delta_cmap(), vmin=-DELTA_LIMIT_M, vmax=DELTA_LIMIT_M)
        ax[1 + j].set_title(f"world {name}: dH, V = {outcome[j, 0]:.2f} m3")
    fig.colorbar(im, ax=ax[1:3], label="dH [m] (blue removal, orange deposition)")
    x = np.arange(util.shape[1])
    ax[3].bar(x - 0.2, util[0], 0.4, label="A")
    ax[3].bar(x + 0.2, util[1], 0.4, label="B")
    ax[3].set_xlabel("candidate")
    ax[3].set_ylabel("utility U")
    ax[3].set_title(f"best: A -> {util[0].argmax()}, B -> {util[1].argmax()}")
    ax[3].legend()
    _label_crops(ax[:3])
    return _save(fig, out, command)


def terrain_transition(store: Store, out: Path, command: str, record: int | None = None) -> list[Path]:
    """Fig. 5b style: pre and post crops and signed dH of one transition."""
    plt = _plt()
    if record is None:  # the record with the largest bucket volume among valid ones
        idx = store.index()
        record = int(idx[idx["valid"]]["bucket_volume_m3"].idxmax())
    pre, post = store.read("pre_height_m", [record])[0], store.read("post_height_m", [record])[0]
    v = store.read("outcome", [record])[0]
    fig, ax = plt.subplots(1, 3, figsize=(10, 3.4), constrained_layout=True)
    lo, hi = np.nanmin([pre, post]), np.nanmax([pre, post])
    for a, h, title in ((ax[0], pre, "pre height"), (ax[1], post, "post height")):
        im = a.imshow(h.T, origin="lower", cmap="terrain", vmin=lo, vmax=hi)
        a.set_title(title)
    fig.colorbar(im, ax=ax[:2], label="height [m]")
    im = ax[2].imshow(np.nan_to_num(post - pre).T, origin="lower", cmap=_delta_cmap(), vmin=-DELTA_LIMIT_M,
                      vmax=DELTA_LIMIT_M)
    ax[2].set_title(f"dH (V={v[0]:.2f} m3, F={v[1]:.0f} kN)")
    fig.colorbar(im, ax=ax[2], label="dH [m]")
    _label_crops(ax)
    return _save(fig, out, command)


def _label_crops(axes) -> None:
    for a in axes:  # images are drawn transposed: x along the heading, y to the left
        a.set_xlabel("along-track sample a")
        a.set_ylabel("lateral sample l")
