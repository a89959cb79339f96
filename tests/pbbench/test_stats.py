"""Intervals: Student t over independent units; a three-seed interval is wider than the seed range."""

import numpy as np
import pytest
from scipy import stats as sps

from pbbench import leaderboard as lb
from pbbench.stats import Interval, paired_t_interval, t_interval, t_test_p


def test_t_interval_by_hand():
    """mean +- t_{0.975, n-1} s / sqrt(n), with t and s computed here from their definitions."""
    v = np.array([0.29, 0.31, 0.30, 0.33, 0.27])
    ci = t_interval(v)
    half = sps.t.ppf(0.975, 4) * np.sqrt(((v - v.mean()) ** 2).sum() / 4) / np.sqrt(5)
    assert ci.mean == pytest.approx(0.30)
    assert (ci.low, ci.high) == pytest.approx((0.30 - half, 0.30 + half))
    assert ci.n == 5 and ci.method == "t over 5 seeds (df 4)"


def test_three_seed_interval_is_not_the_seed_range():
    """The defect a percentile bootstrap of 3 seed means had: its interval was exactly [min, max]."""
    v = [0.294192, 0.291324, 0.292024]
    ci = t_interval(v)
    assert ci.low < min(v) and ci.high > max(v)


def test_t_test_p_matches_scipy():
    v = np.array([0.3, -0.1, 0.5, 0.2, 0.1])
    assert t_test_p(v) == pytest.approx(sps.ttest_1samp(v, 0.0).pvalue)
    assert t_test_p([0.25, 0.25, 0.25]) == 0.0 and np.isnan(t_test_p([0.2]))


def test_one_value_has_no_interval_and_nan_propagates():
    one = t_interval([0.5])
    assert one.mean == 0.5 and np.isnan(one.low) and np.isnan(one.high) and one.excludes_zero() == 0
    assert np.isnan(t_interval([0.5, np.nan, 0.4]).low)
    with pytest.raises(ValueError, match="no values"):
        t_interval([])


def test_paired_interval_uses_the_pairing():
    """A shared per-seed offset cancels in the paired difference: the interval is tight and positive
    although the two unpaired intervals overlap."""
    offset = np.array([0.0, 0.1, -0.1, 0.2, -0.2])
    a, b = 1.0 + offset + np.array([0.011, 0.009, 0.010, 0.012, 0.008]), 1.0 + offset
    d = paired_t_interval(a, b)
    assert d.excludes_zero() == 1 and d.mean == pytest.approx(0.01)
    assert t_interval(a).low < t_interval(b).high  # unpaired: overlapping
    assert paired_t_interval(b, a).excludes_zero() == -1
    with pytest.raises(ValueError, match="equal counts"):
        paired_t_interval([1.0, 2.0], [1.0])


def test_excludes_zero_cases():
    assert Interval(0.0, -1.0, 1.0, 5, "t").excludes_zero() == 0
    assert Interval(1.0, 0.5, 1.5, 5, "t").excludes_zero() == 1
    assert Interval(-1.0, -1.5, -0.5, 5, "t").excludes_zero() == -1


def test_leaderboard_rows_carry_the_method_and_full_precision_values(tmp_path):
    prov = lb.provenance("pbbench run t --scale smoke", {}, {}, [0, 1, 2], "cpu", 0.1, "smoke", title="t")
    values = [0.1234567890123, 0.2, 0.3]
    lb.write("t", [lb.Row("A", "J", values), lb.Row("B", "diff", [1.0, 2.0, 4.0], unit="material")], prov,
             scale="smoke", out_dir=tmp_path)
    import csv

    rows = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert rows[0]["interval"] == "t over 3 seeds (df 2)" and rows[1]["interval"] == "t over 3 materials (df 2)"
    assert [float(x) for x in rows[0]["values"].split()] == values  # round trip without loss
    md = (tmp_path / "t.md").read_text()
    assert "Student-t interval" in md and "t over 3 materials (df 2)" in md
    env = prov["environment"]
    assert set(env["versions"]) >= {"python", "numpy", "numba", "zarr", "torch"} and env["cpu"]
