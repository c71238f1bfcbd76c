"""The ``apfjax`` command line: argument parsing only; the work is library calls.

Exit status 0 on success, 2 on bad input (a one-line message naming the file and field),
1 when a file cannot be written or a sweep cannot finish, 130 / 143 when interrupted
(Ctrl-C / SIGTERM).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import json
import math
import os
import sys
from pathlib import Path
from typing import Sequence

from apfjax.errors import InputError, OutputError, SweepError
from apfjax.params import COLLISION_CHECKS, NUMERIC_FIELDS, RESTORES, VARIANTS
from apfjax.plots import FORMATS as FIGURE_FORMATS

MIN_MEMORY_MB = 16  # about what a chunk of 4,096 runs (one per kernel lane) needs: 14 MB at K = 120, 10 obstacles
PLAN_COLUMNS = ("scenario", "status", "steps", "time", "path_length", "path_ratio", "feasible", "shortest_length", "optimality", "min_clearance",
                "stall_events", "final_distance", "turning", "max_cut", "cut_steps")


# The library names parameters (``force=True``, ``chunk_runs=16``); the command line says
# the flags that set them.
_FLAG_WORDS = (
    (r"\bforce=True\b", "--force"), (r"\bresume=True\b", "--resume"), (r"\bchunk_runs=(\d+)", r"--chunk-size \1"),
    (r"leave chunk_runs and memory_mb out", "leave --chunk-size and --memory-mb out"),
    (r"dtype='float64'", "--x64"), (r"dtype='float32'", "without --x64"), (r"limits=Limits\.lifted\(\)", "--allow-large"),
    (r"sweep_recorder\(N\)", "--trajectories N"), (r"another out folder", "another --out"), (r"^force:", "--force:"),
    (r"\breport=False\b", "--no-report"),
)
_FLAG_FIELDS = {"out": "--out", "resume": "--resume", "force": "--force", "chunk_runs": "--chunk-size", "record": "--trajectories",
                "figure_format": "--figure-format", "dpi": "--dpi"}


def _in_flags(text: str) -> str:
    import re

    for pattern, flag in _FLAG_WORDS:
        text = re.sub(pattern, flag, text)
    return text


def _flag(name: str) -> str:
    """``w2_floor_ratio`` -> ``--w2-floor-ratio``."""
    return f"--{name.replace('_', '-')}"


@contextlib.contextmanager
def _as_flags():
    """An InputError about a parameter or generator argument, attributed to its flag."""
    try:
        yield
    except InputError as exc:
        raise InputError(exc.detail, source="command line", field=_flag(exc.field) if exc.field else None) from None


def _add_flag(parser, name: str, **kwargs) -> None:
    """``--w2-floor-ratio`` shown in the help; ``--w2_floor_ratio`` accepted too, unlisted,
    so the help is the same on every run."""
    parser.add_argument(_flag(name), **kwargs)
    if "_" in name:
        parser.add_argument(f"--{name}", **{**kwargs, "help": argparse.SUPPRESS})


def _add_param_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("planner parameters (see docs/method.md; defaults in brackets)")
    from apfjax.params import Params

    defaults = Params()
    for name in NUMERIC_FIELDS:
        _add_flag(group, name, dest=name, type=float, default=None, metavar="X", help=f"[{getattr(defaults, name):g}]")
    group.add_argument("--K", dest="K", type=int, default=None, metavar="N", help=f"number of headings [{defaults.K}]")
    group.add_argument("--restore", choices=RESTORES, default=None, help=f"[{defaults.restore}]")
    group.add_argument("--variant", choices=VARIANTS, default=None, help=f"[{defaults.variant}]")
    _add_flag(group, "collision_check", dest="collision_check", choices=COLLISION_CHECKS, default=None, help=f"[{defaults.collision_check}]")


def _add_cache_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="compile every program in this process instead of loading it from the persistent compile "
                             "cache (also: APFJAX_COMPILE_CACHE=off; see the documentation)")


def _compile_cache(args: argparse.Namespace) -> None:
    """The persistent compile cache, on unless ``--no-compile-cache`` or APFJAX_COMPILE_CACHE=off."""
    if getattr(args, "no_compile_cache", False):
        return
    import warnings

    from apfjax import compile_cache

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compile_cache.enable_compilation_cache()
    for w in caught:
        print(str(w.message), file=sys.stderr)


def _params_from_args(args: argparse.Namespace):
    from apfjax.params import STATIC_FIELDS, Params

    given = {name: getattr(args, name) for name in (*NUMERIC_FIELDS, *STATIC_FIELDS) if getattr(args, name) is not None}
    with _as_flags():
        return Params(**given).validate(source="command line")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="apfjax", description="Batch planner for adaptive artificial potential field sweeps.")
    parser.add_argument("--version", action="version", version=f"apfjax {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    plan = sub.add_parser("plan", help="run scenarios at one parameter point and print their metrics")
    plan.add_argument("scenarios", nargs="?", metavar="SCENARIOS.json", help="scenario file (JSON; format in docs/method.md)")
    plan.add_argument("--paper", action="store_true", help="run the three cases of the paper instead of a file")
    plan.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    plan.add_argument("--max-steps", type=int, default=None, metavar="N", help="scan length (default: the largest step budget)")
    plan.add_argument("--json", action="store_true", help="print one JSON object per scenario instead of a table")
    plan.add_argument("--out", metavar="DIR", default=None, help="folder for trajectories.rrd (default: runs/plan)")
    plan.add_argument("--trajectories", choices=("all", "none"), default="all",
                      help="record every run to DIR/trajectories.rrd (all, the default) or nothing (none)")
    plan.add_argument("--force", action="store_true", help="overwrite DIR/trajectories.rrd from an earlier plan")
    plan.add_argument("--quiet", action="store_true", help="no messages on standard error while it works")
    plan.add_argument("--allow-large", action="store_true", help="lift the size limits (runs, steps, memory; see Limits in the documentation)")
    _add_cache_flag(plan)
    _add_param_flags(plan)
    plan.set_defaults(run=_run_plan)

    sweep = sub.add_parser("sweep", help="run a sweep file: results table, summary, heatmaps, recording")
    sweep.add_argument("sweep", nargs="?", metavar="SWEEP.toml", help="sweep file (default: the bundled paper sweep)")
    sweep.add_argument("--out", metavar="DIR", help="output folder (default: runs/NAME)")
    sweep.add_argument("--resume", action="store_true", help="continue an interrupted sweep in DIR")
    sweep.add_argument("--force", action="store_true", help="overwrite a previous sweep in DIR")
    sweep.add_argument("--x64", action="store_true", help="compute in float64 whatever the file says")
    sweep.add_argument("--chunk-size", type=int, default=None, metavar="N", help="runs per chunk (default: from --memory-mb)")
    sweep.add_argument("--memory-mb", type=float, default=None, metavar="MB", help="working memory per chunk [512]")
    sweep.add_argument("--trajectories", default="20", metavar="N|all|none",
                       help="runs per grid point logged to trajectories.rrd, failures first [20]")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar and no final summary")
    sweep.add_argument("--figure-format", choices=FIGURE_FORMATS, default="png",
                       help="format of the heatmaps [png]; the recording shows PNG heatmaps only")
    sweep.add_argument("--dpi", type=int, default=200, metavar="N", help="resolution of PNG heatmaps [200]")
    sweep.add_argument("--allow-large", action="store_true",
                       help="lift the size limits (grid points, runs, steps, memory, chunks; see Limits in the "
                            "documentation)")
    sweep.add_argument("--executor", choices=("local", "ray"), default="local", help="where chunks run [local]")
    sweep.add_argument("--address", default=None, metavar="ADDRESS",
                       help="with --executor ray: the cluster, as ray.init takes it (auto, ray://host:port); "
                            "default: start a local Ray instance")
    sweep.add_argument("--dry-run", action="store_true",
                       help="check the sweep and print what it would run (runs, chunks, programs, memory, an estimated "
                            "time); write nothing")
    sweep.add_argument("--no-calibrate", action="store_true",
                       help="with --dry-run: estimate from typical costs, without compiling or timing anything")
    sweep.add_argument("--no-report", action="store_true", help="do not write DIR/report.html (apfjax report DIR writes it later)")
    _add_cache_flag(sweep)
    sweep.set_defaults(run=_run_sweep)

    report = sub.add_parser("report", help="write a finished run folder's report.html again (one self-contained page)")
    report.add_argument("folder", metavar="DIR", help="a finished apfjax sweep folder")
    report.set_defaults(run=_run_report)

    export = sub.add_parser("export", help="write a finished run folder's runs in another tool's format (an OMPL benchmark "
                                           "database, for Planner Arena)")
    export.add_argument("folder", metavar="DIR", help="a finished apfjax sweep folder")
    export.add_argument("--ompl", required=True, metavar="FILE.db",
                        help="write an OMPL benchmark database (SQLite) that Planner Arena opens")
    export.add_argument("--force", action="store_true", help="replace FILE.db if it exists")
    export.set_defaults(run=_run_export)

    view = sub.add_parser("view", help="open a run folder's trajectories.rrd in the Rerun viewer (needs a display)")
    view.add_argument("folder", metavar="DIR", help="a run folder (or an .rrd file)")
    view.set_defaults(run=_run_view)

    compare = sub.add_parser("compare", help="paired comparison of outcomes or a metric: two settings of one sweep, or two sweeps")
    compare.add_argument("dirs", nargs="+", metavar="DIR",
                         help="a finished sweep folder (with --axis), or two (DIR_A DIR_B) over the same scenarios")
    compare.add_argument("--axis", default=None, metavar="AXIS", help="the swept parameter whose two values are A and B")
    compare.add_argument("--values", nargs=2, default=None, metavar=("A", "B"),
                         help="the two values of AXIS to compare (needed when it has more than two)")
    compare.add_argument("--out", default=None, metavar="OUT",
                         help="folder for compare.csv and the difference heatmaps (default with --axis: DIR/compare/AXIS, "
                              "with _best_METRIC and _MEASURE added when asked; needed with two folders)")
    compare.add_argument("--outcome", default=None, metavar="OUTCOME",
                         help="compare one outcome: reached, collided or timeout (default: all three side by side)")
    compare.add_argument("--metric", default=None, metavar="NAME",
                         help="compare a per-run metric of results.parquet instead (steps, time, path_length, optimality, "
                              "min_clearance, ...): medians, the median paired difference, Wilcoxon's test")
    compare.add_argument("--best", default=None, metavar="METRIC",
                         help="compare each side's best setting by METRIC (an outcome or a metric), chosen on one half of "
                              "the scenes and compared on the other")
    compare.add_argument("--split-seed", default="0", metavar="N", help="the seed of --best's split of the scenes (default 0)")
    compare.set_defaults(run=_run_compare)

    sens = sub.add_parser("sensitivity", help="Sobol' or Morris sensitivity indices of a finished design sweep's metric "
                                              "(sensitivity.csv, sensitivity.png)")
    sens.add_argument("folder", metavar="DIR", help="a finished apfjax sweep folder whose sweep has a sobol or morris [design]")
    sens.add_argument("--metric", default="success_rate", metavar="M",
                      help="success_rate (default), collision_rate, timeout_rate, or the per-run mean of a results.parquet "
                           "column (steps, path_ratio, min_clearance, ...)")
    sens.add_argument("--source", default=None, metavar="LABEL", help="one scenario source's scenes (default: all)")
    sens.add_argument("--by", default=None, metavar="AXIS[,AXIS]",
                      help="the categorical axes analysed apart (default: all of them; the others are averaged over at each "
                           "point); the variant is always apart")
    sens.set_defaults(run=_run_sensitivity)

    scen = sub.add_parser("scenarios", help="write generated scenarios to a scenario file")
    gens = scen.add_subparsers(dest="generator", metavar="GENERATOR")
    gens.required = True
    from apfjax.generators import GENERATORS

    for name, gen in GENERATORS.items():
        g = gens.add_parser(name, help=gen.help)
        g.add_argument("--out", required=True, metavar="FILE.json", help="scenario file to write")
        for arg_name, arg in gen.args.items():
            if arg.kind == "bool":
                _add_flag(g, arg_name, dest=f"gen_{arg_name}", action="store_true", default=None, help=arg.help)
                continue
            kind = {"int": int, "count": int, "float": float, "range": float, "irange": int, "box": float}[arg.kind]
            nargs = "+" if arg.many else {"range": "+", "irange": "+", "box": 4}.get(arg.kind)
            _add_flag(g, arg_name, dest=f"gen_{arg_name}", type=kind, nargs=nargs, default=None, metavar="X",
                           help=f"{arg.help} [{arg.default}]")
        g.set_defaults(run=_run_scenarios)
    return parser


def _run_scenarios(args: argparse.Namespace) -> int:
    from apfjax.generators import GENERATORS, generate
    from apfjax.scenarios import save_scenarios

    given = {}
    for name, arg in GENERATORS[args.generator].args.items():
        value = getattr(args, f"gen_{name}")
        if value is None:
            continue
        if arg.kind in ("range", "irange"):
            if len(value) > 2:
                raise InputError("takes one value or two (lo hi)", source="command line", field=_flag(name))
            value = value * 2 if len(value) == 1 else value
        given[name] = value
    with _as_flags():
        scenarios = generate(args.generator, given, source="command line")
    out = Path(args.out)
    if out.is_dir():
        raise InputError("is a folder; give the scenario file's name", source=str(out), field="--out")
    if not out.parent.is_dir():
        raise InputError("folder does not exist", source=str(out.parent), field="--out")
    save_scenarios(scenarios, out)
    print(f"wrote {len(scenarios)} {args.generator} scenarios to {out}")
    return 0


def _parse_trajectories(text: str):
    if text in ("all", "none"):
        return text
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise InputError(f"must be a count, 'all' or 'none', got {text!r}", source="command line", field="--trajectories")
    return n


def _resume_hint(args: argparse.Namespace, out: Path) -> str:
    """The command that continues this sweep, repeating every option the resume needs."""
    parts = ([args.sweep] if args.sweep else []) + ["--out", str(out), "--resume"]
    if args.x64:
        parts.append("--x64")
    if args.chunk_size is not None:
        parts += ["--chunk-size", str(args.chunk_size)]
    if args.memory_mb is not None:
        parts += ["--memory-mb", f"{args.memory_mb:g}"]
    if args.executor != "local":
        parts += ["--executor", args.executor] + (["--address", args.address] if args.address else [])
    if args.trajectories != "20":
        parts += ["--trajectories", args.trajectories]
    if args.allow_large:
        parts.append("--allow-large")
    import shlex

    return "apfjax sweep " + " ".join(shlex.quote(p) for p in parts)


def _run_sweep(args: argparse.Namespace) -> int:
    from apfjax import interrupts
    from apfjax.limits import DEFAULT, Limits
    from apfjax.sweep.bundled import bundled_sweep
    from apfjax.sweep.options import SweepOptions
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    trajectories = _parse_trajectories(args.trajectories)
    if args.memory_mb is not None and not args.memory_mb >= MIN_MEMORY_MB:
        raise InputError(f"must be >= {MIN_MEMORY_MB:g} MB (less makes chunks smaller than the kernel's lanes, which "
                         f"then idle; --chunk-size sets small chunks explicitly), got {args.memory_mb:g}",
                         source="command line", field="--memory-mb")
    if args.resume and args.force:
        raise InputError("--resume and --force exclude each other", source="command line", field="--resume")
    if args.address is not None and args.executor != "ray":
        raise InputError("--address needs --executor ray", source="command line", field="--address")
    path = Path(args.sweep) if args.sweep else bundled_sweep("paper")
    spec = load_sweep(path)
    out = Path(args.out) if args.out else Path("runs") / spec.name
    hint = f"apfjax: interrupted; finished chunks are kept. Continue with: {_resume_hint(args, out)}"
    interrupts.set_message(("" if args.quiet else "\n") + hint)  # after the progress bar's line
    record = None
    if trajectories != "none":
        from apfjax import recording

        record = recording.sweep_recorder(trajectories, log=_warn)
    options = SweepOptions(resume=args.resume, force=args.force, dtype="float64" if args.x64 else None,
                           chunk_runs=args.chunk_size, progress=not args.quiet, log=_warn, recorder=record,
                           limits=Limits.lifted() if args.allow_large else DEFAULT, figure_format=args.figure_format,
                           dpi=args.dpi, report=not args.no_report)
    if args.memory_mb is not None:
        options = dataclasses.replace(options, memory_mb=args.memory_mb)
    if args.no_calibrate and not args.dry_run:
        raise InputError("goes with --dry-run only", source="command line", field="--no-calibrate")
    if args.dry_run:
        from apfjax.sweep.dry_run import dry_run, format_dry_run

        interrupts.set_message("apfjax: interrupted (a dry run: nothing was written)")
        print(_in_flags(format_dry_run(dry_run(spec, out, options, calibrate=not args.no_calibrate))))
        return 0
    try:
        if args.executor == "ray":
            from apfjax.sweep.executors import RayExecutor

            options = dataclasses.replace(options, executor=RayExecutor(args.address))
        outcome = run_sweep(spec, out, options)
    except KeyboardInterrupt:
        print(hint, file=sys.stderr)
        return 130
    except (SweepError, OutputError) as exc:
        print(f"apfjax: error: {exc}", file=sys.stderr)
        if isinstance(exc, OutputError) and (out / "manifest.json").exists():
            print(f"apfjax: finished chunks are kept. Continue with: {_resume_hint(args, out)}", file=sys.stderr)
        return 1
    if not args.quiet:
        _print_sweep_summary(outcome, spec)
    return 0


def _print_sweep_summary(outcome, spec) -> None:
    from apfjax.sweep.outputs import by_source, pooled
    from apfjax.tables import format_table

    rows = sorted(pooled(outcome.summary), key=lambda r: (-r["success_rate"], -r["success_ci_low"], r["grid_index"]))
    swept = [a.name for a in spec.grid]
    shown = []
    for r in rows[:5]:
        row = {"grid": r["grid_index"], **{n: ("-" if r[n] is None else r[n]) for n in swept}}
        row["success"] = f"{r['success_rate']:.3f} [{r['success_ci_low']:.3f}, {r['success_ci_high']:.3f}]"
        row["runs"] = r["runs"]
        shown.append(row)
    m = outcome.manifest
    t = m.timings
    size = f"{m.runs} runs ({m.scenarios} scenarios x {m.grid_points} grid points)"
    if not outcome.computed:
        print(f"{spec.name}: {size}, complete; nothing computed in this session")
    else:
        session = m.sessions[-1]
        timing = f"{t['total_s']:.1f} s (compile {t['compile_s']:.1f} s, kernel {t['kernel_s']:.1f} s)"
        if session.resumed:
            print(f"{spec.name}: {size}; this session computed {session.chunks_computed} of {m.chunks.total} chunks "
                  f"({t['runs_computed']} runs) and wrote the outputs in {timing}")
        else:
            print(f"{spec.name}: {size} in {timing}")
    print("best grid points by success rate (95% Wilson interval; - : not read by the variant):")
    print(format_table(shown, ["grid", *swept, "success", "runs"]))
    print("by scenario source, over the whole grid:")
    print(format_table(by_source(outcome.summary), ["source", "runs", "success", "collided", "timeout", "feasible"]))
    print(f"results:   {outcome.results}")
    print(f"summary:   {outcome.summary_csv}")
    kind = outcome.heatmaps[0].suffix[1:].upper() if outcome.heatmaps else "PNG"
    print(f"heatmaps:  {outcome.out / 'heatmaps'} ({len(outcome.heatmaps)} {kind})")
    if outcome.recording is not None:
        print(f"recording: {outcome.recording}")
    if outcome.report is not None:
        print(f"report:    {outcome.report} (open it in a browser)")
    nodes = (m.execution or {}).get("nodes")
    if nodes:
        for node, info in nodes.items():
            print(f"ray node {node}: {info['runs']} runs, {info['runs_per_s']} runs/s")
    print(f"manifest:  {outcome.out / 'manifest.json'}")


def _warn(message: str) -> None:
    print(f"apfjax: {_in_flags(message)}", file=sys.stderr)


def _run_plan(args: argparse.Namespace) -> int:
    if bool(args.paper) == bool(args.scenarios):
        raise InputError("give either SCENARIOS.json or --paper", source="command line", field="plan")
    if args.max_steps is not None and args.max_steps < 1:
        raise InputError(f"must be >= 1, got {args.max_steps}", source="command line", field="--max-steps")
    params = _params_from_args(args)

    from apfjax.generators import paper_cases
    from apfjax.scenarios import load_scenarios

    scenarios = paper_cases() if args.paper else load_scenarios(args.scenarios)
    record = args.trajectories != "none"
    out = Path(args.out) if args.out else Path("runs") / "plan"
    if record and out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", source=str(out), field="--out")
    if record:
        from apfjax.run_folder import owning_run_folder

        owner = owning_run_folder(out / "trajectories.rrd")
        if owner is not None:  # a sweep's folder: only the sweep writes there, under its lock
            raise InputError(f"is inside the apfjax sweep folder {owner[0].path}, whose files only apfjax sweep writes; choose "
                             "another --out", source=str(out), field="--out")
    if record and os.path.lexists(out / "trajectories.rrd") and not args.force:
        raise InputError("already holds a trajectories.rrd; use --force to overwrite it or choose another --out",
                         source=str(out), field="--out")
    dtype = "float64" if args.x64 else "float32"
    max_steps = _size_plan(args, scenarios, params, dtype, record)
    if record:
        from apfjax.files import make_folder

        make_folder(out)  # before the work: a folder that cannot be made fails now
    from apfjax.limits import DEFAULT, Limits
    from apfjax.rollouts import rollout  # JAX from here on, once the input is known good
    from apfjax.text import plural

    say = (lambda _: None) if args.quiet else _warn  # what each phase does, before it starts
    say(f"compiling and stepping {plural(len(scenarios), 'scenario')} (up to {plural(max_steps, 'step')}, {dtype})")
    result = rollout(scenarios, params, max_steps=max_steps, dtype=dtype, trajectories=record,
                     limits=Limits.lifted() if args.allow_large else DEFAULT)  # it sizes the work again, with these limits

    import numpy as np

    from apfjax.sweep.outputs import below_reference, reference_columns
    from apfjax.tangent_graph import shortest_paths

    say(f"shortest paths for {plural(len(scenarios), 'scene')}")
    reference = shortest_paths(scenarios)
    metrics = result.metrics()
    status = np.array(result.status_names).ravel()
    extra = {k: v.to_numpy(zero_copy_only=False) for k, v in reference_columns(
        np.arange(len(scenarios)), status, np.asarray(metrics["path_length"], np.float64), reference).items()}
    rows = []
    for i, name in enumerate(scenarios.names):
        row = {"scenario": name}
        for metric, values in metrics.items():
            value = values[i]
            row[metric] = result.STATUS_NAMES[int(value)] if metric == "status" else value.item()
        row.update({k: v[i].item() for k, v in extra.items()})
        rows.append(row)
    below = below_reference(status == "reached", np.asarray(metrics["path_length"], np.float64),
                            np.asarray(metrics["final_distance"], np.float64), reference.length, dtype)
    if args.json:
        for row in rows:  # strict JSON: an infinite shortest length or a NaN optimality is null
            print(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}))
    else:
        from apfjax.tables import format_table

        print(format_table(rows, PLAN_COLUMNS))
        print(_plan_total(result) + f"; {int(reference.feasible.sum())}/{len(scenarios)} feasible")
    if below.any():
        _warn(f"{int(below.sum())} reached runs ({', '.join(np.asarray(scenarios.names)[below][:5])}) are shorter than the "
              "shortest free path: their steps cut across an obstacle between step positions (the planner tests "
              "collisions at step positions only)")
    if record:
        from apfjax import recording

        if recording.rerun_disabled():
            _warn(recording.RERUN_OFF_MESSAGE)
        else:
            say(f"writing the recording of {plural(len(scenarios), 'run')}")
            path = recording.write_plan_recording(out / "trajectories.rrd", scenarios, params, result, reference)
            if not args.json:
                print(f"recording: {path}")
    return 0


def _plan_total(result) -> str:
    """``17/20 reached, 3 timeout``: the outcomes of a plan in one line."""
    names = result.status_names.ravel()
    counts = {name: int((names == name).sum()) for name in ("reached", "collided", "timeout")}
    rest = [f"{counts[n]} {n}" for n in ("collided", "timeout") if counts[n]]
    return ", ".join([f"{counts['reached']}/{len(names)} reached", *rest])


def _size_plan(args: argparse.Namespace, scenarios, params, dtype: str, record: bool) -> int:
    """The plan's scan length, after refusing what is too large or what ``dtype`` cannot
    compute faithfully (before any work)."""
    from apfjax import limits
    from apfjax.limits import largest_budget

    bounds = limits.Limits.lifted() if args.allow_large else limits.DEFAULT
    source = args.scenarios or "--paper"
    limits.check_scenarios(len(scenarios), scenarios.capacity, bounds, source)
    limits.check_headings([params.K], bounds, "command line", "--K")
    with _as_flags():
        limits.check_parameters({f: getattr(params, f) for f in NUMERIC_FIELDS}, dtype, "command line")
    limits.check_scene_numerics(scenarios, float(params.lam), dtype, source)
    if args.max_steps is not None:
        max_steps = args.max_steps
        limits.check_max_steps(max_steps, "command line", "--max-steps")
    else:
        max_steps = largest_budget(scenarios, params)
        limits.check_max_steps(max_steps, source, "step budget",
                               " (min(ceil(budget_ratio * |goal - start| / lam), floor(time_limit / dt)), the default "
                               "--max-steps); raise --lam, lower --budget-ratio or --time-limit, or give --max-steps")
    limits.check_work(len(scenarios), max_steps, bounds, source, what="the plan")
    if record:
        limits.check_trajectories(len(scenarios), max_steps, bounds, source, "--trajectories",
                                  "use --trajectories none (metrics only) or fewer scenarios")
    return max_steps


def _run_view(args: argparse.Namespace) -> int:
    import subprocess

    path = Path(args.folder)
    rrd = path / "trajectories.rrd" if path.is_dir() else path
    if not path.exists():
        raise InputError("does not exist", source=str(path), field="view")
    if not rrd.is_file():
        raise InputError("holds no trajectories.rrd", source=str(path), field="view")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError(f"the Rerun viewer needs a display, and none is set (DISPLAY, WAYLAND_DISPLAY); open the file "
                         f"on a machine with one (rerun {rrd}) or in a browser (rerun --web-viewer {rrd})",
                         source=str(rrd), field="view")
    return subprocess.call([sys.executable, "-m", "rerun", str(rrd)])


def _run_report(args: argparse.Namespace) -> int:
    from apfjax.report.build import write_report

    path, info = write_report(Path(args.folder))
    print(f"wrote {path} ({info['bytes'] / 1e6:.1f} MB, in {info['seconds']:.1f} s); open it in a browser (it needs no network)")
    return 0


def _run_export(args: argparse.Namespace) -> int:
    from apfjax.errors import one_line
    from apfjax.ompl import export_ompl

    info = export_ompl(Path(args.folder), Path(args.ompl), force=args.force)
    n = info["experiments"]
    print(one_line(f"wrote {args.ompl} ({info['bytes'] / 1e6:.1f} MB): {n} experiment{'s' if n != 1 else ''} (one per "
                   f"scenario source), {info['planners']} planner configurations (one per grid point), {info['runs']:,} runs; "
                   "open it in Planner Arena"))
    return 0


def _run_sensitivity(args: argparse.Namespace) -> int:
    from apfjax.sensitivity.command import compute, format_table, write

    by = None if args.by is None else [a.strip() for a in args.by.split(",") if a.strip()]
    result = compute(Path(args.folder), metric=args.metric, source=args.source, by=by)
    print(format_table(result))
    paths = write(result)
    print("\n" + "\n".join(f"wrote {p}" for p in paths))
    from apfjax.report.build import REPORT, write_report
    from apfjax.run_folder import RunFolder

    if REPORT in RunFolder(result.folder).finished().files:  # the sweep's page shows them too
        path, _ = write_report(result.folder)
        print(f"wrote {path} (with the indices)")
    return 0


def _integer(text: str, flag: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(f"must be an integer, got {text!r}", source="command line", field=flag) from None


def _run_compare(args: argparse.Namespace) -> int:
    from apfjax.compare.command import run_compare
    from apfjax.compare.text import format_report

    comparison, written = run_compare(args.dirs, axis=args.axis, values=args.values, out=args.out, outcome=args.outcome,
                                      metric=args.metric, best=args.best, split_seed=_integer(args.split_seed, "--split-seed"))
    print(format_report(comparison, written))
    return 0


def _version() -> str:
    from apfjax import __version__

    return __version__


def use_all_cores() -> None:
    """One JAX CPU device per core (:func:`apfjax.devices.use_all_cores`), set here in the
    entry point before JAX starts; never at import."""
    from apfjax.devices import use_all_cores as give_jax_every_core

    give_jax_every_core()


def main(argv: Sequence[str] | None = None, *, handle_signals: bool = False) -> int:
    """Run the command line. ``handle_signals``: end the process at once and cleanly on
    Ctrl-C or SIGTERM (:mod:`apfjax.interrupts`; the console script sets it)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    local = not (args.command == "sweep" and args.executor == "ray") and args.command != "view"
    if handle_signals and local:
        from apfjax import interrupts

        interrupts.install()
    if args.command == "sweep" and args.executor == "local":
        use_all_cores()
    if args.command in ("sweep", "plan"):
        _compile_cache(args)
    try:
        return args.run(args)
    except InputError as exc:
        exc = InputError(_in_flags(exc.detail), source=exc.source, field=_FLAG_FIELDS.get(exc.field, exc.field))
        print(f"apfjax: error: {exc}", file=sys.stderr)
        return 2
    except (OutputError, SweepError) as exc:
        print(f"apfjax: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        raise  # standard output's reader went away: main_entry ends quietly
    except OSError as exc:  # a path the system refuses before apfjax could name it (too long, a loop)
        from apfjax.errors import one_line, short

        name = short(str(exc.filename), 120) if exc.filename is not None else "a path"
        print(f"apfjax: error: {one_line(f'{name}: {exc.strerror or exc}')}", file=sys.stderr)
        bad_path = exc.errno in (errno.ENAMETOOLONG, errno.ENOENT, errno.ENOTDIR, errno.ELOOP, errno.EISDIR)
        return 2 if bad_path else 1
    except KeyboardInterrupt:
        print("apfjax: interrupted", file=sys.stderr)
        return 130


def main_entry() -> None:
    """Console-script entry point (``apfjax``)."""
    try:
        code = main(handle_signals=True)
        sys.stdout.flush()
    except BrokenPipeError:  # the reader went away (``apfjax compare ... | head``): nothing more to say, as other tools
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so that the exit's own flush stays quiet
        code = 0
    sys.exit(code)
