"""`pbbench` command line: perf (throughput against limits measured in the same run).

`pbbench run TABLE` joins when the protocols exist (see the open issues).
"""

from __future__ import annotations

import argparse
import json
import sys

PERF_TARGETS = ("minislope",)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbbench", description="PileBelief benchmark harness.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    perf = sub.add_parser("perf", help="measure throughput; ratios are to ceilings measured in the same run")
    perf.add_argument("target", choices=PERF_TARGETS, help="what to measure")
    perf.add_argument("--seconds", type=float, default=3.0, help="time budget per measurement [s]")
    perf.add_argument("--json", action="store_true", help="print the measurements as JSON")
    return p


def _perf(args: argparse.Namespace) -> int:
    if args.target == "minislope":
        from pbdata.generators.minislope.perf import measure

        result = measure(seconds=args.seconds)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:<40} {v:,.4g}" if isinstance(v, float) else f"{k:<40} {v}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from pbdata.errors import PbdataError

    try:
        if args.command == "perf":
            return _perf(args)
    except PbdataError as e:
        print(f"pbbench: error: {e}", file=sys.stderr)
        return 1
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
