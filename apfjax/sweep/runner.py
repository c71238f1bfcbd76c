"""Running a sweep into a folder: chunk by chunk, resumable, then the tables and heatmaps.

Folder layout: ``results.parquet``, ``summary.csv``, ``heatmaps/``, ``trajectories.rrd``,
``reference.parquet`` (the shortest-path reference of every scenario),
``sweep.toml`` (the resolved sweep), ``manifest.json`` (format marker, versions,
devices, timings, the files apfjax writes here, every finished chunk with its checksum),
``chunks/`` (one Parquet file per finished chunk, kept so that ``--resume`` and other
executors pick up where a run stopped) and ``.apfjax.lock``.

:func:`run_sweep` drives the phases, each a function, with one
:class:`~apfjax.sweep.options.SweepOptions`: *size* (:func:`prepare_sweep`: refuse what
is too large, what the dtype cannot compute or what the folder forbids, before anything
is written), *open* (:func:`open_folder`: lock, ownership, ``--force`` / ``--resume``,
the write-ahead manifest), *reference* (:func:`reference_for`, in a thread beside the
chunks), *chunks* (:func:`run_chunks`: compute and record the missing chunks), *outputs*
(:func:`write_outputs`: verified chunks into the tables, heatmaps, recording and resolved
sweep) and *report* (``report.html``). The folder is a
:class:`~apfjax.run_folder.RunFolder`; its manifest a
:class:`~apfjax.manifest.Manifest`, saved anew after every change.
"""

from __future__ import annotations

import dataclasses
import datetime
import platform
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from apfjax import limits as sizing
from apfjax import plots
from apfjax.errors import InputError, SweepError
from apfjax.files import atomic_write, make_folder, sha256_bytes, sha256_file, write_bytes
from apfjax.limits import Limits
from apfjax.manifest import FORMAT_VERSION, ChunkEntry, Chunks, Manifest, ReferenceEntry, Session
from apfjax.params import NUMERIC_FIELDS
from apfjax.report import assets as report_assets
from apfjax.report.build import REPORT, write_report
from apfjax.run_folder import CHUNK_PATTERN, LOCK, MANIFEST, RunFolder, chunk_file
from apfjax.scenarios import Scenarios
from apfjax.sweep import chunks as chunking
from apfjax.sweep import outputs
from apfjax.sweep import reference as stored_reference
from apfjax.sweep.options import SweepOptions
from apfjax.sweep.spec import SweepSpec

OUTPUT_FILES = ("sweep.toml", "results.parquet", "summary.csv", "trajectories.rrd")
REPORT_ADVICE = "move it away, or run without a report (report=False)"

__all__ = ["FORMAT_VERSION", "SweepError", "SweepOptions", "SweepOutcome", "run_sweep"]


@dataclasses.dataclass
class SweepOutcome:
    out: Path
    summary: list[dict]
    results: Path
    summary_csv: Path
    heatmaps: list[Path]
    recording: Path | None
    manifest: Manifest
    computed: bool = True  # False when a resumed folder was complete and nothing was done
    report: Path | None = None  # report.html, when written or already there


@dataclasses.dataclass
class SweepRun:
    """What the phases share: the sweep, its scenarios and chunk layout, the folder (held)
    and its latest manifest."""

    spec: SweepSpec
    scenarios: Scenarios
    layout: chunking.ChunkLayout
    folder: RunFolder
    manifest: Manifest
    done: dict  # chunk index -> ChunkEntry
    log: Callable[[str], None]
    figure_format: str = "png"
    dpi: int = 200
    reference: object = None  # apfjax.tangent_graph.ShortestPaths of the scenarios
    sources: np.ndarray | None = None  # (S,) each scenario's source label
    reference_job: object = None  # the _Background computing ``reference`` while the chunks run

    @property
    def out(self) -> Path:
        return self.folder.path

    def save(self, **changes) -> None:
        """Record ``done`` and ``changes`` (Manifest fields) in the folder's manifest."""
        self.manifest = self.folder.save(dataclasses.replace(self.manifest, **changes).with_done(self.done))


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _versions() -> dict:
    import jax
    import jaxlib
    import numpy
    import pyarrow

    from apfjax import __version__

    return {
        "apfjax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": numpy.__version__,
        "pyarrow": pyarrow.__version__, "python": platform.python_version(),
    }


def _devices() -> list[str]:
    import jax

    return [f"{d.platform}:{d.id} {d.device_kind}" for d in jax.devices()]


# ----------------------------------------------------------------------------- sizing


def check_sweep_shape(spec: SweepSpec, limits: Limits) -> None:
    """What the sweep file alone decides: grid points, headings and generated scenarios
    (checked before any scenario is generated)."""
    source = spec.path
    sizing.check_grid(spec.grid_size, limits, source)
    sizing.check_headings(spec.values("K"), limits, source, "grid.K" if any(a.name == "K" for a in spec.grid) else "params.K")
    generated = sum(s.args.get("count", 3) for s in spec.sources if s.generator is not None)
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
    values = {f: np.array(spec.values(f), dtype=np.float64) for f in NUMERIC_FIELDS}
    try:
        sizing.check_numerics(scenarios, values, spec.dtype, source)
    except InputError as exc:
        field = exc.field
        if any(a.name == field for a in spec.grid):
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


# ----------------------------------------------------------------------------- folder


def check_folder(folder: RunFolder, manifest: Manifest, *, resume: bool, force: bool, fingerprint: str, dtype: str,
                 chunk_runs: int | None, report: bool = False) -> None:
    """Refuse (InputError) to start in a folder holding the apfjax sweep ``manifest``
    unless ``force``, or ``resume`` of the same sweep in the same dtype and chunk size;
    with ``report``, also a folder whose report.html apfjax did not write."""
    out = folder.path
    if report:
        folder.check_listed(manifest, REPORT, REPORT_ADVICE)
    if force:
        return
    if not resume:
        if manifest.complete:
            raise InputError("holds a finished sweep; use force=True to overwrite it", source=str(out), field="out")
        raise InputError("holds an unfinished sweep; use resume=True to continue it or force=True to start over",
                         source=str(out), field="out")
    if manifest.fingerprint != fingerprint:
        raise InputError("holds a different sweep (sweep file or scenario files changed); use force=True to start over",
                         source=str(out), field="resume")
    if manifest.dtype != dtype:
        raise InputError(f"the sweep there runs in {manifest.dtype}; resume it in the same dtype"
                         + (" (dtype='float64')" if manifest.dtype == "float64" else " (dtype='float32')"), source=str(out),
                         field="resume")
    started = manifest.chunks.chunk_size
    if chunk_runs is not None and chunk_runs != started:
        raise InputError(f"the sweep there was started with {started:,} runs per chunk, not {chunk_runs:,}; resume it "
                         f"with the same chunk size (chunk_runs={started}, or leave chunk_runs and memory_mb out)",
                         source=str(out), field="chunk_runs")


def open_folder(folder: RunFolder, *, resume: bool, force: bool, fingerprint: str, dtype: str, chunk_runs: int | None,
                log: Callable[[str], None], report: bool = False) -> Manifest | None:
    """Lock ``folder`` (held until the caller releases it) and decide how to start (the
    caller has already refused, with :meth:`RunFolder.inspect` and :func:`check_folder`,
    what it could before the lock). Returns the manifest to resume from, or None for a
    fresh start. With ``force`` the previous sweep's own files are removed (and nothing
    else)."""
    out = folder.path
    make_folder(out)
    folder.lock()
    try:
        previous = folder.inspect()  # again, under the lock: another process may have written it
        if previous is None:
            return None
        check_folder(folder, previous, resume=resume, force=force, fingerprint=fingerprint, dtype=dtype, chunk_runs=chunk_runs,
                     report=report)
        if force:
            n = folder.remove_owned(previous)
            if n:
                log(f"force: removed the {n} files of the previous sweep in {out} (nothing else)")
            return None
        folder.remove_stale_temporaries(previous)  # a killed process's half-written files
        return previous
    except BaseException:
        folder.release()
        raise


def new_manifest(spec: SweepSpec, scenarios: Scenarios, layout: chunking.ChunkLayout, fingerprint: str,
                 previous: Manifest | None, heatmaps: list[str]) -> Manifest:
    """The write-ahead manifest: everything apfjax will write here is listed before it is."""
    files = [MANIFEST, LOCK, stored_reference.FILE, *_output_names(heatmaps)]
    if previous:  # keep claiming what an earlier session listed (a resumed sweep writes the same names)
        files = list(dict.fromkeys([*previous.files, *files]))
    return Manifest(
        sweep=spec.name, fingerprint=fingerprint, dtype=spec.dtype, complete=False,
        started=(previous.started or _now()) if previous else _now(),
        versions=_versions(), devices=tuple(_devices()),
        scenarios=len(scenarios), grid_points=spec.grid_size, runs=spec.grid_size * len(scenarios), max_steps=spec.max_steps,
        files=tuple(files),
        chunks=Chunks(total=len(layout), chunk_size=layout.chunk_runs, runs_per_chunk=max(c.runs for c in layout.chunks),
                      shape=tuple(layout.chunks[0].shape), file_pattern=CHUNK_PATTERN),
        sessions=previous.sessions if previous else (),
        extra=previous.extra if previous else {},
    )


def verified_done(folder: RunFolder, previous: Manifest | None, layout: chunking.ChunkLayout, log) -> dict:
    """{index: ChunkEntry} of the previous session's chunks whose files are intact
    (checksum, range); a chunk that fails is said and computed again, never used."""
    if not previous:
        return {}
    good = {}
    for rec in previous.chunks.done:
        chunk = layout.chunks[rec.index] if rec.index < len(layout) else None
        if chunk is None or rec.grid != chunk.grid or rec.scenarios != chunk.scenarios:
            log(f"chunk {rec.index}: its record does not match this sweep's chunks; computing it again")
        elif folder.verify_chunk(rec) is None:
            log(f"chunk {rec.index}: {rec.file} is missing or changed since it was written (checksum); computing it again")
        else:
            good[rec.index] = rec
    return good


def _output_names(heatmaps: list[str]) -> list[str]:
    """The outputs of a finished sweep, relative to its folder (``heatmaps``: file names)."""
    return [*OUTPUT_FILES, *(f"heatmaps/{h}" for h in heatmaps)]


def output_checksums(out: Path, names: list[str]) -> dict:
    """{name: SHA-256} of the outputs of ``names`` that exist."""
    return {n: sha256_file(out / n) for n in names if (out / n).is_file()}


def stale_outputs(folder: RunFolder, manifest: Manifest) -> list[str]:
    """The outputs of a finished sweep that are missing or differ from their checksum."""
    if not manifest.outputs:
        return ["the outputs (no checksums recorded)"]
    names = [*manifest.outputs, stored_reference.FILE]
    return [n for n in names if not folder.intact(manifest, n)]


def reference_for(out: Path, previous: Manifest | None, scenarios: Scenarios, log: Callable[[str], None]) -> tuple:
    """The scenarios' shortest-path reference and its manifest entry
    (:class:`~apfjax.manifest.ReferenceEntry`): read back from an earlier session's
    ``reference.parquet`` when its checksum holds, else computed and written (before any
    chunk runs)."""
    from apfjax.tangent_graph import shortest_paths

    entry = previous.reference if previous else None
    reference = stored_reference.read(out, entry.to_json(), scenarios) if entry else None
    if reference is None:
        if entry:
            log(f"{stored_reference.FILE} is missing or changed since it was written (checksum); computing it again")
        reference = shortest_paths(scenarios)
        record = stored_reference.write(out, reference, scenarios)
        entry = ReferenceEntry(record["sha256"], record["rows"])
    return reference, entry


class _Background:
    """``fn(*args)`` in a thread of its own: :meth:`result` waits for it and returns its
    value or raises its exception; ``seconds`` is how long it ran."""

    def __init__(self, fn, *args):
        import threading

        self._value = self._error = None
        self.seconds = 0.0

        def run():
            t = time.perf_counter()
            try:
                self._value = fn(*args)
            except BaseException as exc:  # noqa: BLE001 (raised again by result())
                self._error = exc
            self.seconds = time.perf_counter() - t

        self._thread = threading.Thread(target=run, name=f"apfjax-{getattr(fn, '__name__', 'job')}", daemon=True)
        self._thread.start()

    def wait(self) -> None:
        self._thread.join()

    def succeeded(self) -> bool:
        """Finished, without an exception (does not wait)."""
        return not self._thread.is_alive() and self._error is None

    def result(self):
        self.wait()
        if self._error is not None:
            raise self._error
        return self._value


def _existing(path: Path) -> Path | None:
    return path if path.is_file() else None


# ----------------------------------------------------------------------------- chunks


def run_chunks(run: SweepRun, executor, progress: bool, recorder=None) -> dict:
    """Compute every chunk not yet done; each is written, checksummed and recorded in the
    manifest before the next one is, and handed to ``recorder.collect`` for the
    trajectories its kernel kept. Returns timings."""
    from tqdm import tqdm

    layout, out, done = run.layout, run.out, run.done
    total_runs = sum(c.runs for c in layout.chunks)
    done_runs = sum(layout.chunks[i].runs for i in done)
    pending = [c for c in layout.chunks if c.index not in done]
    make_folder(out / "chunks")
    write_s = 0.0
    bar = tqdm(total=total_runs, initial=done_runs, unit="run", unit_scale=True, disable=not progress,
               desc=run.spec.name, dynamic_ncols=True, file=sys.stderr, smoothing=0.1)
    try:
        for chunk, metrics in executor.run(run.spec, run.scenarios, pending):
            bad = chunking.non_finite(metrics)
            if bad:
                raise SweepError(
                    f"chunk {chunk.index} (grid points {chunk.grid[0]}..{chunk.grid[1] - 1}, scenarios "
                    f"{chunk.scenarios[0]}..{chunk.scenarios[1] - 1}) gave non-finite {bad}; it was not written"
                )
            t = time.perf_counter()
            sink = pa.BufferOutputStream()
            pq.write_table(chunking.metrics_table(metrics), sink)
            data = sink.getvalue().to_pybytes()
            write_bytes(out / chunk_file(chunk.index), data)
            done[chunk.index] = ChunkEntry(chunk.index, sha256_bytes(data), chunk.runs, chunk.grid, chunk.scenarios)
            last = run.manifest.sessions[-1]
            changes = {"timings": {"compile_s": executor.compile_s, "kernel_s": executor.kernel_s},
                       "sessions": (*run.manifest.sessions[:-1], dataclasses.replace(last, chunks_computed=last.chunks_computed + 1))}
            job = run.reference_job
            if job is not None and job.succeeded() and run.manifest.reference is None:  # kept, should the run stop now
                changes["reference"] = job.result()[1]
            run.save(**changes)
            write_s += time.perf_counter() - t
            if recorder is not None:
                recorder.collect(metrics)
            bar.update(chunk.runs)
    finally:
        bar.close()
        executor.close()
    return {"chunk_write_s": write_s, "runs_computed": total_runs - done_runs}


def read_chunk(folder: RunFolder, chunk: chunking.Chunk, entry: ChunkEntry) -> pa.Table:
    """A finished chunk's table, verified: checksum, row count and exactly the chunk's
    (grid index, scenario index) pairs in order. SweepError if it changed on disk."""
    data = folder.verify_chunk(entry)
    table = None
    if data is not None:
        try:
            table = pq.read_table(pa.BufferReader(data))
        except (pa.ArrowException, OSError):
            table = None
    if table is not None and table.num_rows == entry.rows == chunk.runs:
        ng, ns = chunk.grid[1] - chunk.grid[0], chunk.scenarios[1] - chunk.scenarios[0]
        g = np.repeat(np.arange(*chunk.grid), ns)
        s = np.tile(np.arange(*chunk.scenarios), ng)
        if (np.array_equal(table.column("grid_index").to_numpy(), g)
                and np.array_equal(table.column("scenario_index").to_numpy(), s)):
            return table
    raise SweepError(f"chunk {chunk.index}: {chunk_file(chunk.index)} changed on disk during the run; "
                     "run again with resume=True to compute it again")


# ----------------------------------------------------------------------------- outputs


def write_outputs(run: SweepRun, recorder=None, figures=None) -> tuple:
    """results.parquet from the verified chunks, summary.csv, heatmaps, recording and the
    resolved sweep.toml. Returns (rows, heatmap paths, recording path, timings).
    ``figures``: :class:`apfjax.sweep.figures.HeatmapWorkers` that draw the heatmaps while
    this process writes the recording (None: drawn here, first)."""
    import tomli_w

    spec, out = run.spec, run.out
    t = time.perf_counter()
    results = out / "results.parquet"

    def tables():
        for chunk in run.layout.chunks:
            try:
                yield read_chunk(run.folder, chunk, run.done[chunk.index])
            except SweepError:
                run.done.pop(chunk.index, None)
                run.save()
                raise

    outputs.write_results(results, tables(), spec, run.scenarios, run.reference, run.sources)
    rows = outputs.summarise(results, spec)
    outputs.write_summary(out / "summary.csv", rows)
    tables_s = time.perf_counter() - t
    t = time.perf_counter()
    maps = spec.heatmaps()
    if figures is not None:
        heatmaps = figures.draw(out / "heatmaps", rows, maps, spec.params, spec.name, fmt=run.figure_format, dpi=run.dpi)
    else:
        drawn = plots.write_heatmaps(out / "heatmaps", rows, maps, spec.params, spec.name, fmt=run.figure_format, dpi=run.dpi)
        heatmaps = lambda: drawn  # noqa: E731
    # The recording is written while the heatmaps are drawn; it takes them (waiting for them) last.
    recording = recorder(out, spec, run.scenarios, rows, heatmaps, reference=run.reference) if recorder is not None else None
    paths = heatmaps()
    figures_s = time.perf_counter() - t
    with atomic_write(out / "sweep.toml") as tmp:
        tmp.write_text(f"# resolved from {Path(spec.path).name} by apfjax\n" + tomli_w.dumps(spec.resolved()))
    return rows, paths, recording, {"tables_s": tables_s, "heatmaps_and_recording_s": figures_s}


# ----------------------------------------------------------------------------- the sweep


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


def _options(options: SweepOptions | None, changes: dict) -> SweepOptions:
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
    o = _options(options, changes)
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


def run_sweep(spec: SweepSpec, out: str | Path, options: SweepOptions | None = None, **changes) -> SweepOutcome:
    """Run ``spec`` into folder ``out`` and write every output.

    options: how (:class:`~apfjax.sweep.options.SweepOptions`: resume, force, dtype,
    chunk size, progress, recorder, executor, limits, figures, report); ``changes``:
    fields of it to change, e.g. ``run_sweep(spec, out, force=True, progress=False)``.

    Raises :class:`InputError` for bad or too large input before writing anything,
    :class:`~apfjax.errors.OutputError` when a file cannot be written and
    :class:`SweepError` if a chunk comes out non-finite; a later ``resume`` completes.
    """
    t_start = time.perf_counter()
    o = _options(options, changes)
    ready = prepare_sweep(spec, out, o)
    spec, scenarios, sources, layout, fingerprint = ready.spec, ready.scenarios, ready.sources, ready.layout, ready.fingerprint
    folder, log = ready.folder, o.log
    out = folder.path
    previous = open_folder(folder, resume=o.resume, force=o.force, fingerprint=fingerprint, dtype=spec.dtype,
                           chunk_runs=o.chunk_runs, log=log, report=o.report)
    session = Session(started=_now(), resumed=previous is not None, finished=None, chunks_computed=0)
    bundling = report_assets.make_in_background() if o.report else None  # the page's scripts, made beside the chunks
    try:
        heatmaps = [m.name(o.figure_format) for m in spec.heatmaps()]
        done = verified_done(folder, previous, layout, log)
        if previous is not None and previous.complete and len(done) == len(layout):
            stale = stale_outputs(folder, previous)
            if not stale:
                page = _existing(out / REPORT)
                if o.report and not folder.intact(previous, REPORT):
                    report_assets.finish_background(bundling)
                    log(f"{out}: the sweep is complete and every file checks out against the manifest; writing {REPORT}, "
                        "which is missing or changed")
                    page, _ = write_report(folder)
                    previous = folder.read()
                else:
                    log(f"{out}: the sweep is complete and every file checks out against the manifest; nothing to do")
                rows = outputs.summarise(out / "results.parquet", spec)
                return SweepOutcome(out, rows, out / "results.parquet", out / "summary.csv",
                                    [out / "heatmaps" / h for h in heatmaps], _existing(out / "trajectories.rrd"),
                                    previous, computed=False, report=page)
            log(f"{out}: {', '.join(stale)} changed or missing since the sweep finished; writing the outputs again")
        manifest = new_manifest(spec, scenarios, layout, fingerprint, previous, heatmaps)
        # the session is recorded as it goes: an interrupted session stays in the history
        manifest = dataclasses.replace(manifest, sessions=(*manifest.sessions, session))
        run = SweepRun(spec, scenarios, layout, folder, manifest, done, log, o.figure_format, o.dpi, None, sources)
        run.save()
        if done:
            log(f"resuming: {len(done)} of {len(layout)} chunks already done")
        # The reference is computed (or read back) in a thread while the first chunk compiles (XLA leaves the
        # interpreter free then); it is joined, and recorded in the manifest, before the outputs are written.
        reference_job = run.reference_job = _Background(reference_for, out, previous, scenarios, log)

        from apfjax import compile_cache
        from apfjax.sweep.executors import LocalExecutor
        from apfjax.sweep.figures import HeatmapWorkers

        executor = o.executor or LocalExecutor()
        cache0 = compile_cache.counts()
        if o.recorder is not None:
            o.recorder.prepare()
        with HeatmapWorkers() as figures:  # they start now and lay out the figures while the chunks run
            figures.prepare(outputs.expected_rows(spec, sources), spec.heatmaps(), spec.params, spec.name, fmt=o.figure_format,
                            dpi=o.dpi)
            try:
                chunk_timings = run_chunks(run, executor, o.progress, o.recorder)
            finally:
                reference_job.wait()  # never leave it writing behind a stopped run
                if reference_job.succeeded() and run.manifest.reference is None:
                    run.save(reference=reference_job.result()[1])
            run.reference, entry = reference_job.result()
            run.save(reference=entry)
            rows, heatmap_paths, recording, output_timings = write_outputs(run, o.recorder, figures)
        cache = compile_cache.counts()
        timings = {
            "scenarios_s": ready.scenarios_s, "reference_s": reference_job.seconds, "compile_s": executor.compile_s,
            "kernel_s": executor.kernel_s, **chunk_timings, **output_timings, "total_s": time.perf_counter() - t_start,
        }
        timings = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in timings.items()}
        finished = _now()
        last = dataclasses.replace(run.manifest.sessions[-1], finished=finished, timings=timings)  # chunks were counted one by one
        run.save(complete=True, finished=finished, execution=executor.describe(), timings=timings,
                 sessions=(*run.manifest.sessions[:-1], last), outputs=output_checksums(out, _output_names(heatmaps)),
                 compile_cache={"folder": str(compile_cache.enabled_dir()) if compile_cache.enabled_dir() else None,
                                "programs_loaded": cache["hits"] - cache0["hits"],
                                "programs_written": cache["writes"] - cache0["writes"]},
                 report=None)  # the page of an earlier session no longer describes this folder
        page = None
        if o.report:
            report_assets.finish_background(bundling)
            page, _ = write_report(folder)
            run.manifest = folder.read()
        manifest = run.manifest
    finally:
        if bundling is not None and bundling.poll() is None:  # the sweep stopped early: the cache is only a cache
            bundling.kill()
            report_assets.finish_background(bundling)
        folder.release()
    return SweepOutcome(out, rows, out / "results.parquet", out / "summary.csv", heatmap_paths, recording, manifest,
                        computed=True, report=page)
