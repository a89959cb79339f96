"""`pbbench` command line: run (paper tables and figures), perf (throughput vs limits), export-targets /
score / export-predictions (outside models, ``pbbench.score``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import pbbench
from pbbench import runner, score, tables
from pbbench.context import RunContext, check_device
from pbbench.errors import PbbenchError, RunError
from pbbench.train import ddp, measure_data_speed, measure_train_speed
from pbdata import distributed, ops_perf
from pbdata.errors import PbdataError
from pbdata.generators import mpm
from pbdata.generators.minislope import perf as minislope_perf
from pbdata.loaders.scans import perf as scans_perf
from pbdata.scale import Scale

PERF_TARGETS = ("minislope", "train", "data", "mpm", "scans", "generate")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbbench", description="PileBelief benchmark harness.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser("run", help="reproduce a paper table or figure (table1..table9, fig-*, all)")
    run.add_argument("name", nargs="?", help="table or figure name; `pbbench run --list` prints them")
    run.add_argument("--list", action="store_true", help="print the table and figure names with what each reproduces")
    run.add_argument("--scale", choices=Scale.choices(), default=Scale.SMOKE.value, help="smoke (minutes on a CPU) | paper | large")
    run.add_argument("--seeds", type=_positive, default=None, help="training seeds (default: 5 at paper scale, 1 at smoke)")
    run.add_argument("--device", default="cpu", help="torch device: cpu, or cuda / cuda:N on a machine with a GPU")
    run.add_argument("--jobs", type=_positive, default=None,
                     help="processes that train and evaluate independent (group, seed) tasks in parallel (default: "
                          "1 at smoke scale and on a GPU, else one per core, at most one per task and per 3 GiB)")
    run.add_argument("--data", metavar="DIR", type=Path,
                     help="a folder of your stores, one per name the table reads: <panel>.zarr (`pbdata generate minislope "
                          "--panel P`), mpm.zarr, scans.zarr (`pbdata import-scans`); nothing is generated")
    run.add_argument("--store", metavar="NAME=PATH", action="append", default=[], type=_store_flag,
                     help="one store by name (a MiniSlope panel, mpm or scans); repeatable; before --data")
    run.add_argument("--mpm-store", metavar="PATH", type=Path,
                     help="same as --store mpm=PATH (default data/mpm.zarr at paper scale)")
    run.add_argument("--data-seed", type=_non_negative, default=0,
                     help="seed of the MiniSlope panels generated under runs/ (default 0; not 0: results go under runs/)")
    run.add_argument("--models", metavar="A,B,...", type=_models_flag, default=None,
                     help="table1 only: models to train and score, built-in names or plug-ins of other installed packages "
                          "(entry point group pilebelief.models: NAME or module:Class; docs/models.md); results go under runs/")
    run.add_argument("--ddp", action="store_true",
                     help="train with torch DistributedDataParallel in the processes `torchrun --nproc-per-node N` "
                          "starts (gloo on CPU, NCCL on CUDA); rank 0 alone writes (docs/training-ddp.md)")
    run.add_argument("--no-progress", action="store_true", help="hide progress bars")

    perf = sub.add_parser("perf", help="measure throughput; ratios are to ceilings measured in the same run")
    perf.add_argument("target", choices=PERF_TARGETS, help="what to measure")
    perf.add_argument("--seconds", type=float, default=3.0, help="time budget per measurement [s]")
    perf.add_argument("--json", action="store_true", help="print the measurements as JSON")
    perf.add_argument("--mpm-scale", choices=Scale.choices(), default=None,
                      help="mpm only: the scene preset whose first segment is timed (default smoke; paper needs a GPU)")
    perf.add_argument("--scoops", type=_positive, default=None,
                      help="mpm only: scoops timed per scene after settling (default 1)")
    perf.add_argument("--scenes", type=_positive, default=None,
                      help="mpm only: segments simulated together in one Newton model, in lockstep (default 1; "
                           "the scale's segments from the first on)")
    perf.add_argument("--records", type=_positive, default=8192,
                      help="data only: records of the store select, merge, export and stats are timed on (default 8192)")
    perf.add_argument("--device", default=None,
                      help="minislope only: also time the torch batched relaxation on this device (e.g. cuda)")
    score.register(sub)  # export-targets, score, export-predictions
    return p


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _store_flag(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH (e.g. tiles=data/tiles.zarr), got {text!r}")
    return name, Path(path)


def _models_flag(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected comma-separated model names (e.g. local,pilebelief), got {text!r}")
    return names


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _run(args: argparse.Namespace) -> int:
    if args.list:
        for name in tables.NAMES:
            print(f"{name:<18} {tables.DESCRIPTIONS[name]}")
        return 0
    if args.name is None:
        raise RunError("pbbench run: name a table or figure (e.g. `pbbench run table1`); `pbbench run --list` prints them")
    if args.name not in tables.NAMES:
        raise RunError(f"unknown table {args.name!r}; valid: {', '.join(tables.NAMES)} (`pbbench run --list`)")
    stores = dict(args.store)
    if args.mpm_store is not None:
        if "mpm" in stores:
            raise RunError("--mpm-store and --store mpm=... both name the MPM store; pass one")
        stores["mpm"] = args.mpm_store
    check_device(args.device)  # before any data, checkpoint or leaderboard is written
    command = "pbbench " + " ".join(args.argv)  # the exact command, for provenance
    try:
        paths = runner.run(args.name, scale=args.scale, seeds=args.seeds, device=args.device,
                           progress=not args.no_progress, command=command,
                           jobs=args.jobs or runner.default_jobs(args.name, args.scale, args.seeds, args.device, args.ddp),
                           data_dir=args.data, stores=stores, data_seed=args.data_seed, models=args.models, ddp=args.ddp)
    finally:
        if args.ddp:
            ddp.close()
    for path in paths:  # rank 0's: the other ranks write nothing
        print(path)
    return 0


def _perf(args: argparse.Namespace) -> int:
    for flag, value, target in (("--mpm-scale", args.mpm_scale, "mpm"), ("--scoops", args.scoops, "mpm"),
                                ("--scenes", args.scenes, "mpm"), ("--device", args.device, "minislope")):
        if value is not None and args.target != target:
            print(f"pbbench: error: {flag} applies to `pbbench perf {target}` only; drop it for {args.target}",
                  file=sys.stderr)
            return 2
    if args.device is not None:
        check_device(args.device)
    if args.target == "minislope":
        result = minislope_perf.measure(seconds=args.seconds, device=args.device)
    elif args.target == "mpm":
        result = mpm.measure(args.mpm_scale or Scale.SMOKE, scoops=args.scoops or 1, scenes=args.scenes or 1)
    elif args.target == "generate":  # serial vs --workers 2 vs --ray on a local 2-CPU cluster
        result = distributed.measure(seconds=args.seconds, workers=2)
    elif args.target == "scans":
        result = scans_perf.measure(seconds=args.seconds)
    elif args.target == "data":  # the smoke tiles panel, generated under runs/ on first use
        tiles = RunContext(progress=False).store("tiles").path
        result = {**measure_data_speed(tiles, seconds=args.seconds), **ops_perf.measure(tiles, args.records)}
    else:
        result = measure_train_speed(seconds=args.seconds)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            if isinstance(v, list):  # per-scoop rows
                v = json.dumps(v)
            print(f"{k:<40} {v:,.4g}" if isinstance(v, float) else f"{k:<40} {v}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    # deterministic cuBLAS on CUDA (set before the first CUDA call; spawned --jobs workers inherit it)
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", pbbench.CUBLAS_WORKSPACE_CONFIG)
    try:
        if args.command == "perf":
            return _perf(args)
        if args.command == "run":
            return _run(args)
        if hasattr(args, "handler"):
            return args.handler(args)
    except (PbbenchError, PbdataError) as e:
        print(f"pbbench: error: {e}", file=sys.stderr)
        return 2
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
