"""table5's real-data interface, controls and aggregation (``pbbench.protocols.real``), and the
table end to end on simulated scans in real file formats."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import dated_segments_store

from pbbench.data import to_torch
from pbbench.protocols import real
from pbdata.dataset import TransitionView
from pbdata.store import Store


@pytest.fixture
def store(tmp_path):
    """Six segments of 2-5 scoops on three acquisition dates (``dated_segments_store``)."""
    return Store.open(dated_segments_store(tmp_path / "s.zarr"))


def test_interface_hides_the_actions_and_lays_history_over_the_current_crop(store):
    view = real.RealView(store, np.arange(store.n_records))
    raw = TransitionView(store, np.arange(store.n_records), window="recent").batch(np.arange(len(view)))
    b = view.batch(np.arange(len(view)))
    assert not b["action"].any() and not b["hist_action"].any()
    present = b["hist_mask"]
    assert present.any()
    np.testing.assert_array_equal(b["hist_transform"][present], np.broadcast_to(b["transform"][:, None], present.shape + (3,))[present])
    assert not b["hist_transform"][~present].any()
    # the crops, deformations and outcomes are the view's own
    for k in ("height_m", "hist_deformation_m", "hist_outcome", "target_delta_m", "target_outcome"):
        np.testing.assert_array_equal(b[k], raw[k])


def test_zero_evidence_keeps_events_present_and_zeroes_what_they_say(store):
    b = to_torch(real.RealView(store, np.arange(store.n_records)).batch(np.arange(10)))
    z = real.zero_evidence(dict(b))
    assert torch.equal(z["hist_mask"], b["hist_mask"]) and torch.equal(z["hist_valid"], b["hist_valid"])
    assert not z["hist_deformation_m"].any() and not z["hist_outcome"].any()
    assert b["hist_deformation_m"].any()


def test_shuffled_history_never_comes_from_the_target_segment_and_matches_length_and_date(store):
    all_records = np.arange(store.n_records)
    targets = real.RealView(store, all_records)
    shuffled, counts = real.shuffled_history(targets)
    ep = store.index()["episode_id"].to_numpy()
    date = store.index()["collection"].astype(str).to_numpy()
    for t, r in enumerate(targets.records):
        own, new = targets.history[t], shuffled[t]
        n = (own >= 0).sum()
        assert (new >= 0).sum() == n  # the same number of completed events
        if n:
            donors = new[new >= 0]
            assert np.all(ep[donors] != ep[r])  # never the target's own segment
            assert len(set(ep[donors])) == 1  # one donor segment, its events in order
            assert np.all(np.diff(donors) == 1)
            if date[donors[0]] != date[r]:  # only when no other segment of that date has n events
                same = [s for s in set(ep[date == date[r]]) if s != ep[r] and (ep == s).sum() > n]
                assert not same
    assert counts["no_history"] == store.n_episodes
    assert sum(counts.values()) == len(targets)
    # the control changes the inputs: some donor events differ from the target's own
    assert (shuffled != targets.history).any()


def test_segment_equal_mean_weights_segments_not_targets():
    e = pd.DataFrame({"episode_id": [0, 0, 0, 1], "height_m": [0.1, 0.1, 0.1, 0.3], "volume_m3": [0.2, 0.2, 0.2, np.nan]})
    assert real.segment_mean(e, "height_m") == pytest.approx(0.2)
    # a target without a logged volume is left out of its segment's mean; a segment without any, of the mean
    assert real.segment_mean(e, "volume_m3") == pytest.approx(0.2)
    s = real.scores(e)
    assert s["J_real"] == pytest.approx(0.5 * (0.2 / 0.1443 + 0.2 / 0.2127))
    assert s["height_mm"] == pytest.approx(200.0)


def test_capacity_matched_local_reaches_pilebelief_size():
    from pbbench.models import build_model
    from pbbench.tables.real import capacity_width

    target = build_model("pilebelief").parameter_counts()["total"]
    w = capacity_width(target)
    size = lambda width: sum(p.numel() for p in build_model("local", config={"width": width}).parameters())  # noqa: E731
    assert size(w) >= target > size(w - 1)


def test_table5_end_to_end_on_rendered_scans(tmp_path, store):
    """render-scans -> import-scans -> `pbbench run table5 --store scans=` at smoke scale: a leaderboard whose
    provenance names the store and says what data it is."""
    from pbbench import cli
    from pbbench.leaderboard import read_provenance
    from pbdata import cli as pbdata_cli

    scans, data = tmp_path / "scans", tmp_path / "real.zarr"
    assert pbdata_cli.main([
        "render-scans", str(store.path), "--out", str(scans), "--angular-step-deg", "1.0", "--no-progress"]) == 0
    assert pbdata_cli.main(["import-scans", str(scans), "--out", str(data), "--split-segments", "2:2:2",
                            "--no-progress"]) == 0
    runs = tmp_path / "runs"
    import os

    os.environ["PBBENCH_RUNS"] = str(runs)
    try:
        from pbbench import runner

        paths = runner.run("table5", scale="smoke", stores={"scans": data}, root=runs, progress=False,
                           command=f"pbbench run table5 --store scans={data}")
    finally:
        del os.environ["PBBENCH_RUNS"]
    md = paths[0]
    prov = read_provenance(md)
    assert prov["datasets"]["real"] == Store.open(data).content_hash
    assert prov["real_data"]["segments"] == {"train": 2, "dev": 2, "heldout": 2}
    rows = pd.read_csv(md.with_suffix(".csv"))
    assert set(rows["group"]) >= {"Local", "PileBelief", "Zero history input", "Matched shuffled history",
                                  "Capacity-matched Local"}
    assert np.isfinite(rows["ours"]).all()
    assert cli.main(["run", "table5", "--store", f"scans={tmp_path / 'missing.zarr'}"]) == 2
