"""`pbdata` command line: generate, import-scans, render-scans, info, validate, view, select, merge, export,
stats.

Entry points only wire parts together; the work lives in pbdata's modules.
"""

from __future__ import annotations

import argparse
import json
import sys

from pbdata import distributed, generate, ops
from pbdata.config import add_flags, flag_values
from pbdata.errors import PbdataError
from pbdata.generators.minislope import panels
from pbdata.generators.minislope.panels import PANELS
from pbdata.generators.minislope.signal import format_report, gates, signal_report
from pbdata.generators.mpm import plan as mpm_plan
from pbdata.loaders import scans
from pbdata.loaders.scans.grid import GridConfig
from pbdata.loaders.scans.icp import IcpConfig
from pbdata.loaders.scans.importer import ImportConfig
from pbdata.loaders.scans.render import ScannerConfig, render_worlds
from pbdata.migrate import migrate as migrate_store
from pbdata.scale import Scale
from pbdata.store import Store
from pbdata.views import ViewError, record_episode, rrd_version, sdk_version, viewer_hint, viewers

EXIT_PARTIAL = 3  # `pbdata validate`: valid records, but fewer units than planned (1 is damage, 2 usage)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbdata", description="PileBelief transition data: generate, inspect, validate.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = sub.add_parser("info", help="summarise a store: counts, schema version, content hash")
    info.add_argument("store", help="path of a pbdata zarr store")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.add_argument("--signal", action="store_true",
                      help="also report the matched panel's signal: within-group variance shares and held-out R^2 of "
                           "V, F, q, R and terrain change from the hidden state, each hidden block and the history")

    val = sub.add_parser(
        "validate", help="check a store fully: exit 0 ok, 1 damaged (one line per problem), 3 partial",
        description="Decode and check every committed record, episode digest and the content hash.",
        epilog=f"exit status: 0 the store is whole and complete (or made before stores recorded their plan: "
               f"'planned count unknown'); 1 it is damaged or invalid, one line per problem; "
               f"{EXIT_PARTIAL} it is valid but partial (fewer units committed than planned, e.g. an "
               "interrupted generate): rerun its `pbdata generate` command with --resume.")
    val.add_argument("store", help="path of a pbdata zarr store")

    view = sub.add_parser("view", help="write an episode as a rerun recording (.rrd) or open the viewer (viz extra)",
                          description="Write one episode as a rerun recording and print the rerun viewer releases "
                                      "that open it (the writing rerun-sdk's minor release or the next one).")
    view.add_argument("store", help="path of a pbdata zarr store")
    view.add_argument("--episode", type=int, required=True, help="episode_id to view (`pbdata info STORE` lists them)")
    view.add_argument("--out", help="path of the .rrd recording to write")
    view.add_argument("--spawn", action="store_true",
                      help="open the rerun viewer (needs a display); with --out also writes the file")
    view.add_argument("--model", metavar="CKPT",
                      help="world-model checkpoint (pbbench): adds predicted dH and outcomes and the imagined rollout")
    view.add_argument("--window", choices=("first", "recent", "all"), default="recent",
                      help="history window the model was trained with (default recent)")
    view.add_argument("--k", type=int, default=3, help="history budget the model was trained with (default 3)")

    gen = sub.add_parser("generate", help="generate transition data into a new store")
    gsub = gen.add_subparsers(dest="generator", required=True, metavar="GENERATOR")
    ms = gsub.add_parser("minislope", help="MiniSlope 2.5D excavation simulator panels (paper Sec. 5.1)")

    ms.add_argument("--panel", required=True, choices=sorted(PANELS), help="which controlled panel to generate")
    _common_generate_flags(ms)
    mpm = gsub.add_parser("mpm", help="Newton/MPM granular excavation collection (paper App. C); needs the mpm extra")
    _common_generate_flags(mpm)
    mpm.add_argument("--scenes", type=_positive, default=None,
                     help="segments stepped together in one Newton model (a unit of work; default: the preset's)")
    mpm.add_argument("--time-budget", type=_positive_float, default=None, metavar="SECONDS",
                     help="stop cleanly at a scoop checkpoint before this many seconds have passed; --resume continues")
    mpm.add_argument("--ray-gpus", type=_non_negative_float, default=None, metavar="G",
                     help="with --ray: GPUs each task (a batch of --scenes segments) asks Ray for (default 1; "
                          "0 simulates on the workers' CPUs)")
    _scan_parsers(sub)
    _ops_parsers(sub)
    _migrate_parser(sub)
    return p


EXIT_OPS = 2  # select / merge / export / stats: bad input (as a bad flag), nothing written
OPS_COMMANDS = ("select", "merge", "export", "stats")


def _ops_parsers(sub) -> None:
    """`select`, `merge`, `export`, `stats` (pbdata.ops, docs/collections.md)."""
    sel = sub.add_parser(
        "select", help="write the records matching filters (with their history) into a new store",
        description="Keep, of each episode with a matching record, its records 1..t_last (t_last its last "
                    "matching scoop): earlier records are the matching ones' history. Filters combine with AND; "
                    "a repeated filter matches any of its values.")
    sel.add_argument("store", help="path of a pbdata zarr store")
    sel.add_argument("--out", required=True, help="path of the store to write")
    sel.add_argument("--material-group", type=int, action="append", default=[], metavar="KG_M3",
                     help="material group label (reference density), e.g. 1400")
    sel.add_argument("--source", action="append", default=[], help="data source, e.g. minislope")
    sel.add_argument("--scenario", action="append", default=[], help="scenario or panel name")
    sel.add_argument("--collection", action="append", default=[], help="collection wave label")
    sel.add_argument("--episode", type=int, action="append", default=[], metavar="ID", help="episode_id")
    sel.add_argument("--split", action="append", default=[],
                     help="split: the store's named split, else pbdata.splits.segment_split with --split-seed")
    sel.add_argument("--split-seed", type=_non_negative, default=0, help="seed of segment_split (default 0)")
    validity = sel.add_mutually_exclusive_group()
    validity.add_argument("--valid", dest="valid", action="store_const", const=True, default=None,
                          help="only valid records")
    validity.add_argument("--invalid", dest="valid", action="store_const", const=False, help="only invalid records")
    sel.add_argument("--scoops", type=_scoop_range, default=(None, None), metavar="FIRST:LAST",
                     help="scoop_index range, inclusive, either end open (e.g. 2:5, 3:, :4)")
    sel.add_argument("--overwrite", action="store_true", help="replace an existing pbdata store at --out")

    mrg = sub.add_parser("merge", help="merge stores of one schema version into a new store",
                         description="Episode ids stay unique (renamed only on collision, the mapping in the output's "
                                     "config); the content hash does not depend on the order of the stores.")
    mrg.add_argument("stores", nargs="+", help="paths of two or more pbdata zarr stores")
    mrg.add_argument("--out", required=True, help="path of the store to write")
    mrg.add_argument("--overwrite", action="store_true", help="replace an existing pbdata store at --out")

    exp = sub.add_parser("export", help="export scalars and outcomes as a table, crops as arrays",
                         description="parquet: OUT and the crops in OUT with suffix .crops.npz; npz: one file with "
                                     "the table columns and the crops (N, 33, 25).")
    exp.add_argument("store", help="path of a pbdata zarr store")
    exp.add_argument("--format", required=True, choices=ops.EXPORT_FORMATS, help="parquet (pyarrow) or npz")
    exp.add_argument("--out", required=True, help="path of the file to write")
    exp.add_argument("--overwrite", action="store_true", help="replace existing files at --out")

    st = sub.add_parser("stats", help="per-field mean/std/min/max/quantiles of valid records, saved in the store",
                        description="One streaming pass; saved in the store's attributes (outside its content hash) "
                                    "keyed by the selected records, and reused by training normalisation when it "
                                    "reads the same records (the benchmark trains on --split train, with --targets "
                                    "for matched panels).")
    st.add_argument("store", help="path of a pbdata zarr store")
    st.add_argument("--split", default=None, help="only this split's records (train, dev, test, ...)")
    st.add_argument("--split-seed", type=_non_negative, default=0, help="seed of segment_split (default 0)")
    st.add_argument("--targets", action="store_true",
                    help="only matched-group targets, where the store has matched groups (what the benchmark trains on)")
    st.add_argument("--json", action="store_true", help="print the statistics as JSON")


def _scoop_range(text: str) -> tuple[int | None, int | None]:
    first, sep, last = text.partition(":")
    try:
        lo = int(first) if first else None
        hi = int(last) if last else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIRST:LAST scoop indices, e.g. 2:5, got {text!r}") from None
    if not sep or (lo is not None and lo < 1) or (lo is not None and hi is not None and hi < lo):
        raise argparse.ArgumentTypeError(f"expected FIRST:LAST with 1 <= FIRST <= LAST, e.g. 2:5, got {text!r}")
    return lo, hi


def _run_ops(args: argparse.Namespace) -> int:
    try:
        if args.command == "select":
            s = ops.select(args.store, args.out, material_group=args.material_group, source=args.source,
                           scenario=args.scenario, collection=args.collection, valid=args.valid,
                           scoop_min=args.scoops[0], scoop_max=args.scoops[1], episode=args.episode,
                           split=args.split, split_seed=args.split_seed, overwrite=args.overwrite)
            kept = s.meta["provenance"][-1]["records"]
            print(f"{args.out}: {s.n_records} records ({kept['matched']} matching, {kept['history_context']} "
                  f"earlier history), {s.n_episodes} segments, hash {s.content_hash[:16]}")
        elif args.command == "merge":
            s = ops.merge(args.stores, args.out, overwrite=args.overwrite)
            print(f"{args.out}: {s.n_records} records, {s.n_episodes} segments ({len(s.meta['provenance'][-1]['renamed'])} renamed), "
                  f"hash {s.content_hash[:16]}")
        elif args.command == "export":
            paths = ops.export(args.store, args.out, args.format, overwrite=args.overwrite)
            print(", ".join(map(str, paths)))
        else:
            r = ops.stats(args.store, args.split, args.split_seed, targets_only=args.targets)
            print(json.dumps(r, indent=2) if args.json else _format_stats(r))
        return 0
    except PbdataError as e:
        print(f"pbdata: error: {e}", file=sys.stderr)
        return EXIT_OPS


def _format_stats(r: dict) -> str:
    sel = r["selection"]
    lines = [f"{r['records']} valid records" + (f" of split {sel['split']}" if sel["split"] else "")
             + (" (matched-group targets)" if sel["targets_only"] else "") + f", saved under {sel['key']}"]
    lines.append(f"{'field':<34}{'count':>10}{'mean':>12}{'std':>12}{'min':>12}{'median':>12}{'max':>12}")
    f = lambda x: f"{x:>12.4g}" if x is not None else f"{'-':>12}"  # noqa: E731
    for name, s in r["fields"].items():
        for j, comp in enumerate(s["components"]):
            label = name if comp == name else f"{name}.{comp}"
            lines.append(f"{label:<34}{s['count'][j]:>10}{f(s['mean'][j])}{f(s['std'][j])}{f(s['min'][j])}"
                         f"{f(s['quantiles']['0.5'][j])}{f(s['max'][j])}")
    return "\n".join(lines)


def _scan_parsers(sub) -> None:
    """`import-scans` and `render-scans` (pbdata.loaders.scans, docs/scans.md)."""
    imp = sub.add_parser(
        "import-scans", help="import real pre/post pile scans and a bucket log into a new store (scans extra)",
        description="Grid the scans named by SCANS_DIR/manifest.csv into schema records (docs/scans.md). A bad row "
                    "is kept as an invalid record with its reason; the last line counts them.")
    imp.add_argument("scans_dir", help="folder holding manifest.csv (scan paths are relative to it)")
    imp.add_argument("--out", required=True, help="path of the zarr store to write")
    mode = imp.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue an interrupted import made with the same flags")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing pbdata store at --out")
    add_flags(imp, GridConfig, "statistic", "min_points", "outlier_k", types={"min_points": _positive})
    add_flags(imp, IcpConfig, "enabled", flags={"enabled": "--icp"})
    add_flags(imp, ImportConfig, "source", "split_seed", types={"split_seed": _non_negative})
    imp.add_argument("--split-segments", default="32:8:20", metavar="TRAIN:DEV:HELDOUT",
                     help="relative segment shares of the split (default 32:8:20, the paper's)")
    imp.add_argument("--workers", type=_positive, default=None, help="processes gridding segments (default: one per core)")
    imp.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    ren = sub.add_parser(
        "render-scans", help="render a store's records into scan files and a manifest with a simulated scanner",
        description="Write what a terrestrial scanner would see of each record's pre and post crops (range noise, "
                    "dropout, occlusion, registration error) as PLY/LAS/E57/... with a manifest.csv that "
                    "`pbdata import-scans` reads (docs/scans.md).")
    ren.add_argument("store", nargs="?", help="path of a pbdata zarr store (MiniSlope, MPM or any other)")
    ren.add_argument("--minislope-worlds", type=_positive, default=None, metavar="N",
                     help="instead of a store: simulate N fresh MiniSlope worlds and scan the whole pile round each entry")
    ren.add_argument("--scoops", type=_positive, default=5, help="with --minislope-worlds: scoops per world (default 5)")
    ren.add_argument("--out", required=True, help="folder to write manifest.csv and scans/ into")
    ren.add_argument("--seed", type=_non_negative, default=0, help="seed of noise, dropout and registration errors")
    ren.add_argument("--formats", default="las,ply,e57",
                     help="comma-separated formats used in turn, record by record: las, laz, ply, e57, xyz, csv")
    ren.add_argument("--max-segments", type=_positive, default=None, help="render only the first N segments")
    add_flags(ren, ScannerConfig, "angular_step_deg", "range_noise_m", "dropout", "registration_error_m")
    ren.add_argument("--overwrite", action="store_true", help="replace an earlier render at --out")
    ren.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _common_generate_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="path of the zarr store to write")
    p.add_argument("--scale", choices=Scale.choices(), default=Scale.SMOKE.value,
                   help="smoke (seconds), paper (paper sizes), large (10x)")
    p.add_argument("--seed", type=_non_negative, default=0,
                   help="generation seed, an integer >= 0 (same seed -> same content hash)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue an interrupted store made with the same flags")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing pbdata store at --out")
    p.add_argument("--batch-units", type=_positive, default=None,
                   help="work units per commit (default: the generator's); a kill loses at most one batch")
    p.add_argument("--workers", type=_positive, default=None,
                   help="processes building units in parallel (default: one per core); output does not depend on it")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--ray", nargs="?", const=LOCAL_RAY, default=None, metavar="ADDRESS",
                   help="build the units as Ray tasks on the cluster at ADDRESS (auto, HOST:6379, ray://HOST:10001), "
                        "or on a local cluster of --workers CPUs when no ADDRESS is given (ray extra; "
                        "docs/distributed.md); output does not depend on it")
    p.add_argument("--ray-retries", type=_non_negative, default=None, metavar="N",
                   help="with --ray: reruns of a task whose worker process died (default 3)")


LOCAL_RAY = "local"  # `--ray` without an address


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}; pass e.g. --seed 0")
    return value


def _summary(store) -> dict:
    idx = store.index()
    valid = idx["valid"].astype(bool)
    by = lambda col: {str(k): int(v) for k, v in idx.groupby(col).size().items()}  # noqa: E731
    return {
        "path": str(store.path),
        "schema_version": store.meta["schema_version"],
        "generator": store.meta["generator"],
        "code_version": store.meta["code_version"],
        "content_hash": store.content_hash,
        "records": store.n_records,
        "episodes": store.n_episodes,
        "units": store.units_done,
        "planned_units": store.planned_units,
        "planned_records": store.planned_records,
        "complete": store.complete,
        "environment": store.meta.get("environment", []),
        "valid": int(valid.sum()),
        "invalid": int((~valid).sum()),
        "failure_reasons": {str(k): int(v) for k, v in idx.loc[~valid, "failure_reason"].value_counts().items()},
        "by_material_group": by("material_group"),
        "by_source": by("source"),
        "by_scenario": by("scenario"),
        "segments_by_source": {str(k): int(v) for k, v in idx.groupby("source")["episode_id"].nunique().items()},
        "hidden_fields": store.hidden_fields,
    }


def _print_summary(s: dict) -> None:
    print(f"store           {s['path']}")
    print(f"schema version  {s['schema_version']}   generator {s['generator']}   code {s['code_version']}")
    print(f"content hash    {s['content_hash']}")
    print(f"records         {_records_line(s)} in {s['episodes']} segments: {s['valid']} valid, {s['invalid']} invalid")
    if s["planned_units"] is None:
        print(f"units           {s['units']:,} committed; planned count unknown (store made before plans were recorded)")
    else:
        state = "complete" if s["complete"] else "partial"
        print(f"units           {s['units']:,} of {s['planned_units']:,} ({state})")
    for env in s["environment"]:
        first, stop = env["episodes"]
        libs = ", ".join(f"{k} {v}" for k, v in env.get("versions", {}).items())
        print(f"made with       segments {first}..{stop - 1}: {libs}; CPU {env.get('cpu') or '?'}")
    for reason, n in s["failure_reasons"].items():
        print(f"  invalid: {reason:<22} {n}")
    for title, key in (("material group", "by_material_group"), ("source", "by_source"), ("scenario", "by_scenario")):
        print(f"by {title}:")
        for k, n in s[key].items():
            print(f"  {k:<24} {n}")
    print(f"hidden fields   {', '.join(s['hidden_fields']) or '-'}")
    if "signal" in s:
        print("signal (within matched groups; 0 = a current-only model's best):")
        print(format_report(s["signal"]))


def _records_line(s: dict) -> str:
    """'512 of 3,840 (partial: run with --resume)', '3840', or '512 (partial: ...)' when records are not planned."""
    of = f" of {s['planned_records']:,}" if s["planned_records"] is not None else ""
    if s["complete"] is False:
        return f"{s['records']:,}{of} (partial: run with --resume)"
    return str(s["records"])


def _run(args: argparse.Namespace) -> int:
    if args.command == "info":
        store = Store.open(args.store)
        summary = _summary(store)
        if args.signal:
            summary["signal"] = signal_report(store)
            summary["signal"]["gates"] = gates(summary["signal"])
        print(json.dumps(summary, indent=2)) if args.json else _print_summary(summary)
        return 0
    if args.command == "validate":
        store = Store.open(args.store)
        problems = store.validate()
        partial = store.partial_problem()
        for line in problems + ([partial] if partial else []):
            print(line)
        if problems:
            return 1
        if partial:
            return EXIT_PARTIAL
        unknown = " (planned count unknown: made before stores recorded their plan)" if store.complete is None else ""
        print(f"{args.store}: ok{unknown}")
        return 0
    if args.command == "view":
        predictor = _predictor(args.model) if args.model else None
        out = record_episode(args.store, args.episode, args.out, spawn=args.spawn, predictor=predictor,
                             window=args.window, k=args.k)
        if out:  # the file's own header names the SDK that wrote it, which decides the viewers that open it
            print(f"{out}: episode {args.episode}; open it with {viewer_hint(rrd_version(out), out)}")
        else:
            version = sdk_version()
            print(f"episode {args.episode}: sent to the `rerun` viewer on PATH; rerun-sdk "
                  f"{'.'.join(map(str, version))} logged it, for {viewers(version)}")
        return 0
    if args.command == "generate":
        return _run_generate(args)
    if args.command in ("import-scans", "render-scans"):
        return _run_scans(args)
    if args.command in OPS_COMMANDS:
        return _run_ops(args)
    if args.command == "migrate":
        return _run_migrate(args)
    raise AssertionError(args.command)  # argparse rejects unknown commands


def _run_generate(args: argparse.Namespace) -> int:
    mode = "resume" if args.resume else "overwrite" if args.overwrite else "create"
    ray = _ray_options(args)  # flag errors before any plan is built
    if args.generator == "minislope":
        p = panels.plan(args.panel, scale=args.scale, seed=args.seed)
    else:
        p = mpm_plan(args.scale, seed=args.seed, scenes=args.scenes,
                     progress=not args.no_progress and args.workers == 1 and ray is None)
    if args.batch_units:
        p.batch_units = args.batch_units
    budget = getattr(args, "time_budget", None)
    if ray is not None:
        store = distributed.run(p, args.out, ray, mode=mode, progress=not args.no_progress, time_budget_s=budget)
    else:
        store = generate.run(p, args.out, mode=mode, progress=not args.no_progress, workers=args.workers,
                             time_budget_s=budget)
    if budget is not None and not store.complete:
        print(f"{args.out}: stopped inside the time budget at {store.units_done} of {store.planned_units} units; "
              "continue with --resume")
    print(f"{args.out}: {store.n_records} records, {store.n_episodes} segments, hash {store.content_hash[:16]}")
    return 0


def _ray_options(args: argparse.Namespace) -> distributed.RayOptions | None:
    """``--ray`` and its flags as RayOptions (MPM tasks ask for one GPU each), or None without ``--ray``."""
    gpus = getattr(args, "ray_gpus", None)
    if args.ray is None:
        for flag, value in (("--ray-retries", args.ray_retries), ("--ray-gpus", gpus)):
            if value is not None:
                raise distributed.RayError(f"{flag} applies to a Ray run only; add --ray [ADDRESS] or drop {flag}")
        return None
    distributed.import_ray()  # one line naming the extra, before any plan is built
    return distributed.RayOptions(
        address=None if args.ray == LOCAL_RAY else args.ray, workers=args.workers,
        num_gpus=(1.0 if gpus is None else gpus) if args.generator == "mpm" else 0.0,
        max_retries=3 if args.ray_retries is None else args.ray_retries)


def _run_scans(args: argparse.Namespace) -> int:
    if args.command == "render-scans":
        try:
            cfg = ScannerConfig(**flag_values(ScannerConfig, args))
        except ValueError as e:
            raise scans.ScanError(f"render-scans: {e}") from None
        formats = tuple(f.strip().lower() for f in args.formats.split(",") if f.strip())
        if (args.store is None) == (args.minislope_worlds is None):
            raise scans.ScanError("render-scans: give a STORE or --minislope-worlds N (one of them)")
        if args.store is None:
            manifest = render_worlds(args.out, segments=args.minislope_worlds, scoops=args.scoops, seed=args.seed,
                                     cfg=cfg, formats=formats, overwrite=args.overwrite, progress=not args.no_progress)
        else:
            manifest = scans.render_store(args.store, args.out, seed=args.seed, cfg=cfg, formats=formats,
                                          max_segments=args.max_segments, overwrite=args.overwrite,
                                          progress=not args.no_progress)
        print(f"{manifest}: {sum(1 for _ in open(manifest)) - 1} scoops; import with "
              f"`pbdata import-scans {manifest.parent} --out STORE`")
        return 0
    try:
        shares = tuple(int(x) for x in args.split_segments.split(":"))
    except ValueError:
        raise scans.ScanError(f"--split-segments: expected three integers TRAIN:DEV:HELDOUT, e.g. 32:8:20, got "
                              f"{args.split_segments!r}") from None
    try:
        cfg = ImportConfig(grid=GridConfig(**flag_values(GridConfig, args)), icp=IcpConfig(**flag_values(IcpConfig, args)),
                           split_segments=shares, **flag_values(ImportConfig, args))
    except ValueError as e:
        raise scans.ScanError(f"import-scans: {e}") from None
    mode = "resume" if args.resume else "overwrite" if args.overwrite else "create"
    store = scans.import_scans(args.scans_dir, args.out, cfg, mode=mode, progress=not args.no_progress,
                               workers=args.workers)
    print(scans.summary(store))
    return 0


def _migrate_parser(sub) -> None:
    """`migrate` (pbdata.migrate, docs/schema.md#versions-and-migration)."""
    mig = sub.add_parser(
        "migrate", help="copy a store of an older schema version, upgraded, into a new store",
        description="Upgrade STORE (a directory, .zip or fsspec URL) to this pbdata's schema version as the new "
                    "directory store --out; STORE is never modified. A store already at this version is copied "
                    "unchanged (same content hash).",
        epilog="exit status: 0 written; 2 bad input (unknown version, --out exists or is a zip/URL), nothing written.")
    mig.add_argument("store", help="path or URL of a pbdata store")
    mig.add_argument("--out", required=True, help="directory of the new store (must not exist)")


def _run_migrate(args: argparse.Namespace) -> int:
    try:
        store, versions = migrate_store(args.store, args.out)
    except PbdataError as e:  # bad input of a data-editing command: exit 2, as a bad flag
        print(f"pbdata: error: {e}", file=sys.stderr)
        return 2
    how = (f"already schema version {versions[0]}, copied unchanged" if len(versions) == 1
           else f"migrated {' -> '.join(versions)}")
    print(f"{args.out}: {how}; {store.n_records} records, hash {store.content_hash[:16]}")
    return 0


def _predictor(path: str):
    """The ``pilebelief.predictors`` entry point named "checkpoint" (pbbench), applied to ``path``."""
    from importlib.metadata import entry_points


    found = entry_points(group="pilebelief.predictors", name="checkpoint")
    if not found:
        raise ViewError("--model needs the pbbench package: pip install -e . (it declares the "
                        "pilebelief.predictors entry point)")
    try:
        return next(iter(found)).load()(path)
    except (FileNotFoundError, ValueError) as e:
        raise ViewError(f"--model: {e}") from None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _run(args)
    except PbdataError as e:
        print(f"pbdata: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("pbdata: interrupted; rerun with --resume to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
