"""Metrics against hand-computed cases; bootstrap on a known distribution."""

import numpy as np
import pytest

from pbbench.protocols import metrics
from pbbench.stats import bootstrap_ci, paired_bootstrap_ci


def test_joint_error_by_hand():
    """J = 0.5 (0.04/0.08 + 0.25 (0.3/1.5 + 20/100 + 0.1/0.5 + 0.05/0.5)) = 0.5 (0.5 + 0.175) = 0.3375."""
    assert metrics.joint_error(0.04, np.array([0.3, 20.0, 0.1, 0.05])) == pytest.approx(0.3375)


def test_joint_error_real_by_hand():
    """J_real = 0.5 (0.1443/0.1443 + 0.2127/0.2127) = 1."""
    assert metrics.joint_error_real(0.1443, 0.2127) == pytest.approx(1.0)


def test_height_and_outcome_mae_use_masks():
    """Invalid cells and unmeasured channels do not count."""
    pred, target = np.zeros((2, 33, 25)), np.ones((2, 33, 25))
    valid = np.zeros((2, 33, 25), bool)
    valid[0, :2] = True
    target[1] = 100.0
    assert metrics.height_mae_m(pred, target, valid) == 1.0
    out = metrics.outcome_mae(np.zeros((2, 4)), np.array([[1.0, 2, 3, 4], [3, 4, 5, 6]]),
                              np.array([[True, True, True, False], [True, False, True, False]]))
    np.testing.assert_allclose(out, [2.0, 2.0, 4.0, 0.0])


def test_utility_by_hand():
    """U = 2 - 0.22*50/100 - 0.18*0.5 - 0.055*3 - 0.04*1.5 = 1.575."""
    action = np.array([0, 1, 3.0, 0.4, 1.5, 30, 0, 0])
    assert metrics.utility(np.array([2.0, 50.0, 0.1, 0.5]), action) == pytest.approx(1.575)


def test_decision_scores_by_hand():
    """Two states, three candidates: regrets 0 and 0.5; Top-1 1/2; pairwise 4.5/6."""
    u = np.array([[1.0, 0.5, 0.0], [1.0, 0.5, 0.0]])
    s = np.array([[3.0, 2.0, 1.0], [0.0, 1.0, 1.0]])
    d = metrics.decision_scores(s, u)
    assert d["regret"] == pytest.approx(0.25)
    assert d["top1"] == pytest.approx(0.5)
    # state 0: 3/3 pairs agree; state 1: (0,1) wrong, (0,2) wrong, (1,2) tie -> 0.5; total 3.5/6
    assert d["pairwise"] == pytest.approx(3.5 / 6)


def test_bootstrap_interval_covers_known_mean():
    """On 400 samples standardised to mean 2 and s.d. 1, the 95 % interval holds 2 and has width near 2*1.96/20."""
    # Standardised, so the interval's centre is 2 by construction: on raw N(2, 1) draws, 2 falls
    # outside the interval for about 1 data seed in 20 (seed 7 among 0..9). Spread over 10 seeds s
    # (default_rng(s) data, bootstrap seed s): (2 - lo) / (hi - lo) 0.48..0.51, width / (2*1.96/20)
    # 0.987..1.017.
    z = np.random.default_rng(0).normal(2.0, 1.0, 400)
    x = 2.0 + (z - z.mean()) / z.std()
    mean, lo, hi = bootstrap_ci(x, replicates=4000)
    assert mean == pytest.approx(2.0)
    assert lo < 2.0 < hi
    assert hi - lo == pytest.approx(2 * 1.96 / 20, rel=0.05)
    m, lo2, hi2 = paired_bootstrap_ci(x + 1.0, x)
    assert m == pytest.approx(1.0) and lo2 == pytest.approx(1.0) and hi2 == pytest.approx(1.0)
