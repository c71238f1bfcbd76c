"""The *size* phase of a sweep: everything checked before anything is written.

:func:`prepare_sweep` checks the options, the sweep file's shape against the limits
(before a scenario is generated), the out folder as it is now (without the lock), then
generates or reads the scenarios and sizes the work and its chunks
(:class:`PreparedSweep`). It writes nothing; :func:`apfjax.sweep.runner.run_sweep` and
:func:`apfjax.sweep.dry_run.dry_run` both start with it.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from apfjax import limits as sizing
from apfjax.errors import InputError
from apfjax.limits import Limits
from apfjax.manifest import Manifest
from apfjax.params import NUMERIC_FIELDS
from apfjax.run_folder import RunFolder
from apfjax.scenarios import Scenarios
from apfjax.sweep import chunks as chunking
from apfjax.sweep.opening import check_folder
from apfjax.sweep.options import SweepOptions
from apfjax.sweep.spec import SweepSpec

__all__ = ["PreparedSweep", "check_sweep_shape", "prepare_sweep", "resolve_options", "size_sweep"]


def _generated(source) -> int:
    """How many scenes a generator source makes, known before it runs."""
    if source.generator == "barn":
        worlds = source.args.get("worlds", "all")
        return 300 if worlds == "all" else len(worlds) if isinstance(worlds, (list, tuple)) else 1
    return source.args.get("count", 3)


def check_sweep_shape(spec: SweepSpec, limits: Limits) -> None:
    """What the sweep file alone decides: grid points, headings and generated scenarios
    (checked before any scenario is generated)."""
    source = spec.path
    sizing.check_grid(spec.grid_size, limits, source, "design.n" if spec.design is not None else "grid")
    sizing.check_headings(spec.values("K"), limits, source, "grid.K" if any(a.name == "K" for a in spec.grid) else "params.K")
    generated = sum(_generated(s) for s in spec.sources if s.generator is not None)
    sizing.check_scenario_count(generated, limits, source)
    if spec.max_steps is not None:
        sizing.check_work(spec.grid_size * generated, spec.max_steps, limits, source)  # before generating them


def size_sweep(spec: SweepSpec, scenarios: Scenarios, chunk_runs: int, limits: Limits, logged_runs: int = 0) -> chunking.ChunkLayout:
    """Refuse the sweep (InputError, one line) if it exceeds ``limits`` or holds values its
    dtype cannot compute faithfully; else its chunk layout."""
    source = spec.path
    sizing.check_scenarios(len(scenarios), scenarios.capacity, limits, source)
    runs = spec.grid_size * len(scenarios)
    sizing.check_work(runs, spec.max_steps, limits, source)
    sampled = {r.name for r in spec.design.ranges} if spec.design is not None else set()
    if sampled:  # a design's range ends bound every point it samples, whatever the seed
        try:
            sizing.check_parameters({r.name: [r.low, r.high] for r in spec.design.ranges}, spec.dtype, source)
        except InputError as exc:
            raise InputError(exc.detail, source=source, field=f"design.{exc.field}") from None
    values = {f: np.array(spec.values(f), dtype=np.float64) for f in NUMERIC_FIELDS}
    try:
        sizing.check_numerics(scenarios, values, spec.dtype, source)
    except InputError as exc:
        field = exc.field
        if field in sampled:
            field = f"design.{field}"
        elif any(a.name == field for a in spec.grid):
            field = f"grid.{field}"
        elif field in spec.params:
            field = f"params.{field}"
        raise InputError(exc.detail, source=source, field=field) from None
    if logged_runs:
        sizing.check_trajectories(logged_runs, spec.max_steps, limits, source, "record",
                                  "log fewer runs per grid point (sweep_recorder(N))")
    layout = chunking.layout_chunks(spec, len(scenarios), chunk_runs)
    if sizing._over(len(layout), limits.chunks):
        raise InputError(f"{chunk_runs:,} runs per chunk make {len(layout):,} chunks, above the limit {limits.chunks:,}; "
                         f"use larger chunks ({sizing.LIFT})", source=source, field="chunk size")
    return layout


@dataclasses.dataclass
class PreparedSweep:
    """A sweep checked against its limits and its out folder, with its scenarios and
    chunk layout, before anything is written (:func:`prepare_sweep`)."""

    spec: SweepSpec  # max_steps resolved, dtype as it will run
    scenarios: Scenarios
    sources: np.ndarray  # (S,) each scenario's source label
    layout: chunking.ChunkLayout
    fingerprint: str
    folder: RunFolder
    previous: Manifest | None  # the manifest of the sweep already in the folder
    logged_runs: int
    scenarios_s: float


def resolve_options(options: SweepOptions | None, changes: dict) -> SweepOptions:
    """``options`` (default ``SweepOptions()``) with the fields of ``changes`` changed,
    checked (:meth:`SweepOptions.checked`)."""
    try:
        options = dataclasses.replace(options or SweepOptions(), **changes)
    except TypeError as exc:
        raise TypeError(f"{exc}; the options are the fields of apfjax.sweep.options.SweepOptions") from None
    return options.checked()


def prepare_sweep(spec: SweepSpec, out, options: SweepOptions | None = None, **changes) -> PreparedSweep:
    """Phase *size*: everything :func:`run_sweep` checks before it writes (options,
    limits, the out folder as it is now, the scenarios), and what follows from it; writes
    nothing, takes no lock. ``changes``: fields of ``options`` to change. Raises
    :class:`InputError` as :func:`run_sweep` does."""
    o = resolve_options(options, changes)
    folder = RunFolder(out)
    if o.dtype is not None:
        spec = dataclasses.replace(spec, dtype=o.dtype)
    check_sweep_shape(spec, o.limits)
    previous = folder.inspect()
    if o.resume and previous is not None and o.dtype is None and previous.dtype != spec.dtype:
        spec = dataclasses.replace(spec, dtype=previous.dtype)  # resume as it was started
    # The sweep as written (before max_steps is resolved, which follows from it); the dtype is checked on its own.
    fingerprint = dataclasses.replace(spec, dtype="float32").fingerprint()
    if previous is not None:  # refused before any scenario is generated and before the lock file is made
        folder.check_unlocked()  # another process at work there is said first: advice to resume or force would not help
        check_folder(folder, previous, resume=o.resume, force=o.force, fingerprint=fingerprint, dtype=spec.dtype,
                     chunk_runs=o.chunk_runs, report=o.report)
    t = time.perf_counter()
    scenarios, sources = spec.load_sources()
    spec = spec.with_max_steps(scenarios)
    scenarios_s = time.perf_counter() - t
    K = max(spec.values("K"))
    chunk_runs = o.chunk_runs
    if chunk_runs is None:
        chunk_runs = (previous.chunks.chunk_size if o.resume and previous is not None
                      else chunking.default_chunk_runs(K, scenarios.capacity, o.memory_mb))
    logged = o.recorder.logged_runs(spec.grid_size, len(scenarios)) if o.recorder is not None else 0
    layout = size_sweep(spec, scenarios, chunk_runs, o.limits, logged)
    return PreparedSweep(spec, scenarios, sources, layout, fingerprint, folder, previous, logged, scenarios_s)

