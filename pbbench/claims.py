"""The paper's claims as paired tests over the leaderboards a run wrote (`pbbench run claims`).

Each comparison is a signed sum of leaderboard cells of one table, claimed positive. Rows of one
table hold one value per training seed in the same seed order, on the same evaluation targets,
so the sum is formed per seed and its mean gets a paired Student-t interval over the seeds. A
comparison "holds" when that interval lies above zero, "does not hold" when it lies below, and is
"undecided" otherwise; a claim holds when all its comparisons hold and does not hold when any
does not.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pbbench.errors import MissingFileError
from pbbench.leaderboard import git_commit, read_provenance
from pbbench.stats import t_interval, t_test_p

Cell = tuple[str, str]  # (row group, metric) of a leaderboard table


@dataclasses.dataclass(frozen=True)
class Comparison:
    table: str
    terms: tuple[tuple[float, Cell], ...]
    """sum(coef * cell) per seed; the claim is that it is positive."""
    name: str = ""
    """How the comparison reads where the signed sum does not say it plainly."""

    @classmethod
    def higher(cls, table: str, worse: Cell, better: Cell) -> Comparison:
        """``worse`` minus ``better`` of a lower-is-better metric."""
        return cls(table, ((1.0, worse), (-1.0, better)))

    def label(self) -> str:
        """e.g. "J1(Local) - J1(PileBelief)"."""
        if self.name:
            return self.name
        out = ""
        for k, (coef, (group, metric)) in enumerate(self.terms):
            sign = ("- " if coef < 0 else "+ ") if k else ("-" if coef < 0 else "")
            scale = f"{abs(coef):g} " if abs(coef) != 1.0 else ""
            out += f"{' ' if k else ''}{sign}{scale}{metric}({group})"
        return out


@dataclasses.dataclass(frozen=True)
class Claim:
    number: int
    text: str
    comparisons: tuple[Comparison, ...]


def _pairs(table: str, worse: Sequence[str], better: Sequence[str], metrics: Sequence[str]) -> tuple[Comparison, ...]:
    return tuple(Comparison.higher(table, (w, m), (b, m)) for m in metrics for w in worse for b in better)


def _gain_over(best: int, other: int, steps: Sequence[str]) -> Comparison:
    """J gain of adding step ``best`` minus the gain of adding step ``other`` (table6, per seed)."""
    coef: dict[Cell, float] = {}
    for k, sign in ((best, 1.0), (other, -1.0)):
        for c, cell in ((1.0, (steps[k - 1], "J")), (-1.0, (steps[k], "J"))):
            coef[cell] = coef.get(cell, 0.0) + sign * c
    return Comparison("table6", tuple((c, cell) for cell, c in coef.items() if c != 0.0),
                      name=f"gain({steps[best]}) - gain({steps[other]}), gain(step) = J(step before) - J(step)")


ABLATION_STEPS = ("Height", "+ gradient", "+ action envelope", "+ sweep volume", "+ mass/flow prior", "+ completed history")
T1 = ("J1", "J1:5", "regret")
CLAIMS: tuple[Claim, ...] = (
    Claim(1, "PileBelief has the lowest J1, J1:5 and regret of the four models (Table 1)",
          _pairs("table1", ("Local", "ConvGRU", "History Transformer"), ("PileBelief",), T1)),
    Claim(2, "Local is worst on each; the history baselines lie below Local (Table 1)",
          _pairs("table1", ("Local",), ("ConvGRU", "History Transformer"), T1)),
    Claim(3, "every Table 2 intervention raises J over PileBelief",
          _pairs("table2", ("Shifted spatial", "Misaligned action", "Wrong response", "Local / empty"),
                 ("PileBelief",), ("J",))),
    Claim(4, "correct memory beats zero memory at revisit gap 1 and still at gap 20 (Table 3)",
          _pairs("table3", ("Zero memory",), ("PileBelief (correct memory)",), ("height_mm_gap1", "height_mm_gap20"))),
    Claim(5, "completed history gives the largest gain of the cumulative ablation (Table 6)",
          tuple(_gain_over(len(ABLATION_STEPS) - 1, k, ABLATION_STEPS) for k in range(1, len(ABLATION_STEPS) - 1))),
    Claim(6, "spatial recurrent memory beats global recurrent beats current-only (Fig. 3a)",
          (Comparison.higher("fig-persistence", ("Global recurrent", "height_mm"), ("Spatial ConvGRU", "height_mm")),
           Comparison.higher("fig-persistence", ("Current-only (Local)", "height_mm"), ("Global recurrent", "height_mm")))),
    Claim(7, "the latest-event-only cache is worse than the full recursive state at ten interactions (Fig. 3c)",
          (Comparison.higher("fig-persistence", ("Ten-interaction endpoint", "height_mm_latest_event_only"),
                             ("Ten-interaction endpoint", "height_mm_full_state")),)),
    Claim(8, "shifted / wrong-response imagined evidence raises J1:5; belief beats Local on the height-only "
             "rollout control (Fig. 4a)",
          _pairs("fig-rollout", ("PileBelief, shifted spatial", "PileBelief, wrong response"), ("PileBelief",), ("J_1:5",))
          + (Comparison.higher("fig-rollout", ("Local (height-only feedback)", "height_mm_step5"),
                               ("PileBelief (height-only feedback)", "height_mm_step5")),)),
    Claim(9, "(MPM) recent history beats fixed early history and Local on height (Tables 4, 7)",
          _pairs("table4", ("Local", "Fixed first three"), ("Recent three",), ("height_mm",))),
)


@dataclasses.dataclass
class Board:
    """One leaderboard as written: per-seed values by cell, and its provenance."""

    cells: dict[Cell, np.ndarray]
    provenance: dict


def read_board(csv_path: Path) -> Board:
    """The ``<name>.csv`` and the provenance block of ``<name>.md`` beside it."""
    cells = {}
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            cells[(row["group"], row["metric"])] = np.array([float(v) for v in row["values"].split()], np.float64)
    return Board(cells, read_provenance(csv_path.with_suffix(".md")))


VERDICTS = {1: "holds", -1: "does not hold", 0: "undecided"}


def evaluate(boards: dict[str, Board]) -> tuple[list[dict], list[dict]]:
    """(comparison rows, claim rows) over the boards present; a claim whose table is missing is "not run"."""
    comps, claims = [], []
    for claim in CLAIMS:
        verdicts = []
        for c in claim.comparisons:
            row = {"claim": claim.number, "table": c.table, "comparison": c.label()}
            board = boards.get(c.table)
            missing = [cell for _, cell in c.terms if board is None or cell not in board.cells]
            sizes = {board.cells[cell].size for _, cell in c.terms} if not missing else set()
            if missing or len(sizes) != 1:
                why = ("not run" if board is None else f"missing row {missing[0][1]}({missing[0][0]})" if missing
                       else f"unpaired: rows hold {sorted(sizes)} values")
                row.update(mean=float("nan"), low=float("nan"), high=float("nan"), n=0, p=float("nan"), verdict=why)
            else:
                d = sum(coef * board.cells[cell] for coef, cell in c.terms)
                ci = t_interval(d, unit="seed")
                row.update(mean=ci.mean, low=ci.low, high=ci.high, n=ci.n, p=t_test_p(d), verdict=VERDICTS[ci.excludes_zero()],
                           seeds=board.provenance.get("seeds"))
            verdicts.append(row["verdict"])
            comps.append(row)
        if any(v == "not run" or v.startswith(("missing", "unpaired")) for v in verdicts):
            overall = "not run"
        elif "does not hold" in verdicts:
            overall = "does not hold"
        elif all(v == "holds" for v in verdicts):
            overall = "holds"
        else:
            overall = "undecided"
        claims.append({"claim": claim.number, "text": claim.text, "verdict": overall,
                       "holds": verdicts.count("holds"), "comparisons": len(verdicts)})
    return comps, claims


def write(out_dir: Path, command: str) -> Path:
    """Read the leaderboards in ``out_dir`` and write ``claims.md`` and ``claims.csv`` there."""
    out_dir = Path(out_dir)
    boards = {p.stem: read_board(p) for p in sorted(out_dir.glob("*.csv")) if p.stem != "claims"}
    if not boards:
        raise MissingFileError(f"claims: no leaderboard CSVs in {out_dir}; run `pbbench run all` at this scale first")
    comps, claims = evaluate(boards)
    with open(out_dir / "claims.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["claim", "table", "comparison", "mean", "low", "high", "n", "p", "verdict"],
                           extrasaction="ignore")
        w.writeheader()
        w.writerows(comps)

    def num(x: float) -> str:
        return "-" if not np.isfinite(x) else f"{x:.4g}"

    sources = {name: {k: b.provenance.get(k) for k in ("commit", "seeds", "datasets", "device", "scale")}
               for name, b in boards.items()}
    lines = ["# claims", "", "The paper's claims (SPEC §7) as paired tests on the leaderboards beside this file.", "",
             "Each comparison is formed per training seed (same seed, same evaluation targets) and is claimed "
             "positive; its 95% CI is the Student-t interval of the mean over the seeds (df = n - 1), p the two-sided "
             "one-sample t test of zero. A comparison holds when the CI lies above zero, does not hold when it lies "
             "below, else it is undecided; a claim holds when all its comparisons hold. Intervals are per comparison, "
             f"not corrected for the {sum(c['comparisons'] for c in claims)} comparisons made; seeds vary training on "
             "fixed evaluation data.", "",
             "| claim | verdict | comparisons holding | statement |", "|---|---|---|---|"]
    lines += [f"| {c['claim']} | {c['verdict']} | {c['holds']} of {c['comparisons']} | {c['text']} |" for c in claims]
    lines += ["", "## Comparisons", "", "| claim | table | claimed > 0 | mean | 95% CI | p | n | verdict |",
              "|---|---|---|---|---|---|---|---|"]
    for r in comps:
        ci = "-" if not np.isfinite(r["low"]) else f"[{r['low']:.4g}, {r['high']:.4g}]"
        lines.append(f"| {r['claim']} | {r['table']} | {r['comparison']} | {num(r['mean'])} | {ci} | {num(r['p'])} | "
                     f"{r['n']} | {r['verdict']} |")
    lines += ["", "## Provenance", "", "```json",
              json.dumps({"command": command, "commit": git_commit(), "sources": sources}, indent=2, sort_keys=True,
                         default=str), "```", ""]
    path = out_dir / "claims.md"
    path.write_text("\n".join(lines))
    return path
