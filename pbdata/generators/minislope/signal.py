"""Signal report of a MiniSlope panel: how much of each outcome the hidden state decides, and how
much of that the interactions reveal (the question a benchmark of persistent world models rests on).

A current-only model sees identical inputs across a matched group, so its best prediction is the
group mean. Everything below is about within-group deviations (each target minus its group's mean):

- ``within_share``: within-group sum of squares over the total sum of squares about the grand mean.
  What only belief can fix, as a share of all the error a predictor could make.
- ``r2``: held-out within-group R^2 (5-fold over groups, ridge regression on standardised
  within-group deviations) from
  - ``oracle_truth``: the noise-free outcome itself (V and F only; q, R and terrain change carry no
    noise, so their Bayes ceiling is 1). The ceiling any belief can reach.
  - ``oracle``: every hidden block together; ``material``, ``support``, ``loosened``,
    ``connectivity``: each block alone (``panels.HIDDEN_BLOCKS``). Crop fields enter as their mean
    over the target's sweep cells and over the whole crop; record-level features also enter squared
    and times each action component, because the physics is not linear.
  - ``history``: the outcomes of the target's earlier scoops (and their logs); ``history_actions``: the
    same plus their actions, the outcome per unit of action, the products with the target's action and
    with the group's mean outcome (the current-only prediction a hidden change scales).
- ``dH``: terrain change on the target's sweep cells (valid in every member), one row per (target,
  cell); hidden crop fields enter at the cell itself.
- ``gap_mm``: mean |current crop - the latest history record's post-action crop| where the two
  overlap (history crop resampled into the target's frame), per variant index.
- ``variant_effect``: mean within-group V deviation per variant index and its standard error.
- ``revisit_ceiling_mm`` (revisit panel): height MAE between the target's terrain change and the one
  simulated without the earlier disturbance's hidden trace: what a memory can buy at most over none.
"""

from __future__ import annotations

import numpy as np

from pbdata.generators.minislope.config import BucketConfig
from pbdata.generators.minislope.panels import HIDDEN_BLOCKS
from pbdata.schema import CROP_SHAPE, CropGrid
from pbdata.store import Store

OUTCOMES = ("V", "F", "q", "R")
FOLDS = 5
ALPHAS = (1e-3, 1e-2, 1e-1, 1.0)  # ridge strengths per sample on standardised features, chosen by inner CV


def _centre(x: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """x (N, D) minus each group's mean (groups (N,) integer labels)."""
    _, inv = np.unique(groups, return_inverse=True)
    sums = np.zeros((inv.max() + 1, x.shape[1]))
    np.add.at(sums, inv, x)
    counts = np.bincount(inv)[:, None]
    return x - (sums / counts)[inv]


def within_share(y: np.ndarray, groups: np.ndarray) -> float:
    """Within-group sum of squares over the total sum of squares about the grand mean; y (N,)."""
    yc = _centre(y[:, None], groups)[:, 0]
    total = ((y - y.mean()) ** 2).sum()
    return float((yc**2).sum() / total) if total > 0 else 0.0


def _ridge_fit(a: np.ndarray, y: np.ndarray, alphas: tuple[float, ...]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Ridge maps of standardised a (N, D) -> y (N,), one per alpha: (keep mask, scale, weights)."""
    scale = a.std(0)
    keep = scale > 1e-12
    z = a[:, keep] / scale[keep]
    gram, rhs = z.T @ z, z.T @ y
    eye = np.eye(z.shape[1])
    return [(keep, scale, np.linalg.solve(gram + alpha * len(z) * eye, rhs)) for alpha in alphas]


def _fold_ids(groups: np.ndarray, folds: int, seed: int) -> np.ndarray:
    uniq = np.unique(groups)
    fold_of = dict(zip(np.random.default_rng(seed).permutation(uniq), np.arange(len(uniq)) % folds))
    return np.array([fold_of[g] for g in groups])


def heldout_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int = 0) -> float:
    """Held-out within-group R^2 of a ridge map x (N, D) -> y (N,), FOLDS-fold over groups.

    Both sides are centred per group; each fold is predicted by a map fitted on the others, whose
    ridge strength is chosen among ``ALPHAS`` by an inner cross-validation on those others only;
    the R^2 pools the held-out predictions (1 - SSE / SS of the centred y)."""
    xc = _centre(np.asarray(x, np.float64), groups)
    yc = _centre(np.asarray(y, np.float64)[:, None], groups)[:, 0]
    fold = _fold_ids(groups, FOLDS, seed)
    pred = np.zeros_like(yc)
    for f in range(FOLDS):
        test = fold == f
        if not test.any() or test.all():
            continue
        train = np.flatnonzero(~test)
        inner = _fold_ids(groups[train], FOLDS - 1, seed + 1 + f)
        sse = np.zeros(len(ALPHAS))
        for g in range(FOLDS - 1):
            fit, val = train[inner != g], train[inner == g]
            for i, (keep, scale, w) in enumerate(_ridge_fit(xc[fit], yc[fit], ALPHAS)):
                sse[i] += ((yc[val] - (xc[val][:, keep] / scale[keep]) @ w) ** 2).sum()
        keep, scale, w = _ridge_fit(xc[train], yc[train], (ALPHAS[int(np.argmin(sse))],))[0]
        pred[test] = (xc[test][:, keep] / scale[keep]) @ w
    ss = (yc**2).sum()
    return float(1.0 - ((yc - pred) ** 2).sum() / ss) if ss > 0 else float("nan")


def _expand(x: np.ndarray, action: np.ndarray) -> np.ndarray:
    """x (N, D) with x^2 and x times each action component (travel, depth, speed, curl) appended."""
    xs = (x - x.mean(0)) / (x.std(0) + 1e-12)
    acts = action[:, 2:6]
    acts = (acts - acts.mean(0)) / (acts.std(0) + 1e-12)
    return np.concatenate([x, xs**2] + [xs * acts[:, [j]] for j in range(acts.shape[1])], 1)


def sweep_cells(action: np.ndarray, width_m: float | None = None) -> np.ndarray:
    """(N, 33, 25) bool: crop samples over the swept strip 0 <= u <= travel, |v| <= width / 2 (default:
    the configured bucket width)."""
    width_m = BucketConfig().width_m if width_m is None else width_m

    g = CropGrid()
    u = g.u0_m + g.du_m * np.arange(CROP_SHAPE[0])
    v = g.v0_m + g.dv_m * np.arange(CROP_SHAPE[1])
    along = (u[None, :] >= 0.0) & (u[None, :] <= action[:, 2:3])
    return along[:, :, None] & (np.abs(v) <= 0.5 * width_m)[None, None, :]


def _resample(src: np.ndarray, src_tf: np.ndarray, dst_tf: np.ndarray) -> np.ndarray:
    """Bilinear resampling of crops src (N, A, L) (NaN invalid) from frames src_tf (N, 3) [x, y, heading]
    into the sample points of frames dst_tf (N, 3); NaN where any support sample is invalid or outside."""
    g = CropGrid()
    na, nl = CROP_SHAPE
    u = g.u0_m + g.du_m * np.arange(na)
    v = g.v0_m + g.dv_m * np.arange(nl)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    out = np.full(src.shape, np.nan)
    for i in range(len(src)):
        ex, ey, h = dst_tf[i]
        x = ex + uu * np.cos(h) - vv * np.sin(h)
        y = ey + uu * np.sin(h) + vv * np.cos(h)
        sx, sy, sh = src_tf[i]
        du_ = (x - sx) * np.cos(sh) + (y - sy) * np.sin(sh)
        dv_ = -(x - sx) * np.sin(sh) + (y - sy) * np.cos(sh)
        fa = (du_ - g.u0_m) / g.du_m
        fl = (dv_ - g.v0_m) / g.dv_m
        a0 = np.floor(fa).astype(int)
        l0 = np.floor(fl).astype(int)
        inside = (a0 >= 0) & (a0 < na - 1) & (l0 >= 0) & (l0 < nl - 1)
        a0c, l0c = np.clip(a0, 0, na - 2), np.clip(l0, 0, nl - 2)
        ta, tl = fa - a0c, fl - l0c
        s = src[i]
        val = ((1 - ta) * (1 - tl) * s[a0c, l0c] + ta * (1 - tl) * s[a0c + 1, l0c]
               + (1 - ta) * tl * s[a0c, l0c + 1] + ta * tl * s[a0c + 1, l0c + 1])  # fmt: skip
        out[i] = np.where(inside, val, np.nan)
    return out


def signal_report(store: Store, seed: int = 0) -> dict:
    """The report of the module docstring for one matched panel store."""
    idx = store.index()
    targets = idx.index[idx["matched_group"] >= 0].to_numpy()
    if len(targets) < 8:
        raise ValueError(f"{store.path}: the signal report needs matched targets; this panel has {len(targets)}")
    groups = idx.loc[targets, "matched_group"].to_numpy()
    t_idx = idx.loc[targets, "scoop_index"].to_numpy()
    k = int(t_idx.min()) - 1
    if k < 1:
        raise ValueError(f"{store.path}: targets have no earlier scoops to read")
    y = store.read("outcome", targets).astype(np.float64)
    action = store.read("action", targets).astype(np.float64)
    hidden_names = set(store.meta["hidden_fields"])
    sweep = sweep_cells(action)
    pre = store.read("pre_height_m", targets).astype(np.float64)
    post = store.read("post_height_m", targets).astype(np.float64)
    dh = post - pre

    # record-level features of each hidden block
    crops: dict[str, np.ndarray] = {}
    blocks: dict[str, np.ndarray] = {}
    for block, names in HIDDEN_BLOCKS.items():
        cols = []
        for n in names:
            if n not in hidden_names:
                continue
            a = store.read_hidden(n, targets).astype(np.float64)
            if a.ndim == 1:
                cols.append(a[:, None])
            else:
                crops[n] = a
                on_sweep = np.where(sweep, a, 0.0).sum((1, 2)) / np.maximum(sweep.sum((1, 2)), 1)
                cols += [on_sweep[:, None], np.nanmean(a.reshape(len(a), -1), 1, keepdims=True)]
        if cols:
            blocks[block] = np.concatenate(cols, 1)
    feats = {b: _expand(x, action) for b, x in blocks.items()}
    feats["oracle"] = np.concatenate([feats[b] for b in blocks], 1)
    # the earlier scoops of each target's episode, oldest first (records are contiguous per episode)
    hist_rows = (targets[:, None] - np.arange(k, 0, -1)[None]).ravel()
    h_out = store.read("outcome", hist_rows).astype(np.float64).reshape(len(targets), k, 4)
    h_act = store.read("action", hist_rows).astype(np.float64).reshape(len(targets), k, 8)
    # outcomes and their logs (the physics is multiplicative: volume ~ force limit / resistance)
    logs = np.log(np.maximum(h_out[:, :, :2], [0.01, 1.0]))
    hist = np.concatenate([h_out.reshape(len(targets), -1), logs.reshape(len(targets), -1)], 1)
    per_unit = np.concatenate([logs[:, :, :1] - np.log(h_act[:, :, 2:3] * h_act[:, :, 3:4]),
                               logs[:, :, 1:2] - np.log(h_act[:, :, 3:4])], 2).reshape(len(targets), -1)
    feats["history"] = hist
    # the group's mean outcome is what a current-only model predicts; a hidden change scales it (a
    # softer ground gives a deeper cut in proportion), so the evidence also enters multiplied by it.
    # Constant within a group, it carries nothing about which member deviates which way.
    group_mean = y - _centre(y, groups)
    scaled = np.concatenate([logs.reshape(len(targets), -1) * group_mean[:, [0]],
                             logs.reshape(len(targets), -1) * group_mean[:, [1]]], 1)
    feats["history_actions"] = np.concatenate([_expand(np.concatenate([hist, per_unit], 1), action), scaled,
                                               h_act[:, :, 2:6].reshape(len(targets), -1)], 1)

    out: dict = {"targets": int(len(targets)), "groups": int(len(np.unique(groups))), "within_share": {}, "r2": {}}
    truth = {"V": "bucket_volume_true_m3", "F": "peak_force_true_kn"}
    for j, name in enumerate(OUTCOMES):
        out["within_share"][name] = within_share(y[:, j], groups)
        r2 = {}
        if name in truth:
            yt = store.read_hidden(truth[name], targets).astype(np.float64)
            yc, tc = _centre(y[:, [j]], groups)[:, 0], _centre(yt[:, None], groups)[:, 0]
            r2["oracle_truth"] = float(1.0 - ((yc - tc) ** 2).sum() / (yc**2).sum())
        for f, x in feats.items():
            r2[f] = heldout_r2(x, y[:, j], groups, seed)
        out["r2"][name] = r2

    # terrain change on the sweep cells valid in every member of the group: one row per (target, cell)
    member_ok = np.isfinite(dh) & sweep
    ok_all = np.zeros_like(member_ok)
    for g in np.unique(groups):
        m = groups == g
        ok_all[m] = member_ok[m].all(0)[None]
    ti, ai, li = np.nonzero(ok_all)
    dh_rows = dh[ti, ai, li]
    cell_group = groups[ti] * 10_000 + ai * 100 + li  # member cells of one group at one crop sample
    out["within_share"]["dH"] = within_share(dh_rows, cell_group)
    r2 = {}
    cell_blocks = {}
    for block, names in HIDDEN_BLOCKS.items():
        cols = [crops[n][ti, ai, li][:, None] for n in names if n in crops]
        cols += [blocks[block][ti]] if block in blocks else []
        if cols:
            cell_blocks[block] = np.concatenate(cols, 1)
    act_rows = action[ti]
    cell_feats = {b: _expand(x, act_rows) for b, x in cell_blocks.items()}
    cell_feats["oracle"] = np.concatenate(list(cell_feats.values()), 1)
    pos = np.stack([ai, li], 1).astype(np.float64)
    cell_feats["history"] = feats["history"][ti]
    cell_feats["history_actions"] = np.concatenate([feats["history_actions"][ti],
                                                    feats["history"][ti] * pos[:, :1]], 1)
    for f, x in cell_feats.items():
        r2[f] = heldout_r2(x, dh_rows, cell_group, seed)
    out["r2"]["dH"] = r2
    out["dH_cells"] = int(len(dh_rows))

    # current crop against the target's own latest history surface, and the variant-index effect
    last_rows = targets - 1
    last_post = store.read("post_height_m", last_rows).astype(np.float64)
    seen = _resample(last_post, store.read("action_to_world", last_rows), store.read("action_to_world", targets))
    both = np.isfinite(seen) & np.isfinite(pre)
    gap = np.where(both, np.abs(seen - pre), 0.0).sum((1, 2)) / np.maximum(both.sum((1, 2)), 1)
    variant = np.zeros(len(targets), int)
    for g in np.unique(groups):
        m = np.flatnonzero(groups == g)
        variant[m] = np.arange(len(m))
    vc = _centre(y[:, [0]], groups)[:, 0]
    out["gap_mm"], out["variant_effect"] = {}, {}
    for v in np.unique(variant):
        m = variant == v
        out["gap_mm"][int(v)] = float(1000 * gap[m].mean())
        out["variant_effect"][int(v)] = {"mean_m3": float(vc[m].mean()), "se_m3": float(vc[m].std(ddof=1) / np.sqrt(m.sum()))}
    # one-way ANOVA of the within-group V deviations on the variant index (variants are exchangeable by
    # construction, so a small p means an artefact of the panel builder)
    from scipy import stats

    out["variant_anova_p"] = float(stats.f_oneway(*[vc[variant == v] for v in np.unique(variant)]).pvalue)
    out["history_overlap_frac"] = float(both.sum() / max(np.isfinite(pre).sum(), 1))
    out["current_valid_frac"] = float(np.isfinite(pre).mean())

    if "delta_without_change_m" in hidden_names:
        cf = store.read_hidden("delta_without_change_m", targets).astype(np.float64)
        okc = np.isfinite(cf) & np.isfinite(dh)
        out["revisit_ceiling_mm"] = float(1000 * np.abs(cf - dh)[okc].mean())
    return out


# the gates a paper-scale matched panel must pass (docs/minislope.md, "Signal")
GATES = {
    "dH within-group share >= 0.30": lambda r: r["within_share"]["dH"] >= 0.30,
    "dH history R2 >= 0.30": lambda r: max(r["r2"]["dH"]["history"], r["r2"]["dH"]["history_actions"]) >= 0.30,
    "V oracle R2 >= 0.85": lambda r: r["r2"]["V"]["oracle_truth"] >= 0.85,
    "F oracle R2 >= 0.85": lambda r: r["r2"]["F"]["oracle_truth"] >= 0.85,
    "V history R2 >= 0.6": lambda r: max(r["r2"]["V"]["history"], r["r2"]["V"]["history_actions"]) >= 0.6,
    "F history R2 >= 0.7": lambda r: max(r["r2"]["F"]["history"], r["r2"]["F"]["history_actions"]) >= 0.7,
    "V material R2 >= 0.3": lambda r: r["r2"]["V"]["material"] >= 0.3,
    "V or dH loosened R2 >= 0.15": lambda r: max(r["r2"]["V"]["loosened"], r["r2"]["dH"]["loosened"]) >= 0.15,
    "gap <= 30 mm in every variant": lambda r: max(r["gap_mm"].values()) <= 30.0,
    "no variant-index effect on V (ANOVA p >= 0.01)": lambda r: r["variant_anova_p"] >= 0.01,
}


def gates(report: dict) -> dict[str, bool]:
    """Each gate of ``GATES`` on a report of ``signal_report``."""
    return {name: bool(test(report)) for name, test in GATES.items()}


def signal_check(store: Store, seed: int = 0) -> dict[str, float]:
    """Flat summary of ``signal_report`` (the numbers ``pbdata info --signal`` prints)."""
    r = signal_report(store, seed)
    flat: dict[str, float] = {"groups": float(r["groups"])}
    for name, share in r["within_share"].items():
        flat[f"{name}_within_share"] = share
    for name, d in r["r2"].items():
        for f, v in d.items():
            flat[f"{name}_r2_{f}"] = v
    for v, g in r["gap_mm"].items():
        flat[f"gap_mm_variant{v}"] = g
    if "revisit_ceiling_mm" in r:
        flat["revisit_ceiling_mm"] = r["revisit_ceiling_mm"]
    return flat


def format_report(report: dict, title: str = "", gated: bool = True) -> str:
    """Markdown tables of one ``signal_report``, with its gate results when ``gated`` (the matched-variant
    panels; the revisit panel's pairs differ in their gap, not in what is hidden)."""
    lines = [f"### {title}", ""] if title else []
    lines.append(f"{report['targets']} targets in {report['groups']} matched groups; "
                 f"current crop valid {report['current_valid_frac']:.2f}, overlap with the latest history crop "
                 f"{report['history_overlap_frac']:.2f}.")
    lines += ["", "| outcome | within-group share | " + " | ".join(_R2_COLUMNS) + " |",
              "|---|---|" + "---|" * len(_R2_COLUMNS)]
    for name, r2 in report["r2"].items():
        cells = [f"{r2[c]:.3f}" if c in r2 else "1 (no noise)" for c in _R2_COLUMNS]
        lines.append(f"| {name} | {report['within_share'][name]:.3f} | " + " | ".join(cells) + " |")
    gap = ", ".join(f"variant {v}: {g:.1f} mm" for v, g in report["gap_mm"].items())
    eff = ", ".join(f"{v}: {e['mean_m3']:+.3f} ± {e['se_m3']:.3f}" for v, e in report["variant_effect"].items())
    lines += ["", f"Current crop vs own latest history surface: {gap}.",
              f"Within-group V deviation by variant index (m3, ± s.e.): {eff}; one-way ANOVA p = "
              f"{report['variant_anova_p']:.3f}."]
    if "revisit_ceiling_mm" in report:
        lines.append(f"Revisit ceiling (zero vs oracle memory, height MAE): {report['revisit_ceiling_mm']:.1f} mm.")
    if gated:
        lines += ["", "| gate | holds |", "|---|---|"]
        lines += [f"| {g} | {'yes' if ok else '**no**'} |" for g, ok in gates(report).items()]
    return "\n".join(lines) + "\n"


_R2_COLUMNS = ("oracle_truth", "oracle", "material", "support", "loosened", "connectivity", "history",
               "history_actions")
