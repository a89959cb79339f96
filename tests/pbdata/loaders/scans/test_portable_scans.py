"""The simulated scans and their import come out the same bits on every x86-64 CPU.

numpy's float64 sin, cos and arctan2 run CPU-specific vector kernels (X86_V3 here, X86_V4 on
AVX-512, X86_V2 with dispatch off) whose last bits differ; a ray moved by an ulp changes the
scan and the imported store. The renderer takes its angles from the C library's scalar
functions and writes its matrix products out, so the store hash is pinned here and again in a
process whose numpy runs its baseline kernels only and whose numba compiles for a generic x86-64.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[3]
GOLDEN_HASH = "500ca6b55a50f1d76fafb6392272528e41a0fe1e70346d2ae7dbff7d09eb49ff"  # made on an AMD EPYC (AVX2)

_SCRIPT = """
import sys, tempfile
from pathlib import Path
import numpy as np
sys.path.insert(0, sys.argv[1])
from conftest import HIDDEN, make_episode
from pbdata.loaders.scans import importer, render
from pbdata.store import Store

root = Path(tempfile.mkdtemp())
rng = np.random.default_rng(5)
with Store.create(root / "s.zarr", generator="test", config={}, hidden_fields=HIDDEN) as s:
    s.append([make_episode(rng, e, 2, scene_seed=e) for e in range(3)])
render.render_store(root / "s.zarr", root / "scans", seed=3, formats=("las", "ply", "e57", "xyz"), progress=False)
store = importer.import_scans(root / "scans", root / "real.zarr", importer.ImportConfig(split_segments=(1, 1, 1)),
                              progress=False, workers=1)
print(store.content_hash)
"""


def _hash(env: dict[str, str]) -> str:
    res = subprocess.run([sys.executable, "-c", _SCRIPT, str(TESTS)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout.strip().splitlines()[-1]


def test_rendered_and_imported_scans_hash_the_same_on_the_narrowest_cpu_paths():
    import numpy._core._multiarray_umath as umath

    narrow = dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(umath.__cpu_dispatch__), NUMBA_CPU_NAME="generic",
                  NUMBA_CPU_FEATURES="")
    here = _hash(dict(os.environ))
    assert here == _hash(narrow)
    assert here == GOLDEN_HASH
