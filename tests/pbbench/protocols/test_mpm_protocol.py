"""MPM aggregation against hand-computed cases (paper App. C.2-C.4)."""

import numpy as np
import pandas as pd
import pytest

from pbbench.protocols import mpm


def _errors(rows):
    return pd.DataFrame(rows, columns=["material_group", "source", "scenario", "scene_seed", "h"])


def test_groups_then_materials_not_targets():
    """Material 1400: pile A has targets 1, 3 (mean 2), pile B has 10 -> (2 + 10) / 2 = 6;
    material 1850: one pile with 4 -> 4. Reported: (6 + 4) / 2 = 5, not the target mean 4.5."""
    e = _errors([(1400, "a", "s", 1, 1.0), (1400, "a", "s", 1, 3.0), (1400, "b", "s", 2, 10.0),
                 (1850, "a", "s", 3, 4.0)])
    assert mpm.per_material(e, "h").to_dict() == {1400: 6.0, 1850: 4.0}
    assert mpm.aggregate(e, "h") == 5.0
    assert e["h"].mean() == 4.5


def test_paired_material_interval_is_over_material_differences():
    a = _errors([(g, "a", "s", g, float(g) / 100 + 1.0) for g in (1400, 1475, 1550)])
    b = _errors([(g, "a", "s", g, float(g) / 100) for g in (1400, 1475, 1550)])
    mean, lo, hi = mpm.paired_material_ci(a, b, "h", replicates=2000)
    assert mean == pytest.approx(1.0) and lo == pytest.approx(1.0) and hi == pytest.approx(1.0)
    with pytest.raises(ValueError, match="materials differ"):
        mpm.paired_material_ci(a, b[b.material_group != 1550], "h")


def test_targets_start_at_the_fifth_valid_scoop_and_subset():
    idx = pd.DataFrame({"scoop_index": [3, 4, 5, 6, 7], "valid": [True, True, True, False, True],
                        "collection": ["initial", "added", "added", "added", "initial"]})
    assert mpm.target_mask(idx).tolist() == [False, False, True, False, True]
    assert mpm.target_mask(idx, {"collection": "added"}).tolist() == [False, False, True, False, False]
    assert np.array_equal(mpm.target_mask(idx, {"collection": "none"}), np.zeros(5, bool))
