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
is written; :mod:`apfjax.sweep.sizing`), *open* (:func:`open_folder`: lock, ownership, ``--force`` / ``--resume``,
the write-ahead manifest; :mod:`apfjax.sweep.opening`), *reference* (:func:`reference_for`, in a thread beside the
chunks), *chunks* (:func:`run_chunks`: compute and record the missing chunks), *outputs*
(:func:`write_outputs`: verified chunks into the tables, heatmaps, recording and resolved
sweep) and *report* (``report.html``). The folder is a
:class:`~apfjax.run_folder.RunFolder`; its manifest a
:class:`~apfjax.manifest.Manifest`, saved anew after every change.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from apfjax import plots
from apfjax.errors import SweepError
from apfjax.files import atomic_write, make_folder, sha256_bytes, write_bytes
from apfjax.manifest import FORMAT_VERSION, ChunkEntry, Manifest, ReferenceEntry, Session
from apfjax.report import assets as report_assets
from apfjax.report.build import REPORT, write_report
from apfjax.run_folder import RunFolder, chunk_file
from apfjax.scenarios import Scenarios
from apfjax.sweep import binning, outputs
from apfjax.sweep import chunks as chunking
from apfjax.sweep import reference as stored_reference
from apfjax.sweep.opening import chunk_table, new_manifest, now, open_folder, output_checksums, output_names, stale_outputs, verified_done
from apfjax.sweep.options import SweepOptions
from apfjax.sweep.sizing import prepare_sweep, resolve_options
from apfjax.sweep.spec import SweepSpec
from apfjax.text import plural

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


# ----------------------------------------------------------------------------- reference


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


def run_chunks(run: SweepRun, executor, progress: bool, recorder=None, say: Callable[[str], None] = lambda _: None) -> dict:
    """Compute every chunk not yet done; each is written, checksummed and recorded in the
    manifest before the next one is, and handed to ``recorder.collect`` for the
    trajectories its kernel kept. ``say``: told what is compiled before it is, when
    ``executor`` tells (:meth:`~apfjax.sweep.executors.LocalExecutor.programs`). Returns timings."""
    from tqdm import tqdm

    layout, out, done = run.layout, run.out, run.done
    total_runs = sum(c.runs for c in layout.chunks)
    done_runs = sum(layout.chunks[i].runs for i in done)
    pending = [c for c in layout.chunks if c.index not in done]
    make_folder(out / "chunks")
    programs = getattr(executor, "programs", None)
    if pending and programs is not None:
        needed, kept = programs(run.spec, run.scenarios, pending)
        if needed > kept:
            what = f"compiling {plural(needed - kept, 'program')}" + (f" (and loading {kept} from the compile cache)" if kept else "")
        else:
            what = f"loading {plural(needed, 'program')} from the compile cache" if needed else "no program to compile"
        say(f"{what}, then {plural(len(pending), 'chunk')} of up to {plural(layout.chunks[0].runs, 'run')}")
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
            counted = run.manifest.with_last_session(chunks_computed=run.manifest.sessions[-1].chunks_computed + 1)
            changes = {"timings": {"compile_s": executor.compile_s, "kernel_s": executor.kernel_s}, "sessions": counted.sessions}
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


def read_chunk(folder: RunFolder, chunk: chunking.Chunk, entry: ChunkEntry, max_steps: int | None = None) -> pa.Table:
    """A finished chunk's table, verified: checksum, row count, exactly the chunk's
    (grid index, scenario index) pairs in order, and values a run can take. SweepError if
    it changed on disk (every chunk was checked when it was written or resumed)."""
    data = folder.verify_chunk(entry)
    table = chunk_table(data, chunk, folder.path / entry.file, max_steps) if data is not None else None
    if isinstance(table, pa.Table):
        return table
    raise SweepError(f"chunk {chunk.index}: {chunk_file(chunk.index)} changed on disk during the run; "
                     "run again with resume=True to compute it again")


# ----------------------------------------------------------------------------- outputs


def write_outputs(run: SweepRun, recorder=None, figures=None, say: Callable[[str], None] = lambda _: None) -> tuple:
    """results.parquet from the verified chunks, summary.csv, heatmaps, recording and the
    resolved sweep.toml. Returns (rows, heatmap paths, recording path, timings).
    ``figures``: :class:`apfjax.sweep.figures.HeatmapWorkers` that draw the heatmaps while
    this process writes the recording (None: drawn here, first). ``say``: told what each
    step writes, before it starts."""
    import tomli_w

    spec, out = run.spec, run.out
    t = time.perf_counter()
    say(f"writing results.parquet and summary.csv ({plural(sum(c.runs for c in run.layout.chunks), 'run')})")
    results = out / "results.parquet"

    def tables():
        for chunk in run.layout.chunks:
            try:
                yield read_chunk(run.folder, chunk, run.done[chunk.index], run.spec.max_steps)
            except SweepError:
                run.done.pop(chunk.index, None)
                run.save()
                raise

    outputs.write_results(results, tables(), spec, run.scenarios, run.reference, run.sources)
    rows = outputs.summarise(results, spec)
    outputs.write_summary(out / "summary.csv", rows)
    tables_s = time.perf_counter() - t
    t = time.perf_counter()
    maps = binning.heatmaps(spec)
    say(f"writing {plural(len(maps), 'heatmap')}" + (" and the recording" if recorder is not None else ""))
    map_rows = binning.map_rows(results, spec, rows)
    if figures is not None:
        heatmaps = figures.draw(out / "heatmaps", map_rows, maps, spec.params, spec.name, fmt=run.figure_format, dpi=run.dpi)
    else:
        drawn = plots.write_heatmaps(out / "heatmaps", map_rows, maps, spec.params, spec.name, fmt=run.figure_format, dpi=run.dpi)
        heatmaps = lambda: drawn  # noqa: E731
    if spec.design is not None:
        drawing = heatmaps
        lines = binning.write_partial_dependence(out / "heatmaps", results, spec, fmt=run.figure_format, dpi=run.dpi)
        heatmaps = lambda: [*drawing(), *lines]  # noqa: E731
    # The recording is written while the heatmaps are drawn; it takes them (waiting for them) last.
    recording = recorder(out, spec, run.scenarios, rows, heatmaps, reference=run.reference) if recorder is not None else None
    paths = heatmaps()
    figures_s = time.perf_counter() - t
    with atomic_write(out / "sweep.toml") as tmp:
        tmp.write_text(f"# resolved from {Path(spec.path).name} by apfjax\n" + tomli_w.dumps(spec.resolved()))
    return rows, paths, recording, {"tables_s": tables_s, "heatmaps_and_recording_s": figures_s}


# ----------------------------------------------------------------------------- the sweep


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
    o = resolve_options(options, changes)
    ready = prepare_sweep(spec, out, o)
    spec, scenarios, sources, layout, fingerprint = ready.spec, ready.scenarios, ready.sources, ready.layout, ready.fingerprint
    folder, log = ready.folder, o.log
    out = folder.path
    previous = open_folder(folder, resume=o.resume, force=o.force, fingerprint=fingerprint, dtype=spec.dtype,
                           chunk_runs=o.chunk_runs, log=log, report=o.report)
    session = Session(started=now(), resumed=previous is not None, finished=None, chunks_computed=0)
    bundling = report_assets.make_in_background() if o.report else None  # the page's scripts, made beside the chunks
    try:
        heatmaps = [m.name(o.figure_format) for m in binning.heatmaps(spec)]
        if spec.design is not None:
            heatmaps += binning.partial_dependence_names(spec, o.figure_format)
        done = verified_done(folder, previous, layout, log, spec.max_steps)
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
        say = log if o.progress else (lambda _: None)  # what each phase does, before it starts
        if previous is None or previous.reference is None:
            say(f"shortest paths for {plural(len(scenarios), 'scene')}, beside the chunks")
        reference_job = run.reference_job = _Background(reference_for, out, previous, scenarios, log)

        from apfjax import compile_cache
        from apfjax.sweep.executors import LocalExecutor
        from apfjax.sweep.figures import HeatmapWorkers

        executor = o.executor or LocalExecutor()
        cache0 = compile_cache.counts()
        if o.recorder is not None:
            o.recorder.prepare()
        with HeatmapWorkers() as figures:  # they start now and lay out the figures while the chunks run
            figures.prepare(binning.expected_map_rows(spec, sources), binning.heatmaps(spec), spec.params, spec.name, fmt=o.figure_format,
                            dpi=o.dpi)
            try:
                chunk_timings = run_chunks(run, executor, o.progress, o.recorder, say=say)
            finally:
                reference_job.wait()  # never leave it writing behind a stopped run
                if reference_job.succeeded() and run.manifest.reference is None:
                    run.save(reference=reference_job.result()[1])
            run.reference, entry = reference_job.result()
            run.save(reference=entry)
            rows, heatmap_paths, recording, output_timings = write_outputs(run, o.recorder, figures, say=say)
        cache = compile_cache.counts()
        timings = {
            "scenarios_s": ready.scenarios_s, "reference_s": reference_job.seconds, "compile_s": executor.compile_s,
            "kernel_s": executor.kernel_s, **chunk_timings, **output_timings, "total_s": time.perf_counter() - t_start,
        }
        timings = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in timings.items()}
        finished = now()
        ended = run.manifest.with_last_session(finished=finished, timings=timings)  # its chunks were counted one by one
        run.save(complete=True, finished=finished, execution=executor.describe(), timings=timings,
                 sessions=ended.sessions, outputs=output_checksums(out, output_names(heatmaps)),
                 compile_cache={"folder": str(compile_cache.enabled_dir()) if compile_cache.enabled_dir() else None,
                                "programs_loaded": cache["hits"] - cache0["hits"],
                                "programs_written": cache["writes"] - cache0["writes"]},
                 report=None)  # the page of an earlier session no longer describes this folder
        page = None
        if o.report:
            say(f"writing {REPORT}")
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
