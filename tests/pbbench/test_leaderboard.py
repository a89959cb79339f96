"""Leaderboard files carry provenance; smoke runs cannot write to leaderboards/."""

import csv

import pytest

from pbbench import leaderboard as lb
from pbbench.errors import RunError


def _prov():
    return lb.provenance("pbbench run table1 --scale smoke", {"ablation": "abc123"}, {"epochs": 1}, [0, 1, 2],
                         "cpu", 1.234, "smoke", title="test")


def test_provenance_fields_present():
    """Command, commit, dataset hashes, config, seeds, device, wall time and scale are all recorded."""
    p = _prov()
    assert set(lb.PROVENANCE_KEYS) <= set(p)
    assert p["commit"] and p["datasets"] == {"ablation": "abc123"} and p["seeds"] == [0, 1, 2]


def test_write_table_with_paper_ratio(tmp_path):
    """The csv holds ours, the interval, the paper's value and the ratio; the md holds provenance."""
    rows = [lb.Row("Local", "J1", [0.5, 0.6, 0.55], paper=0.5404)]
    md = lb.write("table1", rows, _prov(), scale="smoke", out_dir=tmp_path)
    got = list(csv.DictReader(open(tmp_path / "table1.csv")))
    assert float(got[0]["ours"]) == pytest.approx(0.55)
    assert float(got[0]["ratio"]) == pytest.approx(0.55 / 0.5404)
    assert "## Provenance" in md.read_text() and "abc123" in md.read_text()


def test_smoke_run_cannot_write_to_leaderboards():
    """A smoke-scale result goes to runs/, and forcing leaderboards/ is refused."""
    assert lb.output_dir("smoke") != lb.LEADERBOARDS
    with pytest.raises(RunError, match="may not write to leaderboards"):
        lb.write("table1", [lb.Row("Local", "J1", [0.5])], _prov(), scale="smoke", out_dir=lb.LEADERBOARDS)


def test_git_commit_is_named_by_pbbench_commit_when_set(monkeypatch):
    monkeypatch.delenv("PBBENCH_COMMIT", raising=False)
    head = lb.git_commit()
    assert head.split("+")[0] != "" and head != "unknown"  # this checkout has .git
    monkeypatch.setenv("PBBENCH_COMMIT", "0123abcd")
    assert lb.git_commit() == "0123abcd"


def test_git_commit_ignores_the_runs_own_outputs(monkeypatch):
    """A written leaderboard does not mark the next table of the same run dirty; a code change does."""
    monkeypatch.delenv("PBBENCH_COMMIT", raising=False)
    board = lb.LEADERBOARDS / "signal.md"
    source = lb.REPO / "pbbench" / "stats.py"
    before = lb.git_commit()
    if before.endswith("+dirty"):
        pytest.skip("the checkout has uncommitted code changes")
    text, code = board.read_text(), source.read_text()
    try:
        board.write_text(text + "\n")
        assert lb.git_commit() == before
        source.write_text(code + "\n")
        assert lb.git_commit() == before + "+dirty"
    finally:
        board.write_text(text)
        source.write_text(code)
