"""``apfjax sweep --dry-run``: what a sweep would run, and about how long it would take,
without writing anything into its folder.

:func:`dry_run` checks the sweep as :func:`apfjax.sweep.runner.run_sweep` does (the same errors,
before the same work), and the folder as the run would meet it: a folder the run could
not create, lock, clear (``--force``) or write into is the run's own
:class:`~apfjax.errors.OutputError` (exit status 1), found with ``os.access`` without
writing anything (so, as the run, root writes where permissions alone say no, and nobody
writes on a read-only file system). Then it compiles each program the sweep needs (or
loads it from the persistent compile cache, telling which) and times a short calibration
call of each on the first runs of its first chunk, from which it estimates the kernel time.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import time
from pathlib import Path

import numpy as np

from apfjax.errors import OutputError
from apfjax.limits import step_budgets
from apfjax.manifest import Manifest
from apfjax.params import Params
from apfjax.report.build import REPORT
from apfjax.run_folder import FOLDERS, LOCK, MANIFEST, RunFolder
from apfjax.sweep import binning
from apfjax.sweep import chunks as chunking
from apfjax.sweep.opening import stale_outputs, verified_done
from apfjax.sweep.options import SweepOptions
from apfjax.sweep.sizing import prepare_sweep, resolve_options
from apfjax.sweep.spec import SweepSpec
from apfjax.text import plural

CALIBRATION_RUNS = 64  # runs of each program's first chunk timed to estimate its speed
HEATMAP_S = 0.1  # about what one heatmap costs one core here (drawn by HeatmapWorkers)
RECORDED_RUN_S = 2e-4  # about what logging one run's trajectory to the recording costs
REPORT_S = 0.2  # about what report.html costs whatever the sweep (the bundled sweeps: 0.13 to 0.38 s)
REPORT_RUN_S = 2e-6  # and per run (its tables stream results.parquet)
REFILL_IDLE_STEPS = 3.5  # steps a queue lane idles, on average, between a run's end and its refill (every 8 steps)
# Without compiling (calibrate=False): typical costs of a 2-core CPU (an AMD EPYC, float32),
# scaled by the cores. A scenario-step costs about STEP_S + SLOT_S per obstacle slot it
# evaluates (every slot, or about CULLED_SLOTS when culled); a program compiles in about
# COMPILE_S (CULLED_COMPILE_S culled), or loads from the compile cache in LOAD_S.
STEP_S = 5e-8
SLOT_S = 2.7e-8
CULLED_SLOTS = 12
COMPILE_S = 3.0
CULLED_COMPILE_S = 10.0
LOAD_S = 0.1
# The shortest-path reference costs one core about REFERENCE_S * M**1.5 per scenario of M
# obstacles (AMD EPYC: 0.6 ms at 10, 10 ms at 60, 85 ms for a BARN world); calibrated, the
# dry run times it on the scenarios with the most obstacles, REFERENCE_SAMPLE of this work.
REFERENCE_S = 2.2e-5
REFERENCE_SAMPLE = 2e4


@dataclasses.dataclass
class Program:
    kind: str  # "block" or "queue"
    variant: str
    K: int
    collision_check: str
    chunks: int
    runs: int
    cached: bool | None  # None: the compile cache is off
    compile_s: float  # measured, or (not compiled) the typical cost
    calibration_runs: int
    calibration_s: float
    estimate_s: float  # the kernel time of its chunks
    compiled: bool = True  # False: the dry run neither compiled nor timed it (calibrate=False)


@dataclasses.dataclass
class DryRun:
    spec: SweepSpec
    out: Path
    folder: str  # what the run would do with the folder
    runs: int
    scenarios: int
    sources: dict  # label -> scenarios
    chunks: int
    chunk_shape: tuple
    pending: int
    programs: list[Program]
    memory_mb: float
    recording_mb: float
    logged_runs: int
    heatmaps: int
    estimate: dict  # phase -> seconds


def dry_run(spec: SweepSpec, out: str | Path, options: SweepOptions | None = None, *, calibrate: bool = True,
            **changes) -> DryRun:
    """The sweep :func:`apfjax.sweep.runner.run_sweep` would run with these options,
    checked the same way (InputError for what it would refuse); nothing is written to
    ``out``. ``calibrate``: compile each program and time a short call of it (False:
    neither; the estimate then comes from typical costs and the runs' step budgets, an
    upper bound on their steps)."""
    ready = prepare_sweep(spec, out, options, **changes)
    o = resolve_options(options, changes)
    resume, force, report = o.resume, o.force, o.report
    folder = ready.folder
    out = folder.path
    spec, scenarios, layout = ready.spec, ready.scenarios, ready.layout
    done = verified_done(folder, ready.previous, layout, lambda _: None, spec.max_steps) if resume else {}
    nothing_to_do = report_only = False
    if ready.previous is None:
        what = "a new sweep folder" if not out.exists() else "an empty folder"
    elif force:
        what = "replaces the sweep there (--force removes only its files)"
    elif ready.previous.complete and len(done) == len(layout) and not stale_outputs(folder, ready.previous):
        nothing_to_do = True
        report_only = report and not folder.intact(ready.previous, REPORT)  # missing or changed: written again
        what = ("the sweep there is complete and every file checks out: the run would only write report.html again"
                  if report_only else "the sweep there is complete and every file checks out: the run would do nothing")
    else:
        what = f"resumes the sweep there: {len(done)} of {len(layout)} chunks already done"
    check_writable(folder, ready.previous, force=force, writes=not nothing_to_do or report_only, folders=not nothing_to_do)
    pending = [c for c in layout.chunks if c.index not in done]
    if nothing_to_do:
        return DryRun(spec, out, what, spec.grid_size * len(scenarios), len(scenarios), _sources(ready.sources), len(layout),
                      layout.chunks[0].shape, 0, [], 0.0, 0.0, 0, 0, {})

    import jax  # only now: the checks above answer without it

    from apfjax import compile_cache
    from apfjax.sweep.programs import Kernel, trajectory_bytes

    kernel = Kernel()
    by_program: dict = {}
    for chunk in pending:
        inputs = chunking.chunk_inputs(spec, chunk, scenarios)
        key = kernel.program_key(inputs)
        by_program.setdefault(key, []).append((chunk, inputs))
    programs = []
    if calibrate and by_program and o.progress:
        o.log(f"compiling {plural(len(by_program), 'program')} to time {'it' if len(by_program) == 1 else 'them'} "
              "(or loading from the compile cache); --no-calibrate estimates without compiling")
    for key, members in by_program.items():
        chunk0, inputs0 = members[0]
        kind = key[-2]
        if not calibrate:
            programs.append(_uncompiled(kernel, key, members))
            continue
        before = compile_cache.counts()
        t = time.perf_counter()
        program = kernel.compile(inputs0)
        compile_s = time.perf_counter() - t
        after = compile_cache.counts()
        cached = None if compile_cache.enabled_dir() is None else (after["hits"] > before["hits"] and after["writes"] == before["writes"])
        n = min(CALIBRATION_RUNS, chunk0.runs)
        with jax.enable_x64(inputs0.dtype == "float64"):
            args = kernel.arguments(inputs0, n, kind)
            t = time.perf_counter()
            result = jax.block_until_ready(program(*args))
            calibration_s = time.perf_counter() - t
            metrics = result[0] if kind == "block" else result
            steps = np.asarray(metrics.steps).reshape(-1)[:n]
        loop_steps = max(1, int(steps.max()))
        per_loop_step = calibration_s / loop_steps  # every lane of the program steps, live or idle
        estimate_s = 0.0
        for chunk, _ in members:
            if kind == "block":  # the chunk ends with its longest run: about the sample's longest
                estimate_s += per_loop_step * loop_steps
            else:  # the lanes work through the runs' steps together
                lane_steps = chunk.runs * (float(steps.mean()) + REFILL_IDLE_STEPS)
                estimate_s += per_loop_step * lane_steps / min(kernel.lanes, chunk.shape[0] * chunk.shape[1])
        programs.append(Program(kind, key[1], key[0], key[2], len(members), sum(c.runs for c, _ in members), cached, compile_s, n,
                                calibration_s, estimate_s))
    shape_runs = layout.chunks[0].shape[0] * layout.chunks[0].shape[1]
    memory = chunking.bytes_per_run(max(spec.values("K")), scenarios.capacity) * shape_runs
    if any(p.kind == "block" for p in programs):
        memory += trajectory_bytes(shape_runs, spec.max_steps, spec.dtype)
    heatmaps = len(binning.heatmaps(spec))
    recording_mb = ready.logged_runs * (3 * spec.max_steps + 2) * np.dtype(spec.dtype).itemsize / 2**20
    estimate = {
        "compile": sum(p.compile_s for p in programs),
        "kernel": sum(p.estimate_s for p in programs),
        "reference": 0.0 if resume and ready.previous and ready.previous.reference else reference_estimate(scenarios, calibrate),
        "heatmaps and recording": max(heatmaps * HEATMAP_S / 2, ready.logged_runs * RECORDED_RUN_S),
    }
    if report:  # its tables stream the results; the gallery reads a few dozen logged runs back
        estimate["report"] = REPORT_S + REPORT_RUN_S * spec.grid_size * len(scenarios)
    return DryRun(spec, out, what, spec.grid_size * len(scenarios), len(scenarios), _sources(ready.sources), len(layout),
                  layout.chunks[0].shape, len(pending), programs, memory / 2**20, recording_mb, ready.logged_runs, heatmaps, estimate)


def reference_estimate(scenarios, calibrate: bool) -> float:
    """Seconds the shortest-path reference of ``scenarios`` would take: the typical cost per
    unit of work (M**1.5 a scenario of M obstacles), or (``calibrate``) the cost measured on
    the scenarios with the most obstacles, scaled by the work of the others."""
    work = np.maximum(scenarios.obstacle_counts, 1).astype(np.float64) ** 1.5
    if not calibrate or not len(work):
        return REFERENCE_S * float(work.sum())
    import scipy.sparse.csgraph  # noqa: F401  (imported here, not timed)

    from apfjax.tangent_graph import shortest_paths

    order = np.argsort(-work, kind="stable")
    n = int(np.searchsorted(np.cumsum(work[order]), REFERENCE_SAMPLE)) + 1
    sample = np.sort(order[:n])
    t = time.perf_counter()
    shortest_paths(scenarios.subset(sample))
    return (time.perf_counter() - t) * float(work.sum() / work[sample].sum())


def _uncompiled(kernel, key, members) -> Program:
    """A program of the dry run, not compiled: its compile (or load) and kernel time from
    :data:`STEP_S` and the other typical costs, its runs taking their whole step budgets."""
    import jax

    from apfjax import compile_cache, culling

    _, inputs0 = members[0]
    M = inputs0.scenarios.capacity
    culled = culling.choose_layout(M, kernel.lanes, inputs0.cull) is not None
    with jax.enable_x64(inputs0.dtype == "float64"):
        kept = compile_cache.has_executable((key, kernel.lanes), kernel.arguments(inputs0, 0, key[-2]))
    cached = None if compile_cache.enabled_dir() is None else kept
    compile_s = LOAD_S if kept else (CULLED_COMPILE_S if culled else COMPILE_S)
    per_step = (STEP_S + SLOT_S * (min(M, CULLED_SLOTS) if culled else M)) * 2 / _cores()  # the typical costs are 2 cores'
    lane_steps = 0.0
    for chunk, inputs in members:
        ng, ns = chunk.grid[1] - chunk.grid[0], chunk.scenarios[1] - chunk.scenarios[0]
        p, sc = inputs.params, inputs.scenarios
        dist = np.hypot(*(np.asarray(sc.goal, np.float64) - np.asarray(sc.start, np.float64)).T)[:ns]  # (ns,)
        points = Params(**{f: np.asarray(getattr(p, f), np.float64)[:ng, None] for f in ("lam", "budget_ratio", "speed", "time_limit")})
        budget = step_budgets(dist, points, inputs.max_steps)  # (ng, ns)
        lane_steps += float(budget.sum())
    return Program(key[-2], key[1], key[0], key[2], len(members), sum(c.runs for c, _ in members), cached, compile_s, 0, 0.0,
                   lane_steps * per_step, compiled=False)


def _cores() -> int:
    from apfjax.devices import host_cores

    return host_cores()


def check_writable(folder: RunFolder, previous: Manifest | None, *, force: bool, writes: bool, folders: bool = True) -> None:
    """The :class:`OutputError` :func:`apfjax.sweep.runner.run_sweep` would stop with in ``out``,
    found without writing: it makes the folder (or its parents), opens the lock file for
    writing, with ``force`` removes the previous sweep's files, then (``writes``) writes
    into the folder (its manifest, the report) and (``folders``) into its chunks and
    heatmaps folders. A run with nothing to do (``writes`` False) only takes the lock.
    ``previous``: the manifest there (None for a new or empty folder)."""
    out = folder.path
    if not out.exists():
        parent = out.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        reason = os.strerror(errno.ENOTDIR) if not parent.is_dir() else _denied(parent, os.W_OK | os.X_OK)
        if reason:
            raise _stopped(out, reason, "cannot create folder")
        return
    lock = out / LOCK
    reason = _denied(lock, os.R_OK | os.W_OK) if lock.exists() else _denied(out, os.W_OK | os.X_OK)
    if reason:
        raise _stopped(lock, reason, "cannot create the lock file")
    if not writes:
        return
    if force and previous is not None:
        for name in folder.owned_files(previous):
            path = out / name
            if name in (MANIFEST, LOCK) or not folder.through_folders(name):
                continue
            if path.is_file() and not path.is_symlink():
                reason = _denied(path.parent, os.W_OK | os.X_OK)
                if reason:
                    raise _stopped(path, reason, "cannot remove")
    reason = _denied(out, os.W_OK | os.X_OK)
    if reason:
        raise _stopped(out / MANIFEST, reason, "cannot write")
    for name in FOLDERS if folders else ():
        sub = out / name
        if sub.is_dir():
            reason = _denied(sub, os.W_OK | os.X_OK)
            if reason:
                raise _stopped(sub, reason, "cannot write into this folder")


def _denied(path: Path, mode: int) -> str | None:
    """The system's reason this process may not use ``path`` in ``mode`` (os.access, with
    the effective ids the run would use), or None when it may."""
    kw = {"effective_ids": True} if os.access in os.supports_effective_ids else {}
    if os.access(path, mode, **kw):
        return None
    try:
        read_only = bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        read_only = False
    return os.strerror(errno.EROFS if read_only else errno.EACCES)


def _stopped(path: Path, reason: str, action: str) -> OutputError:
    return OutputError(path, f"{reason}; the run would stop here, and this dry run wrote nothing", action=action)


def _sources(labels) -> dict:
    out = {}
    for label in labels:
        out[str(label)] = out.get(str(label), 0) + 1
    return out


def format_dry_run(d: DryRun) -> str:
    """The dry run as the command line prints it."""
    spec = d.spec
    lines = [f"{spec.name}: {d.runs:,} runs = {spec.grid_size:,} grid points x {d.scenarios:,} scenarios "
             f"({', '.join(f'{k}: {v:,}' for k, v in d.sources.items())}); max_steps {spec.max_steps:,}, {spec.dtype}",
             f"folder {d.out}: {d.folder}",
             f"{plural(d.chunks, 'chunk')} of {d.chunk_shape[0]:,} grid {'point' if d.chunk_shape[0] == 1 else 'points'} x "
             f"{plural(d.chunk_shape[1], 'scenario')}; {d.pending:,} to compute"]
    if not d.estimate:  # complete: nothing to run
        lines.append("nothing was written")
        return "\n".join(lines)
    cached = [p.cached for p in d.programs if p.cached is not None]
    compiled = all(p.compiled for p in d.programs)
    if not d.programs:
        lines.append("programs: none (every chunk is done; the run would write the outputs)")
    else:
        lines.append(f"programs: {len(d.programs)}" + (f", {sum(cached)} of them already in the compile cache" if cached else
                                                       " (compile cache off)"))
    for p in d.programs:
        check = "" if p.collision_check == Params().collision_check else f" collision_check={p.collision_check}"
        head = f"  {p.kind} {p.variant} K={p.K}{check}: {plural(p.chunks, 'chunk')}, {plural(p.runs, 'run')};"
        if not p.compiled:
            load = "loads from the compile cache" if p.cached else "compiles"
            lines.append(f"{head} {load} in about {p.compile_s:.1f} s (typical), chunks at most about {p.estimate_s:.2f} s")
            continue
        state = "" if p.cached is None else (" cached," if p.cached else " compiled now,")
        calibration = (f"; {p.calibration_runs} runs in {p.calibration_s:.3f} s, chunks about {p.estimate_s:.2f} s"
                       if p.calibration_runs and p.calibration_s else "")
        lines.append(f"{head}{state} {p.compile_s:.2f} s{calibration}")
    lines.append(f"working memory: about {d.memory_mb:,.0f} MB per chunk; recording: {d.logged_runs:,} runs logged "
                 f"(about {d.recording_mb:,.0f} MB); heatmaps: {d.heatmaps}")
    total = sum(d.estimate.values())
    parts = ", ".join(f"{k} {v:.1f} s" for k, v in d.estimate.items())
    if compiled:
        lines.append(f"estimated time: about {total:.1f} s ({parts}; compile as measured now, the rest from the calibration "
                     "and typical costs)")
        lines.append("nothing was written (the programs compiled now are in the compile cache, if it is on)")
    else:
        lines.append(f"estimated time: at most about {total:.1f} s ({parts}; from typical costs of a 2-core CPU and every run "
                     "taking its whole step budget, without compiling: drop --no-calibrate to measure)")
        lines.append("nothing was written")
    return "\n".join(lines)
