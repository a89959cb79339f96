"""Imports run one way: schema -> store -> generators/loaders -> dataset view -> models -> training ->
protocols -> tables and leaderboards -> runner and CLIs (SPEC §2). Parsed from the source, so an
import against the order fails here before it can hide in a late import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pbdata", "pbbench", "baselines")

# Layers, lowest first: a module may import its own layer and those below, never one above. The store
# sits below the generators and loaders because they write through it (data flows into it).
LAYERS = [
    ("pbdata", "pbdata.errors", "pbdata.config", "pbdata.scale", "pbdata.environment", "pbdata.utility",
     "pbdata.schema"),
    ("pbdata.store", "pbdata.splits", "pbdata.migrate"),
    ("pbdata.generate", "pbdata.distributed", "pbdata.generators", "pbdata.loaders", "pbdata.ops", "pbdata.ops_perf"),
    ("pbdata.dataset", "pbdata.torch"),
    ("pbdata.views", "pbdata.cli"),
    ("pbbench", "pbbench.errors", "pbbench.config", "pbbench.scales", "pbbench.stats", "pbbench.features",
     "pbbench.data"),
    ("pbbench.models", "baselines"),
    ("pbbench.train",),
    ("pbbench.protocols",),
    ("pbbench.leaderboard", "pbbench.claims", "pbbench.figures", "pbbench.predictors", "pbbench.context",
     "pbbench.tables", "pbbench.predictions", "pbbench.score"),
    ("pbbench.runner", "pbbench.cli"),
]
FORBIDDEN = {  # beyond the layer order: who must never import what
    "pbbench.models": ("pbdata.store", "zarr"),  # models read tensors, never the store
    "baselines": ("pbdata.store", "zarr"),
}
LAZY = {  # function-local imports of the project's own modules: heavy optional backends only
    ("pbdata/generators/minislope/perf.py", "pbdata.generators.minislope.relax_torch"),  # torch
    ("pbdata/generators/mpm/sim.py", "pbdata.generators.mpm._kernels"),  # warp
}


def _module(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sources() -> dict[str, Path]:
    return {_module(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _layer(module: str) -> int:
    """Index of the most specific layer prefix of ``module``."""
    best, rank = -1, None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank is not None, f"{module}: in no layer of tests/test_imports.py; add it where it belongs"
    return rank


def _imports(path: Path, module: str, modules: set[str]) -> list[tuple[str, int, bool]]:
    """(imported module, line, at module top) for every import of the path, third-party ones included."""
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    top = {id(n) for n in tree.body} | {id(n) for s in tree.body if isinstance(s, (ast.If, ast.Try))
                                         for n in ast.walk(s)}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]
            out += [(s, node.lineno, id(node) in top) for s in subs]
            if len(subs) < len(node.names):  # names from the module itself
                out.append((base, node.lineno, id(node) in top))
    return out


def _type_checking_lines(path: Path) -> set[int]:
    """Lines under ``if TYPE_CHECKING:`` (annotations only, never run)."""
    lines = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING":
            lines |= {n.lineno for n in ast.walk(node) if hasattr(n, "lineno")}
    return lines


@pytest.fixture(scope="module")
def graph():
    sources = _sources()
    modules = set(sources)
    return {m: [(t, line, top) for t, line, top in _imports(p, m, modules) if line not in _type_checking_lines(p)]
            for m, p in sources.items()}, sources


def test_every_import_runs_down_the_layers(graph):
    """No module imports a module of a later layer (pbdata never imports pbbench; models never import
    training or protocols; training never imports protocols; protocols never import tables or the CLI)."""
    imports, _ = graph
    bad = [f"{m} -> {t} (line {line})" for m, rows in imports.items() for t, line, _ in rows
           if t.split(".")[0] in PACKAGES and _layer(t) > _layer(m)]
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_models_never_touch_the_store(graph):
    imports, _ = graph
    bad = [f"{m} -> {t} (line {line})" for m, rows in imports.items() for t, line, _ in rows
           for owner, banned in FORBIDDEN.items() if (m == owner or m.startswith(owner + "."))
           for b in banned if t == b or t.startswith(b + ".")]
    assert not bad, "\n".join(bad)


def test_own_modules_are_imported_at_module_top(graph):
    """A function-local import of a project module hides an edge of this graph; only the heavy
    optional backends (torch inside pbdata, warp) load lazily."""
    imports, sources = graph
    bad = [f"{sources[m].relative_to(REPO)}:{line}: {t}" for m, rows in imports.items() for t, line, top in rows
           if not top and t.split(".")[0] in PACKAGES and (str(sources[m].relative_to(REPO)), t) not in LAZY]
    assert not bad, "function-local imports of project modules:\n" + "\n".join(bad)


def test_no_import_cycle_between_modules(graph):
    """Module-top imports form no cycle (a cycle works only by the order modules happen to load)."""
    imports, _ = graph
    edges = {m: {t for t, _, top in rows if top and t in imports and t != m and not m.startswith(t + ".")}
             for m, rows in imports.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> list[str] | None:
        state[m] = 1
        for t in sorted(edges[m]):
            if state.get(t) == 1:
                return path + [m, t]
            if t not in state and (cycle := visit(t, path + [m])) is not None:
                return cycle
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (cycle := visit(m, [])) is not None:
            pytest.fail("import cycle: " + " -> ".join(cycle[cycle.index(cycle[-1]):]))


def test_the_layer_check_catches_an_arrow_against_the_order(tmp_path):
    """The checker itself: a pbdata module importing pbbench, and a model importing training, are found."""
    assert _layer("pbdata.store") < _layer("pbbench.models.local") < _layer("pbbench.train.stages")
    assert _layer("pbbench.protocols.onestep") < _layer("pbbench.tables.minislope") < _layer("pbbench.cli")
    src = tmp_path / "m.py"
    src.write_text("from pbbench.train import TrainConfig\n\ndef f():\n    from pbdata import store\n")
    rows = _imports(src, "pbbench.models.fake", {"pbdata.store", "pbbench.train"})
    assert ("pbbench.train", 1, True) in rows and ("pbdata.store", 4, False) in rows
