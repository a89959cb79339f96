"""The package as a user gets it: `python -m build`, `pip install dist/*.whl` into a clean venv, then
`pbbench run table1 --scale smoke` from an empty folder writes under $PBBENCH_HOME or that folder,
never into the venv, and reads the committed leaderboards shipped in the wheel."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from pbbench.errors import RunError

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "baselines", "pbbench", "pbdata", "leaderboards")
"""What the build reads (pyproject's packages, package-dir and readme): copied out so the build writes
nothing (egg-info, build/) into the tree and no stale build/ output can reach the wheel."""
PACKAGES = ("baselines", "pbbench", "pbdata")
INSTALLED = f"pilebelief {tomllib.loads((REPO / 'pyproject.toml').read_text())['project']['version']} (installed)"
"""The provenance "commit" of a run from the wheel."""
TABLE1_PANELS = ("tiles", "decision", "rollout")
"""The stores `pbbench run table1 --scale smoke` generates (runs/data/smoke/<panel>-seed0.zarr)."""


def _tree_packages() -> set[str]:
    return {".".join(p.parent.relative_to(REPO).parts) for top in PACKAGES for p in (REPO / top).rglob("*.py")
            if "__pycache__" not in p.parts}


def test_pyproject_lists_every_package_of_the_tree():
    """pyproject lists its packages (discovery cannot map leaderboards/ to pbbench._leaderboards): a new
    subpackage missing from the list would be missing from the wheel."""
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    assert sorted(_tree_packages() - listed) == [], "add these to [tool.setuptools] packages in pyproject.toml"
    assert sorted(listed - _tree_packages()) == ["pbbench._leaderboards"]


FOLDERS = """
import importlib, json, os, sys
from pbbench import leaderboard as lb
out = []
for case in json.loads(sys.argv[1]):
    for k in ("PBBENCH_HOME", "PBBENCH_RUNS"):
        os.environ.pop(k, None)
    os.environ.update(case)
    importlib.reload(lb)
    out.append([str(p) for p in (lb.REPO, lb.RUNS, lb.LEADERBOARDS, lb.committed_leaderboards())])
print(json.dumps(out))
"""


def test_a_checkout_keeps_its_folders_and_pbbench_home_moves_the_outputs(tmp_path):
    """From the source tree runs/ and leaderboards/ are the repository's wherever the command runs;
    $PBBENCH_HOME moves what a run writes (PBBENCH_RUNS still moves runs/ alone), never the committed ones."""
    home, runs = tmp_path / "home", tmp_path / "elsewhere"
    cases = [{}, {"PBBENCH_HOME": str(home)}, {"PBBENCH_HOME": str(home), "PBBENCH_RUNS": str(runs)}]
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    r = _check([sys.executable, "-c", FOLDERS, json.dumps(cases)], cwd=tmp_path, env=env)
    repo, boards = str(REPO), str(REPO / "leaderboards")
    assert json.loads(r.stdout) == [[repo, str(REPO / "runs"), boards, boards],
                                    [repo, str(home / "runs"), str(home / "leaderboards"), boards],
                                    [repo, str(runs), str(home / "leaderboards"), boards]]
    assert list(tmp_path.iterdir()) == []


def test_an_installed_package_never_writes_into_itself(monkeypatch):
    """With no checkout around the code, a leaderboard aimed inside the package is refused before
    anything is written."""
    from pbbench import leaderboard as lb

    monkeypatch.setattr(lb, "REPO", None)
    monkeypatch.delenv("PBBENCH_COMMIT", raising=False)
    inside = Path(lb.__file__).parent / "_written_by_test"
    with pytest.raises(RunError, match="inside the installed package"):
        lb.write("table1", [lb.Row("Local", "J1", [0.5])], {"title": "t"}, scale="paper", out_dir=inside)
    assert not inside.exists()
    assert lb.git_commit() == INSTALLED


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """relative path -> (size, mtime_ns) of every file and folder under ``root``."""
    out = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(folder, name)
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if name in files else 0, st.st_mtime_ns)
    return out


def _check(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{' '.join(cmd[:4])} ... exited {r.returncode}:\n{r.stderr[-2000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """The wheel built from a copy of the sources, installed with torch==2.13.0 (local disk) and its
    dependencies (pip's cache or the registry) in a venv made without pip: the tests' pip installs into it."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(REPO / name, src / name)
    _check([sys.executable, "-m", "build", "--outdir", str(tmp / "dist"), str(src)])
    (wheel,) = (tmp / "dist").glob("*.whl")
    (tmp / "home").mkdir()
    venv = tmp / "venv"
    _check([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    # --no-compile: byte-compiling torch's whole tree costs more than the modules a run imports; the runs
    # below keep the .pyc they write under PYTHONPYCACHEPREFIX, outside the venv, and share them
    pip = [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-compile"]
    _check([*pip, "torch==2.13.0"])
    _check([*pip, str(wheel)])
    drop = ("PYTHONPATH", "PBBENCH_RUNS", "PBBENCH_HOME", "PBBENCH_COMMIT", "NUMBA_CACHE_DIR", "VIRTUAL_ENV",
            "PYTHONDONTWRITEBYTECODE")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    # HOME: the user's caches (numba's kernels, matplotlib's fonts) land in this test's folder
    env |= {"PYTHONPYCACHEPREFIX": str(tmp / "pycache"), "HOME": str(tmp / "home")}
    return {"wheel": wheel, "venv": venv, "python": python, "env": env, "cache": tmp / "home" / ".cache"}


def test_wheel_holds_the_code_and_the_committed_leaderboards(installed):
    """Every module of the tree, and the committed leaderboards' tables and provenance as package data."""
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    modules = {str(p.relative_to(REPO)) for top in PACKAGES for p in (REPO / top).rglob("*.py")
               if "__pycache__" not in p.parts}
    assert sorted(modules - names) == []
    boards = {"pbbench/_leaderboards/" + str(p.relative_to(REPO / "leaderboards"))
              for p in (REPO / "leaderboards").rglob("*") if p.suffix in (".md", ".csv", ".json")}
    assert "pbbench/_leaderboards/minislope-v1/table1.csv" in boards
    assert sorted(boards - names) == []


def _pbbench(installed, args, cwd, **env):
    return _check([str(installed["venv"] / "bin" / "pbbench"), *args], cwd=cwd, env=installed["env"] | env)


PROBE = """
import json, numpy as np, pbbench
from pbbench import leaderboard as lb
from pbdata.generators.minislope import sensing
sensing._bilinear(np.zeros((4, 4)), 1.0, 1.0, 1.0)  # a cached numba kernel, compiled here
print(json.dumps({"package": pbbench.__file__, "runs": str(lb.RUNS), "leaderboards": str(lb.LEADERBOARDS),
                  "committed": str(lb.committed_leaderboards()), "commit": lb.git_commit()}))
"""


def test_installed_package_writes_under_the_working_folder_and_reads_its_leaderboards(installed, tmp_path):
    """Without $PBBENCH_HOME, runs/ and leaderboards/ are folders of the working directory; the committed
    leaderboards are read from the installed package; numba caches under the user's cache folder."""
    before = _snapshot(installed["venv"])
    r = _check([str(installed["python"]), "-c", PROBE], cwd=tmp_path, env=installed["env"])
    got = json.loads(r.stdout)
    site = next((installed["venv"] / "lib").glob("python3*/site-packages"))
    assert Path(got["package"]).parent == site / "pbbench"
    assert (got["runs"], got["leaderboards"]) == (str(tmp_path / "runs"), str(tmp_path / "leaderboards"))
    assert (Path(got["committed"]) / "minislope-v1" / "table1.csv").is_file()
    assert Path(got["committed"]).is_relative_to(site)
    assert got["commit"] == INSTALLED
    assert list((installed["cache"] / "pilebelief" / "numba").rglob("sensing._bilinear-*.nbi"))
    home = tmp_path.parent / f"{tmp_path.name}-home"  # $PBBENCH_HOME moves both, whatever the working folder
    r = _check([str(installed["python"]), "-c", PROBE], cwd=tmp_path, env=installed["env"] | {"PBBENCH_HOME": str(home)})
    got = json.loads(r.stdout)
    assert (got["runs"], got["leaderboards"]) == (str(home / "runs"), str(home / "leaderboards"))
    assert _snapshot(installed["venv"]) == before
    assert list(tmp_path.iterdir()) == []


def test_installed_table1_smoke_generates_its_panels_in_an_empty_folder(installed, tmp_path):
    """The whole run from the wheel in an empty folder, no $PBBENCH_HOME: panels, checkpoints and the
    leaderboard under ./runs, nothing in the venv (numba's kernel caches go to the user's cache folder)."""
    before = _snapshot(installed["venv"])
    r = _pbbench(installed, ["run", "table1", "--scale", "smoke"], tmp_path)
    assert r.stdout.strip().splitlines()[-1] == str(tmp_path / "runs" / "smoke" / "table1.md")
    assert {p.name for p in (tmp_path / "runs" / "data" / "smoke").iterdir()} == {
        f"{p}-seed0.zarr" for p in TABLE1_PANELS}
    assert len(list((tmp_path / "runs" / "smoke" / "results").glob("table1-*.json"))) == 4  # one per model
    assert f'"commit": "{INSTALLED}"' in (tmp_path / "runs" / "smoke" / "table1.md").read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["runs"]
    assert _snapshot(installed["venv"]) == before
