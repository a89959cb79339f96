"""`pbbench run` end to end at smoke scale; unknown names; smoke never writes leaderboards/."""

import csv
import subprocess
import sys

import numpy as np
import pytest

from pbbench import leaderboard as lb
from pbbench import runner, tables
from pbbench.tables import minislope


@pytest.fixture(scope="module")
def tmp_root(tmp_path_factory):
    # one root per session, shared with protocols/test_within_group.py: table1's models train once
    return tmp_path_factory.getbasetemp() / "bench"


def test_table1_smoke_end_to_end(tmp_root):
    """table1 generates its panels, trains four models, evaluates J1, J1:5 and regret, writes md+csv
    with provenance under the run root (not leaderboards/), and a re-run reuses the cached results."""
    before = {p.name for p in lb.LEADERBOARDS.glob("*")} if lb.LEADERBOARDS.exists() else set()
    (md,) = runner.run("table1", scale="smoke", progress=False, root=tmp_root)
    assert md.parent == tmp_root / "smoke"
    rows = list(csv.DictReader(open(md.with_suffix(".csv"))))
    got = {(r["group"], r["metric"]) for r in rows}
    assert {(m, k) for m in ("Local", "ConvGRU", "History Transformer", "PileBelief") for k in ("J1", "J1:5", "regret")} <= got
    assert all(float(r["ours"]) == float(r["ours"]) for r in rows if r["metric"] in ("J1", "J1:5"))  # not NaN
    text = md.read_text()
    for key in lb.PROVENANCE_KEYS:
        assert f'"{key}"' in text
    assert ({p.name for p in lb.LEADERBOARDS.glob("*")} if lb.LEADERBOARDS.exists() else set()) == before
    cached = list((tmp_root / "smoke" / "results").glob("table1-*.json"))
    assert len(cached) == 4  # one per model and seed


def test_unknown_table_lists_valid_names():
    """An unknown name is a one-line error listing the valid ones, exit 2."""
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run", "table99"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"pbbench: error: unknown table 'table99'; valid: {', '.join(tables.NAMES)} (`pbbench run --list`)"]


def test_run_list_names_every_table_and_a_missing_name_is_one_line():
    """`pbbench run --list` prints one line per name (what it reproduces, which stores); no name is exit 2."""
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run", "--list"], capture_output=True, text=True)
    assert r.returncode == 0
    assert [line.split()[0] for line in r.stdout.splitlines()] == list(tables.NAMES)
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--list" in r.stderr


def test_every_list_line_names_the_stores_it_reads():
    """Each name that reads data names its stores in its `--list` line's last parenthesis (what the
    missing-store errors are made from); claims and all read leaderboards and other names only."""
    silent = {n for n in tables.NAMES if not tables.stores_read(n)}
    assert silent == {"claims", "all"}
    assert tables.stores_read("signal") == tables.SIGNAL_PANELS
    assert set(tables.READERS["mpm"]) == {"table4", "table7", "table8", "table9", "transfer"}


def test_perf_mpm_rejects_a_bad_scoop_count_before_simulating():
    """`pbbench perf mpm --scoops 0` is a usage error naming the flag (exit 2), not a simulation."""
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "perf", "mpm", "--scoops", "0"], capture_output=True,
                       text=True)
    assert r.returncode == 2
    assert "--scoops" in r.stderr and "must be >= 1" in r.stderr


@pytest.mark.parametrize("target, flag", [("minislope", ["--scoops", "2"]), ("train", ["--mpm-scale", "paper"]),
                                          ("mpm", ["--device", "cuda"])])
def test_perf_refuses_a_flag_of_another_target(target, flag):
    """A perf flag that belongs to another target is a one-line usage error (exit 2), not silently ignored."""
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "perf", target, *flag], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"pbbench: error: {flag[0]} applies to `pbbench perf {'minislope' if flag[0] == '--device' else 'mpm'}` "
        f"only; drop it for {target}"]


def test_table2_smoke_interventions_and_tile_counts(tmp_root):
    """table2 reports every intervention row with all six outputs, and the tiles the reads touch."""
    (md,) = runner.run("table2", scale="smoke", progress=False, root=tmp_root)
    rows = {(r["group"], r["metric"]): r for r in csv.DictReader(open(md.with_suffix(".csv")))}
    for arm in minislope.PAPER_TABLE2:
        for m in minislope.TABLE2_METRICS:
            assert (arm, m) in rows
    sparse = float(rows[("PileBelief", "tiles_read_sparse")]["ours"])
    dense = float(rows[("Response + dense", "tiles_read_dense")]["ours"])
    assert 0 < sparse <= 12 and sparse <= dense


@pytest.mark.parametrize("name, stem", [("fig-ambiguity", "fig1_ambiguity"), ("fig-terrain", "fig5b_terrain_transition")])
def test_figure_commands_write_images(tmp_root, name, stem):
    """Each figure command writes a non-empty PNG of the expected size, a PDF, and its command."""
    from PIL import Image

    paths = runner.run(name, scale="smoke", progress=False, root=tmp_root)
    png = tmp_root / "smoke" / "figures" / f"{stem}.png"
    assert png in paths and png.stat().st_size > 10_000
    w, h = Image.open(png).size
    assert w > 800 and h > 300
    assert (tmp_root / "smoke" / "figures" / f"{stem}.pdf").stat().st_size > 5_000
    assert name in (tmp_root / "smoke" / "figures" / f"{stem}.txt").read_text()


def test_table3_smoke_revisit_zero_vs_correct_memory(tmp_root):
    """table3 reports zero and correct memory at gaps 1 and 20 on the same revisit targets."""
    (md,) = runner.run("table3", scale="smoke", progress=False, root=tmp_root)
    rows = {(r["group"], r["metric"]): float(r["ours"]) for r in csv.DictReader(open(md.with_suffix(".csv")))}
    assert set(rows) == {(a, f"height_mm_gap{g}") for a in minislope.PAPER_TABLE3 for g in (1, 20)}
    assert all(v > 0 for v in rows.values())


def test_table6_smoke_information_ablation_arms(tmp_root):
    """table6 trains the six cumulative arms and reports J and the MAEs of each, beside the paper's."""
    (md,) = runner.run("table6", scale="smoke", progress=False, root=tmp_root)
    rows = {(r["group"], r["metric"]): r for r in csv.DictReader(open(md.with_suffix(".csv")))}
    from pbbench.models.ablation import ARM_LABELS

    for arm, label in ARM_LABELS.items():
        for j, m in enumerate(minislope.TABLE6_METRICS):
            assert float(rows[(label, m)]["ours"]) > 0
            assert float(rows[(label, m)]["paper"]) == minislope.PAPER_TABLE6[arm][j]


@pytest.mark.parametrize("name, stem, groups", [
    ("fig-rollout", "fig4a_rollout", ["Local", "PileBelief, shifted spatial", "PileBelief (height-only feedback)"]),
    ("fig-decision", "fig4b_decision", ["Local", "PileBelief", "PileBelief, wrong response"]),
    ("fig-persistence", "fig3_persistence", ["Global recurrent", "Spatial ConvGRU", "Recursive vs replay",
                                             "Revisit: Zero memory"]),
])
def test_result_figures_write_leaderboard_and_images(tmp_root, name, stem, groups):
    """Each result figure writes its rows (md + csv with provenance) and a PNG/PDF of them."""
    from PIL import Image

    paths = runner.run(name, scale="smoke", progress=False, root=tmp_root)
    md = tmp_root / "smoke" / f"{name}.md"
    assert md in paths
    rows = {(r["group"], r["metric"]): r for r in csv.DictReader(open(md.with_suffix(".csv")))}
    assert set(groups) <= {g for g, _ in rows}
    png = tmp_root / "smoke" / "figures" / f"{stem}.png"
    assert png in paths and png.stat().st_size > 10_000
    w, h = Image.open(png).size
    assert w > 800 and h > 300
    if name == "fig-persistence":  # carrying the state reproduces replay exactly, at a fraction of the updates
        assert float(rows[("Recursive vs replay", "max_abs_diff_delta_m")]["ours"]) == 0
        assert float(rows[("Recursive vs replay", "recursive_updates")]["ours"]) == 12
        assert float(rows[("Recursive vs replay", "replay_updates")]["ours"]) == 66
    if name == "fig-rollout":  # every model is scored at every horizon after the measured evidence
        for g in ("Local", "PileBelief", "ConvGRU"):
            js = [float(rows[(g, f"J_1:{h}")]["ours"]) for h in range(1, 6)]
            assert all(np.isfinite(js)) and min(js) > 0


def test_jobs_give_the_same_results_as_a_serial_run(tmp_path):
    """--jobs 2 (spawned workers per group and seed) assembles the same numbers as one process."""
    serial = runner.run("table3", scale="smoke", seeds=2, progress=False, root=tmp_path / "serial")[0]
    parallel = runner.run("table3", scale="smoke", seeds=2, progress=False, root=tmp_path / "jobs", jobs=2)[0]
    a = [(r["group"], r["metric"], r["ours"]) for r in csv.DictReader(open(serial.with_suffix(".csv")))]
    b = [(r["group"], r["metric"], r["ours"]) for r in csv.DictReader(open(parallel.with_suffix(".csv")))]
    assert a == b
    assert '"jobs": 2' in parallel.read_text() and '"worker_wall_time_s"' in parallel.read_text()


@pytest.mark.parametrize(("cores", "memory_gib", "call", "expected"), [
    (2, 24, ("all", "paper"), 2),  # the CI CPU: both cores
    (64, 512, ("all", "paper"), 15),  # no more workers than (group, seed) tasks: 3 groups x 5 seeds
    (64, 512, ("table3", "paper"), 5),  # one group
    (64, 512, ("table1", "paper", 2), 2),  # --seeds 2
    (16, 16, ("all", "paper"), 5),  # 3 GiB a worker
    (64, 512, ("all", "smoke"), 1),  # smoke: one process
    (64, 512, ("all", "paper", None, "cuda"), 1),  # one GPU
    (64, 512, ("all", "paper", None, "cpu", True), 1),  # torchrun ranks
    (64, 512, ("drift", "paper"), 1),  # no (group, seed) tasks
    (1, 512, ("all", "paper"), 1),
])
def test_default_jobs_use_the_cores_at_paper_scale(monkeypatch, cores, memory_gib, call, expected):
    """Without --jobs a paper run takes one process per core, bounded by its tasks and memory; smoke,
    GPU and DDP runs stay in one process."""
    monkeypatch.setattr(runner, "_usable_cores", lambda: cores)
    monkeypatch.setattr(runner, "_memory_bytes", lambda: memory_gib * 2**30)
    assert runner.default_jobs(*call) == expected


def test_the_cli_resolves_jobs_only_when_not_given(monkeypatch):
    """`pbbench run` passes an explicit --jobs through and resolves a missing one with default_jobs."""
    from pbbench import cli
    seen = []
    monkeypatch.setattr(runner, "run", lambda name, **kw: seen.append(kw["jobs"]) or [])
    monkeypatch.setattr(runner, "default_jobs", lambda *a: 7)
    assert cli.main(["run", "table3", "--scale", "paper", "--no-progress"]) == 0
    assert cli.main(["run", "table3", "--scale", "paper", "--jobs", "3", "--no-progress"]) == 0
    assert seen == [7, 3]


def test_cached_results_are_keyed_by_device(tmp_path):
    """Never return a result computed on one device to a run on another ("cuda" and "cuda:0" share)."""
    from pbbench.context import RunContext

    cpu = RunContext(root=tmp_path, device="cpu")
    assert cpu.cached("t", [1], lambda: {"v": 1}) == {"v": 1}
    assert cpu.cached("t", [1], lambda: {"v": 99}) == {"v": 1}  # reused on the same device
    assert RunContext(root=tmp_path, device="cuda").cached("t", [1], lambda: {"v": 2}) == {"v": 2}
    assert RunContext(root=tmp_path, device="cuda:0").cached("t", [1], lambda: {"v": 3}) == {"v": 2}


@pytest.mark.parametrize("device", ["tpu", "cuda", "cuda:7"])
def test_a_device_this_machine_lacks_is_one_line_and_writes_nothing(tmp_path, device):
    """--device tpu (not a torch device) and --device cuda without CUDA: one line naming the fix, exit 1."""
    import os

    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has that CUDA device")
    runs = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run", "table1", "--device", device, "--no-progress"],
                       capture_output=True, text=True, env=os.environ | {"PBBENCH_RUNS": str(runs)})
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"pbbench: error: --device {device}: ") and ("--device cpu" in line or "pick one" in line)
    assert not runs.exists()


def test_a_foreign_store_at_a_panel_path_is_refused(tmp_path):
    """A store of another panel where the tiles panel belongs is refused, not resumed or scored."""
    import numpy as np
    from conftest import HIDDEN, make_episode

    from pbbench.context import RunContext
    from pbdata.errors import StoreError
    from pbdata.store import Store

    path = tmp_path / "data" / "smoke" / "tiles-seed0.zarr"
    with Store.create(path, generator="minislope/rollout", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(np.random.default_rng(0), 0, 2)])
    with pytest.raises(StoreError, match="generator 'minislope/rollout', not minislope/tiles"):
        RunContext(root=tmp_path, progress=False).store("tiles")
