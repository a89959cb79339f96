"""`pbdata generate --ray`: the same store as serial and --workers, and the faults a cluster has
(a worker killed mid-task, a task that keeps failing, the driver killed and resumed).

One local Ray cluster of 2 CPUs serves the whole module (starting one takes seconds)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata import cli, distributed, generate
from pbdata.generate import Plan
from pbdata.generators.minislope import panels
from pbdata.store import Store

HERE = Path(__file__).resolve().parent
PANEL = ["generate", "minislope", "--panel", "sequential", "--scale", "smoke", "--seed", "3", "--no-progress"]


def make_plan(log_dir: str, units: int = 8, sleep_s: float = 0.0, kill_first_try: tuple[int, ...] = (),
              broken: tuple[int, ...] = (), die_always: tuple[int, ...] = ()) -> Plan:
    """Three-record episodes, one per unit (episode id = unit). Each unit that returns appends its number to
    ``log_dir/log.txt``. ``kill_first_try``: on its first try the unit writes its pid to ``pid-<u>`` and
    waits to be killed; ``broken``: raises ValueError; ``die_always``: its worker process exits every try."""

    def make_unit(u: int):
        d = Path(log_dir)
        if u in kill_first_try and not (d / f"pid-{u}").exists():
            (d / f"pid-{u}.tmp").write_text(str(os.getpid()))
            os.replace(d / f"pid-{u}.tmp", d / f"pid-{u}")
            time.sleep(120)  # killed by the test long before this ends
        if u in broken:
            raise ValueError(f"unit {u} is broken")
        if u in die_always:
            os._exit(17)
        time.sleep(sleep_s)
        with open(d / "log.txt", "a") as f:
            f.write(f"{u}\n")
        return [make_episode(np.random.default_rng([7, u]), u, 3)]

    return Plan(generator="test/ray", config={"units": units}, unit_count=units, make_unit=make_unit,
                hidden_fields=HIDDEN, batch_units=2)


def register_by_value() -> None:
    """Ship this module's and conftest's functions to the workers by value: they cannot import the tests."""
    import conftest
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    cloudpickle.register_pickle_by_value(conftest)


def _built(log_dir: Path) -> list[int]:
    path = log_dir / "log.txt"
    return [int(x) for x in path.read_text().split()] if path.exists() else []


@pytest.fixture(scope="module")
def fork_hashes(tmp_path_factory) -> dict[str, str]:
    """The smoke panel's content hash serial and with --workers 2, taken before Ray starts in this process
    (a fork after ray.init would copy Ray's gRPC threads into the children)."""
    pytest.importorskip("ray")  # the tests without a cluster run without ray too
    out = tmp_path_factory.mktemp("fork")
    hashes = {}
    for workers in (1, 2):
        p = panels.plan("sequential", scale="smoke", seed=3)
        hashes[f"workers{workers}"] = generate.run(p, out / f"w{workers}.zarr", progress=False,
                                                   workers=workers).content_hash
    clean = make_plan(str(out))
    hashes["test"] = generate.run(clean, out / "test.zarr", progress=False, workers=1).content_hash
    return hashes


@pytest.fixture(scope="module")
def cluster(fork_hashes) -> str:
    """A local Ray cluster of 2 CPUs for the module; its GCS address (other drivers join it)."""
    import ray
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    register_by_value()
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def test_serial_workers_and_ray_give_the_same_content_hash(tmp_path, fork_hashes, cluster):
    """`pbdata generate --ray` on two CPUs writes the bytes of the serial and --workers 2 runs."""
    out = tmp_path / "ray.zarr"
    assert cli.main(PANEL + ["--out", str(out), "--ray"]) == 0
    store = Store.open(out)
    assert fork_hashes["workers1"] == fork_hashes["workers2"] == store.content_hash
    assert store.complete and store.validate() == []
    assert not generate.unit_dir_of(out).exists()


def test_a_worker_killed_mid_task_is_retried_without_gaps_or_duplicates(tmp_path, fork_hashes, cluster):
    """SIGKILL of the worker building unit 3: Ray reruns the task; every episode is there once."""
    plan = make_plan(str(tmp_path), units=6, kill_first_try=(3,))
    killed = []

    def kill() -> None:
        pid_file = tmp_path / "pid-3"
        for _ in range(1200):
            if pid_file.exists():
                pid = int(pid_file.read_text())
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill)
    killer.start()
    store = distributed.run(plan, tmp_path / "s.zarr", distributed.RayOptions(units_per_task=1), progress=False)
    killer.join()
    assert killed and killed[0] != os.getpid()
    ids = store.read("episode_id")[store.episode_starts()[:-1]]
    assert ids.tolist() == list(range(6)) and store.complete
    assert sorted(_built(tmp_path)) == list(range(6))  # the killed try returned nothing
    assert store.content_hash == generate.run(make_plan(str(tmp_path), units=6), tmp_path / "ref.zarr", progress=False,
                                              workers=1).content_hash


def test_tasks_that_keep_failing_are_named_the_rest_is_kept_and_resume_finishes(tmp_path, fork_hashes, cluster):
    """Unit 2 raises, unit 5's worker dies on each of its 2 tries: both are reported by unit id after the
    others finished; --resume builds only those two and ends with the clean run's hash."""
    out = tmp_path / "s.zarr"
    failing = make_plan(str(tmp_path), broken=(2,), die_always=(5,))
    with pytest.raises(distributed.RayError) as err:
        distributed.run(failing, out, distributed.RayOptions(units_per_task=1, max_retries=1), progress=False)
    msg = str(err.value)
    assert "units 2, 5 of test/ray failed" in msg and "ValueError" in msg and "\n" not in msg
    assert "--resume" in msg
    partial = Store.open(out)
    assert partial.units_done == 2 and not partial.complete  # units 0, 1: before the first failure
    assert sorted(_built(tmp_path)) == [0, 1, 3, 4, 6, 7]
    saved = sorted(p.name for p in generate.unit_dir_of(out).iterdir())
    assert saved == ["built-000003.pkl", "built-000004.pkl", "built-000006.pkl", "built-000007.pkl"]

    before = len(_built(tmp_path))
    store = distributed.run(make_plan(str(tmp_path)), out, mode="resume", progress=False)
    assert sorted(_built(tmp_path)[before:]) == [2, 5]  # the saved units were not built again
    assert store.complete and store.validate() == []
    assert store.content_hash == fork_hashes["test"]
    assert not generate.unit_dir_of(out).exists()


_DRIVER = """
import sys
sys.path[:0] = [{tests!r}, {here!r}]
from test_ray_generate import make_plan, register_by_value
from pbdata import distributed
register_by_value()
plan = make_plan({log!r}, units=12, sleep_s=0.4)
distributed.run(plan, {out!r}, distributed.RayOptions(address={address!r}, units_per_task=1), progress=False)
"""


def _committed_units(out: Path) -> int:
    try:
        return json.loads((out / "zarr.json").read_text())["attributes"]["pilebelief"]["committed"]["units"]
    except (OSError, ValueError, KeyError):
        return -1


@pytest.mark.slow  # ~30 s wall: the second driver's job starts its own worker processes
def test_driver_killed_then_resumed_continues_to_the_uninterrupted_store(tmp_path, fork_hashes, cluster):
    """A driver joined to the cluster is SIGKILLed after 3 commits; a second driver with resume finishes
    the store with every episode once and the serial run's hash."""
    out = tmp_path / "s.zarr"
    script = _DRIVER.format(tests=str(HERE.parent), here=str(HERE), log=str(tmp_path), out=str(out), address=cluster)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and _committed_units(out) < 3:
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = Store.open(out)
    assert 3 <= partial.units_done < 12 and partial.validate() == []

    store = distributed.run(make_plan(str(tmp_path), units=12), out, mode="resume", progress=False)
    ids = store.read("episode_id")[store.episode_starts()[:-1]]
    assert ids.tolist() == list(range(12)) and store.complete
    ref = generate.run(make_plan(str(tmp_path), units=12), tmp_path / "ref.zarr", progress=False, workers=1)
    assert store.content_hash == ref.content_hash


def test_mpm_tasks_ask_ray_for_one_gpu_each(cluster):
    """`generate mpm --ray` submits tasks with num_gpus=1 (--ray-gpus 0: none); MiniSlope asks for none; a
    local cluster without GPUs refuses GPU tasks in one line."""
    import ray
    parse = cli._parser().parse_args
    mpm = cli._ray_options(parse(["generate", "mpm", "--out", "x.zarr", "--ray"]))
    assert mpm.num_gpus == 1 and mpm.address is None
    asked = distributed.remote_build(mpm)._default_options  # what every .remote() call submits
    assert {k: asked[k] for k in ("num_cpus", "num_gpus", "max_retries", "retry_exceptions")} == {
        "num_cpus": 1, "num_gpus": 1.0, "max_retries": 3, "retry_exceptions": False}
    cpu = cli._ray_options(parse(["generate", "mpm", "--out", "x.zarr", "--ray", "auto", "--ray-gpus", "0"]))
    assert cpu.num_gpus == 0 and cpu.address == "auto"
    ms = cli._ray_options(parse(["generate", "minislope", "--panel", "decision", "--out", "x.zarr", "--ray"]))
    assert ms.num_gpus == 0
    with pytest.raises(distributed.RayError, match="has 0 GPUs and each task asks for 1; .* --ray-gpus 0"):
        distributed._slots(ray, mpm, local=True)
    assert distributed._slots(ray, ms, local=True) == 2


def test_ray_flags_without_ray_are_refused(tmp_path, capsys):
    """--ray-retries without --ray is a one-line error; nothing is written."""
    assert cli.main(PANEL + ["--out", str(tmp_path / "s.zarr"), "--ray-retries", "2"]) == 1
    assert "--ray-retries applies to a Ray run only" in capsys.readouterr().err
    assert not (tmp_path / "s.zarr").exists()


def test_without_the_ray_package_the_flag_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    """With ray not importable, --ray names the extra that installs it and writes nothing."""
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    assert cli.main(PANEL + ["--out", str(tmp_path / "s.zarr"), "--ray"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"pbdata: error: --ray needs the ray package: pip install -e '.[ray]' (tested: {distributed.RAY_TESTED})"
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.slow  # ~1 min: a serial, a forked and a Ray run of the same plan, and a cluster of its own
def test_perf_generate_times_three_runs_of_one_plan_with_one_hash():
    """`measure` (pbbench perf generate) builds one plan three ways with the same content hash and reports
    each rate and the Ray and commit costs."""
    pytest.importorskip("ray")
    code = "import json; from pbdata import distributed; print(json.dumps(distributed.measure(seconds=1)))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["same_content_hash"] is True
    for how in ("serial", "workers", "ray"):
        assert out[f"{how}_scoops_per_s"] > 0
    assert out["ray_task_overhead_s"] > 0 and out["scoop_build_s"] > 0
    assert np.isfinite([out["commit_fixed_s"], out["commit_per_record_s"]]).all()  # a fit: noise may tip a sign


def test_a_time_budget_reaches_the_units_and_resume_finishes(tmp_path, fork_hashes, cluster):
    """Ray tasks are handed the run's deadline; a unit that stops at it (BudgetStop) ends the run with the
    units before it committed; --resume completes it with the uninterrupted hash. Units from 3 on stop
    whenever a deadline is set, so the outcome does not depend on the machine's speed."""
    inner = make_plan(str(tmp_path))

    def make_unit(u: int, deadline: float | None = None):
        if deadline is not None and u >= 3:
            raise generate.BudgetStop(f"unit {u} would end after the deadline")
        return inner.make_unit(u)

    budgeted = Plan(generator=inner.generator, config=inner.config, unit_count=inner.unit_count, make_unit=make_unit,
                    hidden_fields=HIDDEN, batch_units=2, unit_deadline=True)
    out = tmp_path / "s.zarr"
    partial = distributed.run(budgeted, out, distributed.RayOptions(units_per_task=1), progress=False,
                              time_budget_s=600.0)
    assert partial.units_done == 3 and not partial.complete  # tasks in flight finish: units 0-2 commit
    store = distributed.run(make_plan(str(tmp_path)), out, mode="resume", progress=False)
    assert store.complete and store.content_hash == fork_hashes["test"]


def test_an_address_where_nothing_answers_is_a_one_line_error():
    """--ray HOST:PORT with no Ray head there fails at once, naming the address and how to start a head."""
    import socket

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens on it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(distributed.RayError, match=f"--ray 127.0.0.1:{port}: nothing answers there .*ray start --head"):
        distributed._check_reachable(f"127.0.0.1:{port}")
    distributed._check_reachable("auto")  # left to ray.init, which fails fast by itself
