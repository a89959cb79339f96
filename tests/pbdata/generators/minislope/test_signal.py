"""Signal gates of the MiniSlope matched panels at paper scale (docs/minislope.md, "Signal").

The default run checks the committed report: made on the data this code generates (its dataset
hashes are the golden paper hashes, which test_portable_data.py regenerates) and every gate of
docs/minislope.md ("Signal") holds in it. The slow test regenerates the four paper panels (about a minute each on 2 cores) and recomputes the
report from scratch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pbdata.generators.minislope import signal

REPORT = Path(__file__).resolve().parents[4] / "leaderboards" / "signal.json"
GOLDEN = json.loads((Path(__file__).parents[1] / "golden_hashes.json").read_text())["paper"]


def _committed() -> dict:
    return json.loads(REPORT.read_text())


def test_committed_report_is_of_the_data_this_code_generates():
    report = _committed()
    assert set(report["reports"]) == {"ablation", "tiles", "decision", "revisit"}
    for panel, digest in report["provenance"]["datasets"].items():
        assert digest == GOLDEN[panel], f"{panel}: rerun `pbbench run signal --scale paper`"


@pytest.mark.parametrize("panel", ["ablation", "tiles", "decision"])
def test_committed_report_passes_the_signal_gates(panel):
    gates = _committed()["gates"][panel]
    assert set(gates) == set(signal.GATES)
    failed = [g for g in signal.GATES if not gates[g]]
    assert not failed, f"{panel}: {failed}"


def test_revisit_ceiling_in_committed_report():
    """Memory can buy at least 3 mm of height MAE on revisits (zero vs oracle memory)."""
    assert _committed()["reports"]["revisit"]["revisit_ceiling_mm"] >= 3.0


def test_report_statistics_on_known_data():
    """within_share and heldout_r2 on data whose answer is known."""
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(200), 4)
    hidden = rng.normal(size=800)
    y = np.repeat(rng.normal(size=200) * 3.0, 4) + hidden  # between var 9, within var 1 * 3/4
    assert signal.within_share(y, groups) == pytest.approx(0.75 / 9.75, abs=0.03)
    assert signal.heldout_r2(hidden[:, None], y, groups) > 0.99
    assert abs(signal.heldout_r2(rng.normal(size=(800, 3)), y, groups)) < 0.05  # noise explains nothing


@pytest.mark.slow
def test_paper_panels_pass_the_signal_gates(tmp_path):
    from pbdata import generate
    from pbdata.generators.minislope import panels

    for panel in ("ablation", "tiles", "decision", "revisit"):
        store = generate.run(panels.plan(panel, "paper", 0), tmp_path / f"{panel}.zarr", progress=False)
        assert store.content_hash == GOLDEN[panel]
        report = signal.signal_report(store)
        if panel == "revisit":
            assert report["revisit_ceiling_mm"] >= 3.0
            continue
        gates = signal.gates(report)
        assert all(gates[g] for g in signal.GATES), {g: v for g, v in gates.items() if not v}
