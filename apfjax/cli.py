"""The ``apfjax`` command line: argument parsing only; the work is library calls.

Exit status 0 on success, 2 on bad input (a one-line message naming the file and field).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from apfjax.errors import InputError
from apfjax.params import NUMERIC_FIELDS, RESTORES, VARIANTS

PLAN_COLUMNS = ("scenario", "status", "steps", "path_length", "path_ratio", "min_clearance", "stall_events", "final_distance", "turning")


def _add_param_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("planner parameters (SPEC section 1; defaults in brackets)")
    from apfjax.params import Params

    defaults = Params()
    for name in NUMERIC_FIELDS:
        flags = sorted({f"--{name}", f"--{name.replace('_', '-')}"}, key=len, reverse=True)
        group.add_argument(*flags, dest=name, type=float, default=None, metavar="X", help=f"[{getattr(defaults, name):g}]")
    group.add_argument("--K", dest="K", type=int, default=None, metavar="N", help=f"number of headings [{defaults.K}]")
    group.add_argument("--restore", choices=RESTORES, default=None, help=f"[{defaults.restore}]")
    group.add_argument("--variant", choices=VARIANTS, default=None, help=f"[{defaults.variant}]")


def _params_from_args(args: argparse.Namespace):
    from apfjax.params import Params

    given = {name: getattr(args, name) for name in (*NUMERIC_FIELDS, "K", "restore", "variant") if getattr(args, name) is not None}
    params = Params(**given)
    try:
        return params.validate(source="command line")
    except InputError as exc:
        flag = f"--{exc.field.replace('_', '-')}" if exc.field else None
        raise InputError(exc.detail, source="command line", field=flag) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="apfjax", description="Batch planner for adaptive artificial potential field sweeps.")
    parser.add_argument("--version", action="version", version=f"apfjax {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    plan = sub.add_parser("plan", help="run scenarios at one parameter point and print their metrics")
    plan.add_argument("scenarios", nargs="?", metavar="SCENARIOS.json", help="scenario file (SPEC section 4)")
    plan.add_argument("--paper", action="store_true", help="run the three cases of the paper instead of a file")
    plan.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    plan.add_argument("--max-steps", type=int, default=None, metavar="N", help="scan length (default: the largest step budget)")
    plan.add_argument("--json", action="store_true", help="print one JSON object per scenario instead of a table")
    _add_param_flags(plan)
    plan.set_defaults(run=_run_plan)
    return parser


def _run_plan(args: argparse.Namespace) -> int:
    if bool(args.paper) == bool(args.scenarios):
        raise InputError("give either SCENARIOS.json or --paper", source="command line", field="plan")
    if args.max_steps is not None and args.max_steps < 1:
        raise InputError(f"must be >= 1, got {args.max_steps}", source="command line", field="--max-steps")
    params = _params_from_args(args)

    from apfjax.generators import paper_cases
    from apfjax.planner import rollout
    from apfjax.scenarios import load_scenarios

    scenarios = paper_cases() if args.paper else load_scenarios(args.scenarios)
    result = rollout(scenarios, params, max_steps=args.max_steps, dtype="float64" if args.x64 else "float32", trajectories=False)
    rows = []
    for i, name in enumerate(scenarios.names):
        row = {"scenario": name}
        for metric, values in result.metrics().items():
            value = values[i]
            row[metric] = result.STATUS_NAMES[int(value)] if metric == "status" else value.item()
        rows.append(row)
    if args.json:
        for row in rows:
            print(json.dumps(row))
    else:
        from apfjax.report import format_table

        print(format_table(rows, PLAN_COLUMNS))
    return 0


def _version() -> str:
    from apfjax import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except InputError as exc:
        print(f"apfjax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("apfjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())


def main_entry() -> None:
    """Console-script entry point (``apfjax``)."""
    sys.exit(main())
