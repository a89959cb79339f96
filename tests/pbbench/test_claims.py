"""Claims as paired tests read back from written leaderboards."""

import numpy as np

from pbbench import claims
from pbbench import leaderboard as lb

SEEDS = [0, 1, 2, 3, 4]
NOISE = np.array([0.01, -0.02, 0.015, -0.005, 0.0])  # shared per seed: cancels in every paired difference


def _write(out, name, cells: dict):
    prov = lb.provenance(f"pbbench run {name} --scale smoke", {"tiles": "h"}, {}, SEEDS, "cpu", 0.1, "smoke")
    rows = [lb.Row(g, m, list(v)) for (g, m), v in cells.items()]
    lb.write(name, rows, prov, scale="smoke", out_dir=out)


def _table1(pb_j1_offset: float):
    base = {"Local": 0.30, "ConvGRU": 0.28, "History Transformer": 0.27, "PileBelief": 0.26 + pb_j1_offset}
    cells = {}
    for g, j in base.items():
        cells[(g, "J1")] = j + NOISE
        cells[(g, "J1:5")] = j + 0.05 + NOISE
        cells[(g, "regret")] = j / 5 + NOISE / 10
    return cells


def test_claims_verdicts_follow_the_paired_intervals(tmp_path):
    _write(tmp_path, "table1", _table1(0.0))
    path = claims.write(tmp_path, "pbbench run claims --scale smoke")
    comps, verdicts = claims.evaluate({"table1": claims.read_board(tmp_path / "table1.csv")})
    by_number = {c["claim"]: c for c in verdicts}
    assert by_number[1]["verdict"] == "holds" and by_number[2]["verdict"] == "holds"
    assert by_number[3]["verdict"] == "not run" and by_number[9]["verdict"] == "not run"
    first = next(c for c in comps if c["comparison"] == "J1(Local) - J1(PileBelief)")
    assert abs(first["mean"] - 0.04) < 1e-12 and first["n"] == 5 and first["low"] > 0 and first["p"] < 1e-6
    text = path.read_text()
    assert "| 1 | holds | 9 of 9 |" in text and (tmp_path / "claims.csv").is_file()


def test_a_claim_against_the_data_does_not_hold(tmp_path):
    """PileBelief made worse than every model on J1 by a constant: those comparisons lie below zero."""
    _write(tmp_path, "table1", _table1(0.05))
    _, verdicts = claims.evaluate({"table1": claims.read_board(tmp_path / "table1.csv")})
    assert {c["claim"]: c["verdict"] for c in verdicts}[1] == "does not hold"


def test_noise_larger_than_the_effect_is_undecided(tmp_path):
    cells = _table1(0.0)
    cells[("ConvGRU", "J1")] = 0.26 + np.array([0.05, -0.05, 0.04, -0.04, 0.001])  # mean gap ~0 vs PileBelief
    _write(tmp_path, "table1", cells)
    comps, _ = claims.evaluate({"table1": claims.read_board(tmp_path / "table1.csv")})
    row = next(c for c in comps if c["comparison"] == "J1(ConvGRU) - J1(PileBelief)")
    assert row["verdict"] == "undecided" and row["low"] < 0 < row["high"]


def test_ablation_claim_is_a_difference_of_gains():
    """Claim 5 compares the completed-history gain with each earlier step's gain, per seed."""
    steps = claims.ABLATION_STEPS
    j = {"Height": 0.36, "+ gradient": 0.35, "+ action envelope": 0.27, "+ sweep volume": 0.26,
         "+ mass/flow prior": 0.26, "+ completed history": 0.23}
    board = claims.Board({(s, "J"): j[s] + NOISE for s in steps}, {"seeds": SEEDS})
    comps, verdicts = claims.evaluate({"table6": board})
    gains = {c["comparison"]: c["mean"] for c in comps if c["table"] == "table6"}
    expected = sorted(0.03 - (j[steps[k - 1]] - j[steps[k]]) for k in range(1, 5))
    assert np.allclose(sorted(gains.values()), expected)
    # the envelope step gains 0.08 > 0.03: claim 5 does not hold on these numbers
    assert {c["claim"]: c["verdict"] for c in verdicts}[5] == "does not hold"
