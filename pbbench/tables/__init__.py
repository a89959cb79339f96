"""The paper's tables and figures as recipes: data -> models -> protocol -> leaderboard rows.

One module per data family: ``minislope`` (table1-3, table6 and the figure studies on the
controlled panels), ``mpm`` (table4, table7-9 on the Newton/MPM collection), ``real`` (table5 on
scan data). Each recipe takes a ``RunContext`` and returns ``(rows, meta)``; ``pbbench.runner``
runs them, caches their work and writes the leaderboards. A new table is one function here and one
entry in ``TABLES`` and ``DESCRIPTIONS``, whose last parenthesis names the stores it reads
(``stores_read``; ``READERS`` inverts it for ``RunContext``'s missing-store errors).
"""

from __future__ import annotations

import re
from collections.abc import Callable

from pbbench import leaderboard as lb
from pbbench.context import STORE_NAMES, STORE_READERS, RunContext
from pbbench.tables.closed_loop import closed_loop
from pbbench.tables.drift import DRIFT_DESCRIPTIONS, DRIFT_TABLES
from pbbench.tables.minislope import fig_decision, fig_persistence, fig_rollout, table1, table2, table3, table6
from pbbench.tables.mpm import MPM_TABLES
from pbbench.tables.real import REAL_TABLES
from pbbench.tables.transfer import TRANSFER_DESCRIPTIONS, TRANSFER_TABLES

TABLES: dict[str, Callable[[RunContext], tuple[list[lb.Row], dict]]] = {
    "table1": table1, "table2": table2, "table3": table3, "table6": table6,
    "fig-rollout": fig_rollout, "fig-decision": fig_decision, "fig-persistence": fig_persistence}
MINISLOPE_NAMES = tuple(TABLES)
TABLES.update(DRIFT_TABLES)  # drift (beyond the paper; run by name, not in `all`)
TABLES.update(MPM_TABLES)  # table4, table7, table8, table9 (Newton/MPM)
TABLES.update(REAL_TABLES)  # table5 (scan data: --store scans=PATH, else simulated scans)
TABLES["closed-loop"] = closed_loop  # beyond the paper; not in `all`
TABLES.update(TRANSFER_TABLES)  # transfer (beyond the paper; MiniSlope and MPM; not in `all`)
FIGURES = ("fig-ambiguity", "fig-terrain")
"""Data figures drawn from one store each (no training)."""
NAMES = tuple(TABLES) + FIGURES + ("signal", "claims", "all")
SIGNAL_PANELS = ("ablation", "tiles", "decision", "revisit")

DESCRIPTIONS = {
    "table1": "matched-history model comparison: J1, J1:5, regret of the four models (Table 1; tiles, rollout, decision)",
    "table2": "fixed-network memory interventions on the trained PileBelief (Table 2; tiles)",
    "table3": "revisit height MAE, zero vs correct memory (Table 3; revisit)",
    "table4": "Newton/MPM held-out materials: Local, fixed first three, recent three (Table 4; mpm)",
    "table5": "scan-data prediction on held-out segments (Table 5; scans, default simulated scans)",
    "table6": "cumulative deployment-information ablation (Table 6; ablation)",
    "table7": "Newton/MPM errors by held-out material group (Table 7; mpm)",
    "table8": "Newton/MPM newly collected target subset (Table 8; mpm)",
    "table9": "Newton/MPM history masking in the 15-m scenes (Table 9; mpm)",
    "fig-rollout": "observation-free rollout J_1:h and controls (Fig. 4a; tiles, rollout)",
    "fig-decision": "offline decision: regret, Top-1, pairwise, with evidence interventions (Fig. 4b-d; tiles, decision)",
    "fig-persistence": "memory structure, revisit, recursive state (Fig. 3; sequential, revisit)",
    "fig-ambiguity": "the ambiguity pair: one view, two outcomes (Fig. 1; ambiguity)",
    "fig-terrain": "a terrain transition before and after a scoop (Fig. 5b style; sequential)",
    "closed-loop": "closed-loop excavation on held-out piles: each model's decision head vs oracle and random (docs/closed-loop.md; tiles, decision)",
    "signal": "hidden-state signal report of the matched panels, no training (signal.md; ablation, tiles, decision, revisit)",
    "claims": "the paper's claims against the leaderboards at this scale (claims.md)",
    **DRIFT_DESCRIPTIONS,
    **TRANSFER_DESCRIPTIONS,
    "all": "signal, every MiniSlope table and figure, then claims (MPM tables and table5 run by name)",
}
"""One line per name for `pbbench run --list`."""
assert set(DESCRIPTIONS) == set(NAMES), sorted(set(NAMES) ^ set(DESCRIPTIONS))


def stores_read(name: str) -> tuple[str, ...]:
    """The stores ``name`` reads as its `pbbench run --list` line names them: the store names
    (``STORE_NAMES``) among the words of the line's last parenthesis, e.g. "(Table 4; mpm)"."""
    words = set(re.findall(r"[\w-]+", DESCRIPTIONS[name].rpartition("(")[2]))
    return tuple(s for s in STORE_NAMES if s in words)


READERS = {store: tuple(n for n in NAMES if store in stores_read(n)) for store in STORE_NAMES}
"""Store name -> the names whose `--list` line names it, in `--list` order."""
STORE_READERS.update(READERS)
