"""The *open* phase of a sweep: the folder locked, its ownership and state decided
(new, ``--resume`` or ``--force``), and the write-ahead manifest that lists every file
before it is written.
"""

from __future__ import annotations

import datetime
import platform
from pathlib import Path
from typing import Callable

from apfjax.errors import InputError
from apfjax.files import make_folder, sha256_file
from apfjax.manifest import Chunks, Manifest
from apfjax.report.build import REPORT, REPORT_ADVICE
from apfjax.run_folder import CHUNK_PATTERN, LOCK, MANIFEST, RunFolder
from apfjax.scenarios import Scenarios
from apfjax.sweep import chunks as chunking
from apfjax.sweep import reference as stored_reference
from apfjax.sweep.spec import SweepSpec

OUTPUT_FILES = ("sweep.toml", "results.parquet", "summary.csv", "trajectories.rrd")

__all__ = ["OUTPUT_FILES", "check_folder", "chunk_table", "new_manifest", "now", "open_folder", "output_checksums", "output_names", "stale_outputs",
           "verified_done"]


def now() -> str:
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
    files = [MANIFEST, LOCK, stored_reference.FILE, *output_names(heatmaps)]
    if previous:  # keep claiming what an earlier session listed (a resumed sweep writes the same names)
        files = list(dict.fromkeys([*previous.files, *files]))
    return Manifest(
        sweep=spec.name, fingerprint=fingerprint, dtype=spec.dtype, complete=False,
        started=(previous.started or now()) if previous else now(),
        versions=_versions(), devices=tuple(_devices()),
        scenarios=len(scenarios), grid_points=spec.grid_size, runs=spec.grid_size * len(scenarios), max_steps=spec.max_steps,
        files=tuple(files),
        chunks=Chunks(total=len(layout), chunk_size=layout.chunk_runs, runs_per_chunk=max(c.runs for c in layout.chunks),
                      shape=tuple(layout.chunks[0].shape), file_pattern=CHUNK_PATTERN),
        sessions=previous.sessions if previous else (),
        extra=previous.extra if previous else {},
    )


def verified_done(folder: RunFolder, previous: Manifest | None, layout: chunking.ChunkLayout, log,
                  max_steps: int | None = None) -> dict:
    """{index: ChunkEntry} of the previous session's chunks whose files are intact
    (checksum, range, and rows that are exactly the chunk's runs with values a run can
    take, :func:`chunk_table`); a chunk that fails is said and computed again, never used."""
    if not previous:
        return {}
    good = {}
    for rec in previous.chunks.done:
        chunk = layout.chunks[rec.index] if rec.index < len(layout) else None
        if chunk is None or rec.grid != chunk.grid or rec.scenarios != chunk.scenarios or rec.rows != chunk.runs:
            log(f"chunk {rec.index}: its record does not match this sweep's chunks; computing it again")
            continue
        data = folder.verify_chunk(rec)
        if data is None:
            log(f"chunk {rec.index}: {rec.file} is missing or changed since it was written (checksum); computing it again")
            continue
        table = chunk_table(data, chunk, folder.path / rec.file, max_steps)
        if isinstance(table, str):
            log(f"chunk {rec.index}: {rec.file} {table}; computing it again")
        else:
            good[rec.index] = rec
    return good


def chunk_table(data: bytes, chunk: chunking.Chunk, path: Path, max_steps: int | None):
    """The table of a chunk file's (verified) bytes when it holds exactly ``chunk``'s runs
    in order, with values a run can take (:func:`apfjax.results_check.check_metric_values`);
    otherwise a string saying what is wrong."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from apfjax.results_check import check_metric_values

    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowException, OSError):
        return "cannot be read as Parquet"
    if table.num_rows != chunk.runs or not {"grid_index", "scenario_index"} <= set(table.column_names):
        return f"holds {table.num_rows:,} rows, not the chunk's {chunk.runs:,} runs"
    ng, ns = chunk.grid[1] - chunk.grid[0], chunk.scenarios[1] - chunk.scenarios[0]
    if not (np.array_equal(table.column("grid_index").to_numpy(), np.repeat(np.arange(*chunk.grid), ns))
            and np.array_equal(table.column("scenario_index").to_numpy(), np.tile(np.arange(*chunk.scenarios), ng))):
        return "does not hold the chunk's (grid point, scenario) pairs in order"
    missing = [name for name in chunking.METRIC_TYPES if name not in table.column_names]
    if missing:
        return f"has no column {missing[0]}"
    try:
        check_metric_values(table, path, max_steps)
    except InputError as exc:
        return f"holds values no run can take ({exc.field}: {exc.detail.split(';')[0]})"
    return table


def output_names(heatmaps: list[str]) -> list[str]:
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

