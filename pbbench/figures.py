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


# ---- figures of benchmark results, drawn from the leaderboard rows (mean and 95 % interval over seeds)


def _by(rows) -> dict[tuple[str, str], dict]:
    return {(r.group, r.metric): r.summary() for r in rows}


def _err(s: dict) -> tuple[float, float]:
    lo, hi = s["ci95_low"], s["ci95_high"]
    if np.isnan(lo) or np.isnan(hi):  # one seed: no interval
        return 0.0, 0.0
    return s["ours"] - lo, hi - s["ours"]


def rollout_curves(rows, out: Path, command: str) -> list[Path]:
    """Fig. 4a: J_1:h against horizon h per model and intervention; right, the height-only control."""
    plt = _plt()
    s = _by(rows)
    arms = list(dict.fromkeys(r.group for r in rows if r.metric.startswith("J_1:")))
    hs = sorted({int(r.metric.split(":")[1]) for r in rows if r.metric.startswith("J_1:")})
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True, gridspec_kw={"width_ratios": [2.2, 1]})
    for arm in arms:
        mean = np.array([s[(arm, f"J_1:{h}")]["ours"] for h in hs])
        err = np.array([_err(s[(arm, f"J_1:{h}")]) for h in hs]).T
        style = "--" if "," in arm else "-"
        ax[0].errorbar(hs, mean, yerr=err, marker="o", ls=style, capsize=3, label=arm)
    ax[0].set_xlabel("horizon h (steps)")
    ax[0].set_ylabel("J_1:h (mean over steps 1..h)")
    ax[0].set_xticks(hs)
    ax[0].legend(fontsize=8)
    ax[0].set_title("observation-free rollout")
    ctrl = [r for r in rows if r.metric == "height_mm_step5"]
    for i, r in enumerate(ctrl):
        ax[1].scatter(np.full(len(r.values), i), r.values, color="0.4", zorder=3, s=14)
        ax[1].bar(i, np.mean(r.values), 0.6, alpha=0.7)
    ax[1].set_xticks(range(len(ctrl)), [r.group.replace(" (height-only feedback)", "") for r in ctrl])
    ax[1].set_ylabel("5th-step height MAE [mm]")
    ax[1].set_title("height-only feedback (dots: seeds)")
    return _save(fig, out, command)


def decision_bars(rows, out: Path, command: str) -> list[Path]:
    """Fig. 4b-d: regret, Top-1 and pairwise accuracy per model and intervention."""
    plt = _plt()
    s = _by(rows)
    arms = list(dict.fromkeys(r.group for r in rows))
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    for a, metric, label in zip(ax, ("regret", "top1", "pairwise"), ("regret (lower is better)", "Top-1 accuracy",
                                                                     "pairwise accuracy")):
        mean = [s[(arm, metric)]["ours"] for arm in arms]
        err = np.array([_err(s[(arm, metric)]) for arm in arms]).T
        a.bar(range(len(arms)), mean, yerr=err, capsize=3, color=["C0" if "," not in g else "C3" for g in arms])
        a.set_xticks(range(len(arms)), [g.replace("PileBelief, ", "PB, ") for g in arms], rotation=30, ha="right",
                     fontsize=8)
        a.set_title(label)
    return _save(fig, out, command)


def persistence(rows, out: Path, command: str) -> list[Path]:
    """Fig. 3: (a) memory-structure controls, (b) revisit zero vs correct memory, (c) latest-event-only
    cache at the ten-interaction endpoint, with the recursive-vs-replay counts in the title."""
    plt = _plt()
    s = _by(rows)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    arms = [r.group for r in rows if r.metric == "height_mm" and not r.group.startswith("Revisit")]
    ax[0].bar(range(len(arms)), [s[(g, "height_mm")]["ours"] for g in arms],
              yerr=np.array([_err(s[(g, "height_mm")]) for g in arms]).T, capsize=3)
    ax[0].set_xticks(range(len(arms)), arms, rotation=15, fontsize=8)
    ax[0].set_ylabel("height MAE [mm]")
    ax[0].set_title("(a) memory structure")
    for group, color in (("Revisit: Zero memory", "C3"), ("Revisit: PileBelief (correct memory)", "C0")):
        gaps = [1, 20]
        mean = [s[(group, f"height_mm_gap{g}")]["ours"] for g in gaps]
        err = np.array([_err(s[(group, f"height_mm_gap{g}")]) for g in gaps]).T
        ax[1].errorbar(gaps, mean, yerr=err, marker="o", capsize=3, color=color, label=group.split(": ")[1])
    ax[1].set_xticks([1, 20])
    ax[1].set_xlabel("intervening actions before the revisit")
    ax[1].set_ylabel("height MAE [mm]")
    ax[1].legend(fontsize=8)
    ax[1].set_title("(b) revisit")
    e = "Ten-interaction endpoint"
    keys = ("height_mm_full_state", "height_mm_latest_event_only")
    ax[2].bar([0, 1], [s[(e, k)]["ours"] for k in keys], yerr=np.array([_err(s[(e, k)]) for k in keys]).T, capsize=3,
              color=["C0", "C3"])
    ax[2].set_xticks([0, 1], ["recursive state", "latest event only"])
    ax[2].set_ylabel("endpoint height MAE [mm]")
    rep = "Recursive vs replay"
    ax[2].set_title(f"(c) {s[(rep, 'recursive_updates')]['ours']:.0f} vs {s[(rep, 'replay_updates')]['ours']:.0f} "
                    f"updates; max |diff| {s[(rep, 'max_abs_diff_delta_m')]['ours']:.1e} m", fontsize=9)
    return _save(fig, out, command)


def mpm_material_bars(rows, out: Path, command: str) -> list[Path]:
    """MPM per held-out material (table7): height, bucket and force errors of Local, Fixed first
    three and Recent three, bars with 95 % intervals over seeds."""
    plt = _plt()
    s = _by(rows)
    conditions = ("Local", "Fixed first three", "Recent three")
    groups = sorted({r.group.split(" ", 1)[0] for r in rows if r.group.split(" ", 1)[0].isdigit()}, key=int)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    x = np.arange(len(groups))
    for a, metric, label in zip(ax, ("height_mm", "V_l", "F_kn"), ("height MAE [mm]", "bucket MAE [L]", "force MAE [kN]")):
        for j, c in enumerate(conditions):
            keys = [(f"{g} {c}", metric) for g in groups]
            a.bar(x + (j - 1) * 0.27, [s[k]["ours"] for k in keys], 0.27, yerr=np.array([_err(s[k]) for k in keys]).T,
                  capsize=2, label=c)
        a.set_xticks(x, groups)
        a.set_xlabel("held-out material group [kg/m3]")
        a.set_ylabel(label)
    ax[0].legend(fontsize=8)
    return _save(fig, out, command)
