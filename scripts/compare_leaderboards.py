#!/usr/bin/env python
"""Compare leaderboards made on a GPU with the committed CPU ones, row by row (GPU numbers are not bit-reproducible, docs/benchmark.md).

Usage: python scripts/compare_leaderboards.py GPU_DIR [CPU_DIR]   (CPU_DIR default: leaderboards)

GPU_DIR holds the ``<name>.csv`` files of ``pbbench run all --scale paper --device cuda``
(scripts/gpu_tables.sh returns them as leaderboards-gpu.tar.gz). For every (table, row,
metric) both have, prints our value on each device, their difference, and the difference in
units of the CPU row's 95 % half-width: GPU kernels are not bit-reproducible (docs/benchmark.md),
so rows agree when the GPU value lies inside the CPU interval (|ratio| <= 1). The last lines
count the rows beyond it and the claims whose verdict differs.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path


def rows(path: Path) -> dict[tuple[str, str], dict]:
    with open(path, newline="") as f:
        return {(r.get("group", r.get("claim", "")), r.get("metric", r.get("comparison", ""))): r for r in csv.DictReader(f)}


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    gpu, cpu = Path(argv[0]), Path(argv[1] if len(argv) > 1 else "leaderboards")
    beyond = compared = 0
    print("| table | row | metric | CPU | GPU | GPU - CPU | / CPU half-width |")
    print("|---|---|---|---|---|---|---|")
    for g in sorted(gpu.glob("*.csv")):
        c = cpu / g.name
        if not c.is_file() or g.stem == "claims":
            continue
        cr, gr = rows(c), rows(g)
        for key in sorted(cr.keys() & gr.keys()):
            a, b = float(cr[key]["ours"]), float(gr[key]["ours"])
            half = (float(cr[key]["ci95_high"]) - float(cr[key]["ci95_low"])) / 2 if cr[key].get("ci95_high") else math.nan
            ratio = (b - a) / half if half and not math.isnan(half) else math.nan
            compared += 1
            beyond += int(abs(ratio) > 1) if not math.isnan(ratio) else 0
            print(f"| {g.stem} | {key[0]} | {key[1]} | {a:.5g} | {b:.5g} | {b - a:+.3g} | {ratio:+.2f} |")
    print(f"\n{compared} rows compared; {beyond} with the GPU value outside the CPU row's 95 % interval")
    if (gpu / "claims.csv").is_file() and (cpu / "claims.csv").is_file():
        cg, cc = rows(gpu / "claims.csv"), rows(cpu / "claims.csv")
        differ = [k for k in cc.keys() & cg.keys() if cc[k]["verdict"] != cg[k]["verdict"]]
        print(f"claims: {len(differ)} of {len(cc.keys() & cg.keys())} comparisons changed verdict"
              + "".join(f"\n  claim {k[0]} {k[1]}: CPU {cc[k]['verdict']}, GPU {cg[k]['verdict']}" for k in sorted(differ)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
