"""Registration drift: the seeded walk, re-registration on a synthetic surface, and `pbbench run drift`
at smoke scale against table1 (docs/drift.md)."""

import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from pbbench import runner, tables
from pbbench.context import RunContext
from pbbench.data import to_torch
from pbbench.features import A, L
from pbbench.models import world_grid
from pbbench.protocols import drift as dr
from pbbench.protocols import onestep
from pbbench.tables import drift as drift_table


def test_walk_is_seeded_and_its_end_point_rms_is_the_level():
    """The same (seed, record) gives the same walk, another record another; it starts at 0 and its
    end-point RMS over many targets is the level (translation norm and heading)."""
    a = dr.drift_walk(0, 7, 4, 0.5, math.radians(5))
    assert np.array_equal(a, dr.drift_walk(0, 7, 4, 0.5, math.radians(5)))
    assert not np.array_equal(a, dr.drift_walk(0, 8, 4, 0.5, math.radians(5)))
    assert not np.array_equal(a, dr.drift_walk(1, 7, 4, 0.5, math.radians(5)))
    assert a.shape == (4, 3) and np.all(a[0] == 0)
    assert np.allclose(dr.drift_walk(0, 7, 4, 0.25, math.radians(2.5)), a / 2)  # levels differ only by scale
    ends = np.stack([dr.drift_walk(3, r, 4, 0.5, math.radians(5))[-1] for r in range(4000)])  # (4000, 3)
    rms_m = np.sqrt((ends[:, :2] ** 2).sum(1).mean())
    rms_deg = math.degrees(np.sqrt((ends[:, 2] ** 2).mean()))
    assert abs(rms_m - 0.5) < 0.02 and abs(rms_deg - 5) < 0.2  # seeded: fixed numbers, 1-2 % sampling spread
    # the error grows step by step: RMS at scoop s is level * sqrt((s - 1) / 3)
    walks = np.stack([dr.drift_walk(3, r, 4, 0.5, 0.0) for r in range(4000)])  # (4000, 4, 3)
    rms = np.sqrt((walks[..., :2] ** 2).sum(-1).mean(0))
    assert np.allclose(rms, 0.5 * np.sqrt(np.arange(4) / 3), atol=0.02)


def test_zero_drift_leaves_the_inputs_and_a_bad_mode_is_refused():
    """Zero drift is no intervention at all; an unknown mode is a one-line config error."""
    assert dr.Drift().zero and dr.intervention(None, dr.Drift()) is None
    with pytest.raises(Exception, match="drift mode must be one of"):
        dr.Drift(0.1, 1.0, mode="sideways")


def _surface(batch: int) -> torch.Tensor:
    """(B, 1, W, W) a rough synthetic terrain [m]: sinusoids of 2-4 m wavelength in several directions."""
    g = torch.Generator().manual_seed(0)
    c = (torch.arange(world_grid.W) + 0.5) * world_grid.CELL_M
    y, x = torch.meshgrid(c, c, indexing="ij")
    h = torch.zeros(batch, 1, world_grid.W, world_grid.W)
    for _ in range(6):
        k = 2 * math.pi / (2 + 2 * torch.rand(batch, generator=g))
        th = math.pi * torch.rand(batch, generator=g)
        ph = 2 * math.pi * torch.rand(batch, generator=g)
        h[:, 0] += 0.2 * torch.sin(k[:, None, None] * (x * th.cos()[:, None, None] + y * th.sin()[:, None, None])
                                   + ph[:, None, None])
    return h


def test_reregistration_recovers_an_injected_offset():
    """Two overlapping events on one synthetic surface, the earlier one's pose shifted by a known
    (dx, dy, dheading): re-registration moves it back to the truth; without drift it moves nothing."""
    B = 4
    world = _surface(B)
    tf = torch.tensor([[12.0, 12.0, 0.3], [12.8, 12.3, 0.35]])[None].repeat(B, 1, 1)  # (B, K=2, 3) true poses
    crops = torch.stack([world_grid.read_cells(world, tf[:, k])[:, 0] for k in range(2)], 1)  # (B, 2, A, L)
    batch = {"hist_transform": tf.clone(), "hist_mask": torch.ones(B, 2, dtype=torch.bool),
             "hist_height_m": crops, "hist_deformation_m": torch.zeros_like(crops),
             "hist_valid": torch.ones(B, 2, A, L, dtype=torch.bool),
             "transform": torch.tensor([[13.5, 12.5, 0.4]]).repeat(B, 1), "height_m": torch.zeros(B, A, L),
             "valid": torch.ones(B, A, L, dtype=torch.bool)}
    same = dr.reregister(batch)
    assert torch.equal(same["hist_transform"], tf) and torch.equal(same["transform"], batch["transform"])
    offset = torch.tensor([0.3, -0.2, math.radians(3)])
    drifted = batch | {"hist_transform": tf + torch.stack([offset, torch.zeros(3)])[None]}
    out = dr.reregister(drifted)
    err = out["hist_transform"][:, 0] - tf[:, 0]  # (B, 3)
    assert err[:, :2].norm(dim=1).max() < 0.05 and err[:, 2].abs().max() < math.radians(0.5), err
    assert torch.equal(out["hist_transform"][:, 1], tf[:, 1]) and torch.equal(out["transform"], batch["transform"])


@pytest.fixture(scope="module")
def table1_root(tmp_path_factory):
    """table1 at smoke scale in the session's shared root (test_runner.py's and test_score.py's: its
    models train once), its rows by (group, metric)."""
    root = tmp_path_factory.getbasetemp() / "bench"
    (t1,) = runner.run("table1", scale="smoke", progress=False, root=root)
    return root, _read(t1.with_suffix(".csv"))


def _read(path):
    return {(row["group"], row["metric"]): row for row in csv.DictReader(open(path))}


def test_zero_drift_is_table1_and_local_ignores_drift(table1_root):
    """At zero drift PileBelief's J1 is table1's bit for bit; Local reads no transform, so its J1 at
    the largest drift is its undrifted one exactly, while PileBelief's drifted inputs differ."""
    root, t1 = table1_root
    ctx = RunContext(scale="smoke", root=root, progress=False)
    val = ctx.transitions("tiles", "val", window="recent")
    models = ctx.trained("tiles", "train", 0, window="recent", models=("local", "pilebelief"))
    j0 = onestep.evaluate(models["pilebelief"], val, intervene=dr.intervention(val, dr.Drift()))["J"]
    assert repr(j0) == t1[("PileBelief", "J1")]["values"]
    top = dr.Drift(*dr.LEVELS[-1])
    fn = dr.intervention(val, top)
    assert repr(onestep.evaluate(models["local"], val, intervene=fn)["J"]) == t1[("Local", "J1")]["values"]
    b = to_torch(val.batch(np.arange(4)), "cpu")
    d = fn(dict(b))
    assert not torch.equal(d["transform"], b["transform"]) and not torch.equal(d["hist_transform"], b["hist_transform"])
    for key in ("height_m", "action", "hist_height_m", "hist_deformation_m", "target_delta_m"):
        assert torch.equal(d[key], b[key])
    cur, hist = dr.view_offsets(val, dr.Drift(*dr.LEVELS[-1], mode="history"))
    assert np.all(cur == 0) and np.abs(hist).max() > 0
    cur, hist = dr.view_offsets(val, dr.Drift(*dr.LEVELS[-1], mode="current"))
    assert np.abs(cur).max() > 0 and np.all(hist == 0)


@pytest.mark.slow
def test_drift_smoke_end_to_end(table1_root):
    """`pbbench run drift` (the CLI) writes md+csv with provenance under the run root; zero drift
    reproduces table1's J1 and regret exactly; Local is the same at every level; re-registration at
    zero drift equals PileBelief; it lowers the misregistration at the largest level."""
    root, t1 = table1_root
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run", "drift", "--scale", "smoke", "--no-progress"],
                       capture_output=True, text=True, env=os.environ | {"PBBENCH_RUNS": str(root)})
    assert r.returncode == 0, r.stderr
    md = root / "smoke" / "drift.md"
    got = _read(md.with_suffix(".csv"))
    assert "drift" in tables.NAMES and "drift" in tables.DESCRIPTIONS
    assert '"commit"' in md.read_text() and '"datasets"' in md.read_text()
    zero = dr.level_label(0, 0)
    for label in ("Local", "ConvGRU", "History Transformer", "PileBelief"):
        for metric in ("J1", "regret"):
            assert got[(f"{label}, drift {zero}", metric)]["values"] == t1[(label, metric)]["values"], (label, metric)
    for t, h in dr.LEVELS:
        group = f"Local, drift {dr.level_label(t, h)}"
        for metric in ("J1", "regret"):
            assert got[(group, metric)]["values"] == got[(f"Local, drift {zero}", metric)]["values"]
    for metric in ("J1", "regret"):
        assert got[(f"{drift_table.REREG_LABEL}, drift {zero}", metric)]["values"] == t1[("PileBelief", metric)]["values"]
    top = f"Registration, drift {dr.level_label(*dr.LEVELS[-1])}"
    assert float(got[(top, "event_error_m")]["ours"]) > 0.3
    assert float(got[(top, "event_error_m_rereg")]["ours"]) < float(got[(top, "event_error_m")]["ours"])
