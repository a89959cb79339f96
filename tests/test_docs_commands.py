"""Every command in README.md and docs/*.md runs: bash lines one by one, python blocks
as scripts, in one temporary folder (quickstart first, since later docs use its store), with
PBBENCH_RUNS pointing there. Lines marked "(not run in tests: <reason>)" are skipped; the
README's set-up (venv, pip) is what .ci/run itself does, and its test command is this run."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIP = "(not run in tests:"
SETUP = ("python3 -m venv", ". .venv/bin/activate", "pip install")
TEST_COMMAND = "python -m pytest -n 2 --dist loadfile"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def doc_files() -> list[Path]:
    docs = sorted((REPO / "docs").glob("*.md"), key=lambda p: (p.name != "quickstart.md", p.name))
    return [REPO / "README.md", *docs]


def commands() -> list[tuple[str, str, str]]:
    """(doc, kind, text) in run order: kind "sh" for one shell line, "py" for a python block."""
    out = []
    for doc in doc_files():
        for lang, body in FENCE.findall(doc.read_text()):
            if lang == "python":
                out.append((doc.name, "py", body))
            elif lang in ("bash", "sh", ""):
                for line in body.splitlines():
                    line = line.strip()
                    if not line or line.startswith("#") or SKIP in line:
                        continue
                    steps = [s.strip() for s in line.split("&&")]
                    steps = [s for s in steps if not s.startswith(SETUP)]  # .ci/run does the set-up
                    steps = [s for s in steps if s != TEST_COMMAND]  # the test command is this run
                    if steps:
                        out.append((doc.name, "sh", " && ".join(steps)))
    return out


def test_docs_have_commands_and_skips_give_reasons():
    cmds = commands()
    assert any(d == "quickstart.md" for d, _, _ in cmds) and any(d == "README.md" for d, _, _ in cmds)
    for doc in doc_files():
        for _, body in FENCE.findall(doc.read_text()):
            for line in (li for li in body.splitlines() if SKIP in li):
                assert re.search(r"\(not run in tests: \w[^)]*\)", line), f"{doc.name}: skip without a reason: {line}"


def test_every_docs_command_runs(tmp_path):
    env = os.environ | {"PBBENCH_RUNS": str(tmp_path / "runs"), "PYTHONUNBUFFERED": "1"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # pbdata / pbbench scripts
    for doc, kind, text in commands():
        if kind == "py":
            script = tmp_path / "docs_block.py"
            script.write_text(text)
            r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True)
        else:
            r = subprocess.run(text, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True,
                               executable="/bin/bash")
        if r.returncode != 0:
            pytest.fail(f"{doc}: `{text.strip().splitlines()[0]}` exited {r.returncode}:\n{r.stderr[-2000:]}")
