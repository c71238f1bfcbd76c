"""Running a sweep into a folder: chunk by chunk, resumable, then the tables and heatmaps.

Folder layout: ``results.parquet``, ``summary.csv``, ``heatmaps/``, ``trajectories.rrd``,
``reference.parquet`` (the shortest-path reference of every scenario),
``sweep.toml`` (the resolved sweep), ``manifest.json`` (format marker, versions,
devices, timings, the files apfjax writes here, every finished chunk with its checksum),
``chunks/`` (one Parquet file per finished chunk, kept so that ``--resume`` and other
executors pick up where a run stopped) and ``.apfjax.lock``.

The phases, each a function: :func:`size_sweep` (refuse what is too large or what the
dtype cannot compute, before anything is written), :func:`open_folder` (lock, ownership,
``--force`` / ``--resume``, the write-ahead manifest), :func:`run_chunks` (compute and
record the missing chunks), :func:`write_outputs` (verified chunks into the tables,
heatmaps, recording and resolved sweep).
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
from apfjax.errors import InputError, SweepError, short
from apfjax.files import atomic_write, make_folder, sha256_bytes, sha256_file, write_bytes
from apfjax.limits import Limits
from apfjax.params import NUMERIC_FIELDS
from apfjax.report import assets as report_assets
from apfjax.report.build import REPORT, check_report_is_ours, write_report
from apfjax.scenarios import Scenarios
from apfjax.sweep import chunks as chunking
from apfjax.sweep import folder as runfolder
from apfjax.sweep import outputs
from apfjax.sweep import reference as stored_reference
from apfjax.sweep.folder import FolderLock, chunk_file
from apfjax.sweep.spec import SweepSpec

MANIFEST = runfolder.MANIFEST
OUTPUT_FILES = ("sweep.toml", "results.parquet", "summary.csv", "trajectories.rrd")

__all__ = ["SweepError", "SweepOutcome", "run_sweep"]


@dataclasses.dataclass
class SweepOutcome:
    out: Path
    summary: list[dict]
    results: Path
    summary_csv: Path
    heatmaps: list[Path]
    recording: Path | None
    manifest: dict
    computed: bool = True  # False when a resumed folder was complete and nothing was done
    report: Path | None = None  # report.html, when written or already there


@dataclasses.dataclass
class SweepRun:
    """What the phases share: the sweep, its scenarios and chunk plan, the folder."""

    spec: SweepSpec
    scenarios: Scenarios
    plan: chunking.ChunkLayout
    out: Path
    manifest: dict
    done: dict  # chunk index -> record {index, sha256, rows, grid, scenarios}
    log: Callable[[str], None]
    figure_format: str = "png"
    dpi: int = 200
    reference: object = None  # apfjax.tangent_graph.ShortestPaths of the scenarios
    sources: np.ndarray | None = None  # (S,) each scenario's source label
    reference_job: object = None  # the _Background computing ``reference`` while the chunks run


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
    dtype cannot compute faithfully; else its chunk plan."""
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
    plan = chunking.layout_chunks(spec, len(scenarios), chunk_runs)
    if sizing._over(len(plan), limits.chunks):
        raise InputError(f"{chunk_runs:,} runs per chunk make {len(plan):,} chunks, above the limit {limits.chunks:,}; "
                         f"use larger chunks ({sizing.LIFT})", source=source, field="chunk size")
    return plan


# ----------------------------------------------------------------------------- folder


def check_folder(out: Path, manifest: dict, *, resume: bool, force: bool, fingerprint: str, dtype: str,
                 chunk_runs: int | None, report: bool = False) -> None:
    """Refuse (InputError) to start in a folder holding the apfjax sweep ``manifest``
    unless ``force``, or ``resume`` of the same sweep in the same dtype and chunk size;
    with ``report``, also a folder whose report.html apfjax did not write."""
    if report:
        check_report_is_ours(out, manifest)
    if force:
        return
    if not resume:
        if manifest["complete"]:
            raise InputError("holds a finished sweep; use force=True to overwrite it", source=str(out), field="out")
        raise InputError("holds an unfinished sweep; use resume=True to continue it or force=True to start over",
                         source=str(out), field="out")
    if manifest["fingerprint"] != fingerprint:
        raise InputError("holds a different sweep (sweep file or scenario files changed); use force=True to start over",
                         source=str(out), field="resume")
    if manifest["dtype"] != dtype:
        raise InputError(f"the sweep there runs in {manifest['dtype']}; resume it in the same dtype"
                         + (" (dtype='float64')" if manifest["dtype"] == "float64" else " (dtype='float32')"), source=str(out),
                         field="resume")
    started = manifest["chunks"]["chunk_size"]
    if chunk_runs is not None and chunk_runs != started:
        raise InputError(f"the sweep there was started with {started:,} runs per chunk, not {chunk_runs:,}; resume it "
                         f"with the same chunk size (chunk_runs={started}, or leave chunk_runs and memory_mb out)",
                         source=str(out), field="chunk_runs")


def inspect_folder(out: Path) -> dict | None:
    """Check ``out`` before anything is written: the manifest of the apfjax sweep there,
    None for an empty or new folder. A folder that is not apfjax's is refused."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", source=str(out), field="out")
    if not out.exists() or runfolder.is_empty_for_us(out):
        return None
    for name in runfolder.FOLDERS:  # never write, nor remove, through a link to somewhere else
        sub = out / name
        if sub.is_symlink() or (sub.exists() and not sub.is_dir()):
            raise InputError(f"{name} is a symbolic link or not a folder; apfjax writes only into folders it made",
                             source=str(out), field="out")
    manifest = runfolder.read_manifest(out)
    if manifest is None:
        raise InputError("is not empty and holds no apfjax sweep; choose another out folder", source=str(out), field="out")
    return manifest


def open_folder(out: Path, *, resume: bool, force: bool, fingerprint: str, dtype: str, chunk_runs: int | None,
                log: Callable[[str], None], report: bool = False) -> tuple[FolderLock, dict | None]:
    """Lock ``out`` and decide how to start (the caller has already refused, with
    :func:`inspect_folder` and :func:`check_folder`, what it could before the lock).
    Returns (the lock, the manifest to resume from or None for a fresh start). With
    ``force`` the previous sweep's own files are removed (and nothing else)."""
    make_folder(out)
    lock = FolderLock(out)
    try:
        previous = inspect_folder(out)  # again, under the lock: another process may have written it
        if previous is None:
            return lock, None
        check_folder(out, previous, resume=resume, force=force, fingerprint=fingerprint, dtype=dtype, chunk_runs=chunk_runs,
                     report=report)
        if force:
            n = runfolder.remove_owned(out, previous)
            if n:
                log(f"force: removed the {n} files of the previous sweep in {out} (nothing else)")
            return lock, None
        runfolder.remove_stale_temporaries(out, previous)  # a killed process's half-written files
        return lock, previous
    except BaseException:
        lock.release()
        raise


def new_manifest(spec: SweepSpec, scenarios: Scenarios, plan: chunking.ChunkLayout, fingerprint: str,
                 previous: dict | None, heatmaps: list[str]) -> dict:
    """The write-ahead manifest: everything apfjax will write here is listed before it is."""
    files = [MANIFEST, runfolder.LOCK, stored_reference.FILE, *_output_names(heatmaps)]
    if previous:  # keep claiming what an earlier session listed (a resumed sweep writes the same names)
        files = list(dict.fromkeys([*previous["files"], *files]))
    return {
        "format": runfolder.FORMAT,
        "format_version": runfolder.FORMAT_VERSION,
        "sweep": spec.name,
        "fingerprint": fingerprint,
        "dtype": spec.dtype,
        "complete": False,
        "started": previous.get("started", _now()) if previous else _now(),
        "versions": _versions(),
        "devices": _devices(),
        "scenarios": len(scenarios),
        "grid_points": spec.grid_size,
        "runs": spec.grid_size * len(scenarios),
        "max_steps": spec.max_steps,
        "files": files,
        "chunks": {"total": len(plan), "chunk_size": plan.chunk_runs, "runs_per_chunk": max(c.runs for c in plan.chunks),
                   "shape": list(plan.chunks[0].shape), "file_pattern": runfolder.CHUNK_PATTERN, "done": []},
        "sessions": list(previous.get("sessions", [])) if previous else [],
        "outputs": {},
        "timings": {},
    }


def verified_done(run_out: Path, previous: dict | None, plan: chunking.ChunkLayout, log) -> dict:
    """The previous session's chunk records whose files are intact (checksum, range); a
    chunk that fails is said and computed again, never used."""
    if not previous:
        return {}
    good = {}
    for rec in previous["chunks"]["done"]:
        chunk = plan.chunks[rec["index"]] if rec["index"] < len(plan) else None
        if chunk is None or tuple(rec["grid"]) != chunk.grid or tuple(rec["scenarios"]) != chunk.scenarios:
            log(f"chunk {rec['index']}: its record does not match this sweep's chunk plan; computing it again")
        elif runfolder.verify_chunk(run_out, rec) is None:
            log(f"chunk {rec['index']}: {chunk_file(rec['index'])} is missing or changed since it was written "
                "(checksum); computing it again")
        else:
            good[rec["index"]] = rec
    return good


def _output_names(heatmaps: list[str]) -> list[str]:
    """The outputs of a finished sweep, relative to its folder (``heatmaps``: file names)."""
    return [*OUTPUT_FILES, *(f"heatmaps/{h}" for h in heatmaps)]


def output_checksums(out: Path, names: list[str]) -> dict:
    """{name: SHA-256} of the outputs of ``names`` that exist."""
    return {n: sha256_file(out / n) for n in names if (out / n).is_file()}


def _report_intact(out: Path, manifest: dict) -> bool:
    """Whether ``out/report.html`` is the page the manifest records (``report``)."""
    recorded = (manifest.get("report") or {}).get("sha256")
    return bool(recorded) and (out / "report.html").is_file() and sha256_file(out / "report.html") == recorded


def stale_outputs(out: Path, manifest: dict) -> list[str]:
    """The outputs of a finished sweep that are missing or differ from their checksum."""
    recorded = dict(manifest.get("outputs") or {})
    if not recorded:
        return ["the outputs (no checksums recorded)"]
    recorded[stored_reference.FILE] = (manifest.get("reference") or {}).get("sha256")
    return [n for n, sha in recorded.items() if not (out / n).is_file() or sha256_file(out / n) != sha]


def reference_for(out: Path, previous: dict | None, scenarios: Scenarios, log: Callable[[str], None]) -> tuple:
    """The scenarios' shortest-path reference and its manifest record: read back from an
    earlier session's ``reference.parquet`` when its checksum holds, else computed and
    written (before any chunk runs)."""
    from apfjax.tangent_graph import shortest_paths

    record = (previous or {}).get("reference")
    reference = stored_reference.read(out, record, scenarios) if record else None
    if reference is None:
        if record:
            log(f"{stored_reference.FILE} is missing or changed since it was written (checksum); computing it again")
        reference = shortest_paths(scenarios)
        record = stored_reference.write(out, reference, scenarios)
    return reference, record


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


def _record(out: Path, manifest: dict, done: dict) -> None:
    manifest["chunks"]["done"] = [done[i] for i in sorted(done)]
    runfolder.write_manifest(out, manifest)


# ----------------------------------------------------------------------------- chunks


def run_chunks(run: SweepRun, executor, progress: bool, record=None) -> dict:
    """Compute every chunk not yet done; each is written, checksummed and recorded in the
    manifest before the next one is, and handed to ``record.collect`` (when the record
    hook has one) for the trajectories its kernel kept. Returns timings."""
    from tqdm import tqdm

    plan, out, done, manifest = run.plan, run.out, run.done, run.manifest
    total_runs = sum(c.runs for c in plan.chunks)
    done_runs = sum(plan.chunks[i].runs for i in done)
    pending = [c for c in plan.chunks if c.index not in done]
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
            done[chunk.index] = {"index": chunk.index, "sha256": sha256_bytes(data), "rows": chunk.runs,
                                 "grid": list(chunk.grid), "scenarios": list(chunk.scenarios)}
            manifest["timings"] = {"compile_s": executor.compile_s, "kernel_s": executor.kernel_s}
            manifest["sessions"][-1]["chunks_computed"] += 1
            job = run.reference_job
            if job is not None and job.succeeded() and manifest.get("reference") is None:  # kept, should the run stop now
                manifest["reference"] = job.result()[1]
            _record(out, manifest, done)
            write_s += time.perf_counter() - t
            if hasattr(record, "collect"):
                record.collect(metrics)
            bar.update(chunk.runs)
    finally:
        bar.close()
        executor.close()
    return {"chunk_write_s": write_s, "runs_computed": total_runs - done_runs}


def read_chunk(out: Path, chunk: chunking.Chunk, record: dict) -> pa.Table:
    """A finished chunk's table, verified: checksum, row count and exactly the chunk's
    (grid index, scenario index) pairs in order. SweepError if it changed on disk."""
    data = runfolder.verify_chunk(out, record)
    table = None
    if data is not None:
        try:
            table = pq.read_table(pa.BufferReader(data))
        except (pa.ArrowException, OSError):
            table = None
    if table is not None and table.num_rows == record["rows"] == chunk.runs:
        ng, ns = chunk.grid[1] - chunk.grid[0], chunk.scenarios[1] - chunk.scenarios[0]
        g = np.repeat(np.arange(*chunk.grid), ns)
        s = np.tile(np.arange(*chunk.scenarios), ng)
        if (np.array_equal(table.column("grid_index").to_numpy(), g)
                and np.array_equal(table.column("scenario_index").to_numpy(), s)):
            return table
    raise SweepError(f"chunk {chunk.index}: {chunk_file(chunk.index)} changed on disk during the run; "
                     "run again with resume=True to compute it again")


# ----------------------------------------------------------------------------- outputs


def write_outputs(run: SweepRun, record: Callable | None, figures=None) -> tuple:
    """results.parquet from the verified chunks, summary.csv, heatmaps, recording and the
    resolved sweep.toml. Returns (rows, heatmap paths, recording path, timings).
    ``figures``: :class:`apfjax.sweep.figures.HeatmapWorkers` that draw the heatmaps while
    this process writes the recording (None: drawn here, first)."""
    import tomli_w

    spec, out = run.spec, run.out
    t = time.perf_counter()
    results = out / "results.parquet"

    def tables():
        for chunk in run.plan.chunks:
            try:
                yield read_chunk(out, chunk, run.done[chunk.index])
            except SweepError:
                run.done.pop(chunk.index, None)
                _record(out, run.manifest, run.done)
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
    recording = record(out, spec, run.scenarios, rows, heatmaps, reference=run.reference) if record else None
    paths = heatmaps()
    figures_s = time.perf_counter() - t
    with atomic_write(out / "sweep.toml") as tmp:
        tmp.write_text(f"# resolved from {Path(spec.path).name} by apfjax\n" + tomli_w.dumps(spec.resolved()))
    return rows, paths, recording, {"tables_s": tables_s, "heatmaps_and_recording_s": figures_s}


# ----------------------------------------------------------------------------- the sweep


@dataclasses.dataclass
class PreparedSweep:
    """A sweep checked against its limits and its out folder, with its scenarios and
    chunk plan, before anything is written (:func:`prepare_sweep`)."""

    spec: SweepSpec  # max_steps resolved, dtype as it will run
    scenarios: Scenarios
    sources: np.ndarray  # (S,) each scenario's source label
    plan: chunking.ChunkLayout
    fingerprint: str
    previous: dict | None  # the manifest of the sweep already in the folder
    logged_runs: int
    scenarios_s: float


def prepare_sweep(spec: SweepSpec, out: Path, *, resume: bool = False, force: bool = False, dtype: str | None = None,
                  chunk_runs: int | None = None, memory_mb: float = chunking.DEFAULT_MEMORY_MB, record=None,
                  limits: Limits = sizing.DEFAULT, figure_format: str = "png", dpi: int = 200, report: bool = False) -> PreparedSweep:
    """Everything :func:`run_sweep` checks before it writes (arguments, limits, the out
    folder as it is now, the scenarios), and what follows from it; writes nothing, takes
    no lock. Raises :class:`InputError` as :func:`run_sweep` does."""
    out = Path(out)
    if dtype is not None:
        spec = dataclasses.replace(spec, dtype=dtype)
    if figure_format not in plots.FORMATS:
        raise InputError(f"must be one of {', '.join(plots.FORMATS)}, got {short(figure_format)}", field="figure_format")
    if not 10 <= dpi <= 2000:
        raise InputError(f"must be in [10, 2000], got {short(dpi)}", field="dpi")
    if chunk_runs is not None and chunk_runs < 1:
        raise InputError(f"must be >= 1, got {chunk_runs}", field="chunk_runs")
    check_sweep_shape(spec, limits)
    previous = inspect_folder(out)
    if resume and previous is not None:
        if dtype is None and previous["dtype"] != spec.dtype:
            spec = dataclasses.replace(spec, dtype=previous["dtype"])  # resume as it was started
    # The sweep as written (before max_steps is resolved, which follows from it); the dtype is checked on its own.
    fingerprint = dataclasses.replace(spec, dtype="float32").fingerprint()
    if previous is not None:  # refused before any scenario is generated and before the lock file is made
        check_folder(out, previous, resume=resume, force=force, fingerprint=fingerprint, dtype=spec.dtype, chunk_runs=chunk_runs,
                     report=report)
    t = time.perf_counter()
    scenarios, sources = spec.load_sources()
    spec = spec.with_max_steps(scenarios)
    scenarios_s = time.perf_counter() - t
    K = max(spec.values("K"))
    if chunk_runs is None:
        chunk_runs = (previous["chunks"]["chunk_size"] if resume and previous is not None
                      else chunking.default_chunk_runs(K, scenarios.capacity, memory_mb))
    logged = record.logged_runs(spec.grid_size, len(scenarios)) if hasattr(record, "logged_runs") else 0
    plan = size_sweep(spec, scenarios, chunk_runs, limits, logged)
    return PreparedSweep(spec, scenarios, sources, plan, fingerprint, previous, logged, scenarios_s)


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    dtype: str | None = None,
    chunk_runs: int | None = None,
    memory_mb: float = chunking.DEFAULT_MEMORY_MB,
    progress: bool = True,
    record: Callable | None = None,
    log: Callable[[str], None] | None = None,
    executor=None,
    limits: Limits = sizing.DEFAULT,
    figure_format: str = "png",
    dpi: int = 200,
    report: bool = True,
) -> SweepOutcome:
    """Run ``spec`` into folder ``out`` and write every output.

    resume: continue the unfinished sweep in ``out`` (same sweep and dtype; its chunk
    size is taken from the folder unless ``chunk_runs`` is given, which must then match).
    force: replace a previous sweep in ``out`` (only the files it wrote are removed).
    dtype: override the file's dtype. chunk_runs: runs per chunk (default: what
    ``memory_mb`` of working memory holds). record: ``record(out, spec, scenarios,
    summary_rows, heatmap_paths) -> Path | None`` writes the Rerun recording (see
    :mod:`apfjax.recording`); its ``logged_runs(G, S)``, if it has one, sizes the
    recording. executor: where chunks run (:mod:`apfjax.sweep.executors`; default this
    process). limits: what the sweep may cost (:class:`apfjax.limits.Limits`).
    figure_format, dpi: the heatmaps' format ("png", "svg" or "pdf"; the recording shows
    PNG heatmaps only) and resolution. report: write ``report.html`` at the end
    (:mod:`apfjax.report`); a complete folder whose report is missing or changed gets it
    written again.

    Raises :class:`InputError` for bad or too large input before writing anything,
    :class:`~apfjax.errors.OutputError` when a file cannot be written and
    :class:`SweepError` if a chunk comes out non-finite; a later ``resume`` completes.
    """
    t_start = time.perf_counter()
    out = Path(out)
    log = log or (lambda msg: print(msg, file=sys.stderr))
    ready = prepare_sweep(spec, out, resume=resume, force=force, dtype=dtype, chunk_runs=chunk_runs, memory_mb=memory_mb,
                          record=record, limits=limits, figure_format=figure_format, dpi=dpi, report=report)
    spec, scenarios, sources, plan, fingerprint = ready.spec, ready.scenarios, ready.sources, ready.plan, ready.fingerprint
    scenarios_s, asked = ready.scenarios_s, chunk_runs
    lock, previous = open_folder(out, resume=resume, force=force, fingerprint=fingerprint, dtype=spec.dtype,
                                 chunk_runs=asked, log=log, report=report)
    session = {"started": _now(), "resumed": previous is not None}
    bundling = report_assets.make_in_background() if report else None  # the page's scripts, made beside the chunks
    try:
        heatmaps = [m.name(figure_format) for m in spec.heatmaps()]
        done = verified_done(out, previous, plan, log)
        if previous is not None and previous["complete"] and len(done) == len(plan):
            stale = stale_outputs(out, previous)
            if not stale:
                page = _existing(out / REPORT)
                if report and not _report_intact(out, previous):
                    report_assets.finish_background(bundling)
                    log(f"{out}: the sweep is complete and every file checks out against the manifest; writing {REPORT}, "
                        "which is missing or changed")
                    page, _ = write_report(out, lock=False)
                    previous = runfolder.read_manifest(out)
                else:
                    log(f"{out}: the sweep is complete and every file checks out against the manifest; nothing to do")
                rows = outputs.summarise(out / "results.parquet", spec)
                return SweepOutcome(out, rows, out / "results.parquet", out / "summary.csv",
                                    [out / "heatmaps" / h for h in heatmaps], _existing(out / "trajectories.rrd"),
                                    previous, computed=False, report=page)
            log(f"{out}: {', '.join(stale)} changed or missing since the sweep finished; writing the outputs again")
        manifest = new_manifest(spec, scenarios, plan, fingerprint, previous, heatmaps)
        session.update(finished=None, chunks_computed=0)
        manifest["sessions"].append(session)  # recorded as it goes: an interrupted session stays in the history
        _record(out, manifest, done)
        if done:
            log(f"resuming: {len(done)} of {len(plan)} chunks already done")
        # The reference is computed (or read back) in a thread while the first chunk compiles (XLA leaves the
        # interpreter free then); it is joined, and recorded in the manifest, before the outputs are written.
        reference_job = _Background(reference_for, out, previous, scenarios, log)
        run = SweepRun(spec, scenarios, plan, out, manifest, done, log, figure_format, dpi, None, sources, reference_job)

        from apfjax import compile_cache
        from apfjax.sweep.executors import LocalExecutor
        from apfjax.sweep.figures import HeatmapWorkers

        executor = executor or LocalExecutor()
        cache0 = compile_cache.counts()
        if hasattr(record, "prepare"):
            record.prepare()
        with HeatmapWorkers() as figures:  # they start now and lay out the figures while the chunks run
            figures.prepare(outputs.expected_rows(spec, sources), spec.heatmaps(), spec.params, spec.name, fmt=figure_format, dpi=dpi)
            try:
                chunk_timings = run_chunks(run, executor, progress, record)
            finally:
                reference_job.wait()  # never leave it writing behind a stopped run
                if reference_job.succeeded() and manifest.get("reference") is None:
                    manifest["reference"] = reference_job.result()[1]
                    _record(out, manifest, done)
            run.reference, manifest["reference"] = reference_job.result()
            _record(out, manifest, done)
            rows, heatmap_paths, recording, output_timings = write_outputs(run, record, figures)
        cache = compile_cache.counts()
        manifest["compile_cache"] = {
            "folder": str(compile_cache.enabled_dir()) if compile_cache.enabled_dir() else None,
            "programs_loaded": cache["hits"] - cache0["hits"], "programs_written": cache["writes"] - cache0["writes"],
        }
        timings = {
            "scenarios_s": scenarios_s, "reference_s": reference_job.seconds, "compile_s": executor.compile_s, "kernel_s": executor.kernel_s,
            **chunk_timings, **output_timings, "total_s": time.perf_counter() - t_start,
        }
        timings = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in timings.items()}
        session.update(finished=_now(), timings=timings)  # chunks_computed was counted chunk by chunk
        manifest.update(complete=True, finished=session["finished"], execution=executor.describe(), timings=timings,
                        outputs=output_checksums(out, _output_names(heatmaps)))
        manifest.pop("report", None)  # the page of an earlier session no longer describes this folder
        _record(out, manifest, done)
        page = None
        if report:
            report_assets.finish_background(bundling)
            page, _ = write_report(out, lock=False)
            manifest = runfolder.read_manifest(out)
    finally:
        if bundling is not None and bundling.poll() is None:  # the sweep stopped early: the cache is only a cache
            bundling.kill()
            report_assets.finish_background(bundling)
        lock.release()
    return SweepOutcome(out, rows, out / "results.parquet", out / "summary.csv", heatmap_paths, recording, manifest,
                        computed=True, report=page)
