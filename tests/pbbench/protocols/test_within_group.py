"""Within-group R^2 and J_within on synthetic matched groups; table1 and table2 report them."""

import csv

import numpy as np
import pytest

from pbbench import runner
from pbbench.protocols import metrics, onestep
from pbbench.tables import minislope

GROUPS, MEMBERS = 6, 4


def _panel(seed: int = 0) -> dict[str, np.ndarray]:
    """Synthetic targets of GROUPS matched groups of MEMBERS: group offsets plus member deviations,
    a few invalid cells and one unmeasured F, in the layout of ``onestep.predictions``."""
    rng = np.random.default_rng(seed)
    group = np.repeat(np.arange(GROUPS), MEMBERS)  # (B,)
    b = len(group)
    delta = rng.normal(0.0, 0.05, (GROUPS, 33, 25))[group] + rng.normal(0.0, 0.02, (b, 33, 25))  # (B, A, L)
    outcome = rng.normal([2.0, 50.0, 0.1, 0.2], [0.5, 10.0, 0.05, 0.05], (GROUPS, 4))[group]  # (B, 4)
    outcome = outcome + rng.normal(0.0, [0.2, 5.0, 0.02, 0.02], (b, 4))
    valid = rng.random((b, 33, 25)) > 0.05
    measured = np.ones((b, 4), bool)
    measured[1, 1] = False  # group 0 drops out of F
    return {"group": group, "target_delta": delta, "target_valid": valid, "target_outcome": outcome,
            "target_measured": measured}


def _with_predictions(p: dict, delta: np.ndarray, outcome: np.ndarray) -> dict:
    return p | {"delta": delta, "outcome": outcome}


def _group_mean(x: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Each row's plain group mean (B, ...)."""
    return np.stack([x[group == g].mean(0) for g in group])


def test_group_mean_predictor_scores_zero_within_and_the_group_mean_j():
    """Predicting each group's target mean: R^2 within 0 for V, F, dH; J_within = J of that predictor
    on the cells (channels) valid in every member."""
    t = _panel()
    g = t["group"]
    dh_mean, r_mean = _group_mean(t["target_delta"], g), _group_mean(t["target_outcome"], g)
    s = onestep.within_group_scores(_with_predictions(t, dh_mean, r_mean))
    # on valid-everywhere cells the plain group mean is the masked one; elsewhere cells do not count
    assert s["R2_within_V"] == pytest.approx(0.0, abs=1e-12)
    assert s["R2_within_F"] == pytest.approx(0.0, abs=1e-12)
    assert s["R2_within_dH"] == pytest.approx(0.0, abs=1e-12)
    mh = metrics.within_group_mask(g, t["target_valid"])
    mr = metrics.within_group_mask(g, t["target_measured"])
    assert not mr[:MEMBERS, 1].any() and mr[MEMBERS:].all()  # an unmeasured member takes its group out of F
    want = metrics.joint_error(metrics.height_mae_m(dh_mean, t["target_delta"], mh),
                               metrics.outcome_mae(r_mean, t["target_outcome"], mr))
    assert s["J_within"] == pytest.approx(want, rel=1e-12)
    assert s["J_within"] > 0


def test_every_constant_within_group_predictor_has_the_same_j_within():
    """A current-only model predicts one value per group: whatever it is, J_within and R^2 are those of
    the group mean."""
    t = _panel()
    g = t["group"]
    rng = np.random.default_rng(1)
    const = _with_predictions(t, rng.normal(0, 0.1, (GROUPS, 33, 25))[g], rng.normal(0, 3.0, (GROUPS, 4))[g])
    mean = _with_predictions(t, _group_mean(t["target_delta"], g), _group_mean(t["target_outcome"], g))
    a, b = onestep.within_group_scores(const), onestep.within_group_scores(mean)
    assert a == pytest.approx(b, abs=1e-12)


def test_perfect_predictor_scores_one_within_and_zero_j_within():
    """Predictions equal to the targets: R^2 within 1 and J_within 0."""
    t = _panel()
    s = onestep.within_group_scores(_with_predictions(t, t["target_delta"].copy(), t["target_outcome"].copy()))
    assert s == pytest.approx({"R2_within_V": 1.0, "R2_within_F": 1.0, "R2_within_dH": 1.0, "J_within": 0.0},
                              abs=1e-12)


def test_a_constant_per_group_leaves_within_scores_unchanged():
    """Adding any constant per group (per cell, per channel) to the predictions changes J but neither
    R^2 within nor J_within."""
    t = _panel()
    g = t["group"]
    rng = np.random.default_rng(2)
    noisy = _with_predictions(t, t["target_delta"] + rng.normal(0, 0.03, t["target_delta"].shape),
                              t["target_outcome"] + rng.normal(0, [0.3, 8.0, 0.03, 0.03], (len(g), 4)))
    shifted = noisy | {"delta": noisy["delta"] + rng.normal(0, 0.2, (GROUPS, 33, 25))[g],
                       "outcome": noisy["outcome"] + rng.normal(0, [1.0, 20.0, 0.1, 0.1], (GROUPS, 4))[g]}
    a, b = onestep.within_group_scores(noisy), onestep.within_group_scores(shifted)
    assert a == pytest.approx(b, rel=1e-9)
    assert a["R2_within_V"] < 1.0 and a["J_within"] > 0.0  # noisy: not a perfect score
    assert onestep.scores(shifted)["J"] > onestep.scores(noisy)["J"]


def test_r2_within_is_negative_for_within_group_noise():
    """A model whose within-group deviations are pure noise does worse than the group mean: R^2 < 0."""
    t = _panel()
    g = t["group"]
    noise = np.random.default_rng(3).normal(0.0, 1.0, len(g))
    v = t["target_outcome"][:, 0]
    assert metrics.within_group_r2(_group_mean(v, g) + noise, v, g) < 0.0


def test_dh_pools_cells_valid_in_every_member_only():
    """A cell invalid in one member leaves the whole group's cell out of R^2 and J_within, however wild the
    prediction there; unmatched rows (group -1) and groups of one member count nowhere."""
    t = _panel()
    good = t["target_delta"] + np.random.default_rng(4).normal(0, 0.01, t["target_delta"].shape)
    t["target_valid"][0, 5, 5] = False
    t["target_valid"][1:MEMBERS, 5, 5] = True
    base = onestep.within_group_scores(_with_predictions(t, good, t["target_outcome"]))
    wild = good.copy()
    wild[1, 5, 5] = 100.0  # valid in member 1, not in member 0: not a common cell
    assert onestep.within_group_scores(_with_predictions(t, wild, t["target_outcome"])) == pytest.approx(base)
    mask = metrics.within_group_mask(np.array([-1, -1, 3, 4, 4]), np.ones((5, 2), bool))
    assert mask.tolist() == [[False, False]] * 3 + [[True, True]] * 2


@pytest.mark.parametrize("name", ["table1", "table2"])
def test_tables_report_within_group_rows_with_a_note(tmp_path_factory, name):
    """table1 (per model) and table2 (per arm) at smoke scale report R^2 within for V, F, dH and J_within
    beside every existing row, and the markdown explains them."""
    root = tmp_path_factory.getbasetemp() / "bench"  # test_runner.py's root: the models train once per session
    (md,) = runner.run(name, scale="smoke", seeds=1, progress=False, root=root)
    rows = {(r["group"], r["metric"]): r for r in csv.DictReader(open(md.with_suffix(".csv")))}
    labels = minislope.MODEL_LABELS.values() if name == "table1" else minislope.PAPER_TABLE2
    existing = ("J1", "J1:5", "regret", "top1", "pairwise") if name == "table1" else minislope.TABLE2_METRICS
    for label in labels:
        for m in (*existing, *onestep.WITHIN_GROUP_METRICS):
            assert (label, m) in rows
        j = float(rows[(label, "J1" if name == "table1" else "J")]["ours"])
        j_within = float(rows[(label, "J_within")]["ours"])
        assert 0.0 < j_within < 2 * j  # finite, on the scale of J
        for m in ("R2_within_V", "R2_within_F", "R2_within_dH"):
            r2 = float(rows[(label, m)]["ours"])
            assert np.isfinite(r2) and r2 <= 1.0
    assert onestep.WITHIN_GROUP_NOTE in md.read_text()
