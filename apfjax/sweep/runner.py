"""Running a sweep into a folder: chunk by chunk, resumable, then the tables and heatmaps.

Folder layout (SPEC section 4): ``results.parquet``, ``summary.csv``, ``heatmaps/``,
``trajectories.rrd``, ``sweep.toml`` (the resolved sweep), ``manifest.json`` (versions,
devices, timings, which chunks are done), and ``chunks/`` (one Parquet file per finished
chunk, kept so that ``--resume`` and other executors can pick up where a run stopped).
Every file is written to a temporary name and renamed, so an interrupted run never
leaves a half-written file under a final name.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import pyarrow.parquet as pq

from apfjax.errors import InputError
from apfjax.files import atomic_write
from apfjax.sweep import chunks as chunking
from apfjax.sweep import outputs
from apfjax.sweep.spec import SweepSpec

MANIFEST = "manifest.json"
OWNED = ("chunks", "heatmaps", "results.parquet", "summary.csv", "trajectories.rrd", "sweep.toml", MANIFEST)


class SweepError(RuntimeError):
    """A sweep that could not finish for a reason other than bad input (non-finite
    numbers in a chunk, say). The message is one line."""


@dataclasses.dataclass
class SweepOutcome:
    out: Path
    summary: list[dict]
    results: Path
    summary_csv: Path
    heatmaps: list[Path]
    recording: Path | None
    manifest: dict


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _write_json(path: Path, data: dict) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n")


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


def prepare_folder(out: Path, *, resume: bool, force: bool, fingerprint: str) -> dict | None:
    """Check ``out`` before anything is written. Returns the manifest to resume from, or
    None for a fresh start (after clearing a previous sweep when ``force``)."""
    manifest_path = out / MANIFEST
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", source=str(out), field="--out")
    if not out.exists() or not any(out.iterdir()):
        return None
    if not manifest_path.exists():
        raise InputError("is not empty and holds no apfjax sweep; choose another --out", source=str(out), field="--out")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError):
        manifest = None
    if force:
        for name in OWNED:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        return None
    if manifest is None:
        raise InputError("manifest.json is unreadable; rerun with --force to start over", source=str(out), field="--out")
    if manifest.get("complete") and not resume:
        raise InputError("holds a finished sweep; use --force to overwrite it", source=str(out), field="--out")
    if not resume:
        raise InputError("holds an unfinished sweep; use --resume to continue it or --force to start over", source=str(out), field="--out")
    if manifest.get("fingerprint") != fingerprint:
        raise InputError("holds a different sweep (sweep file, scenario files or dtype changed); use --force to start over", source=str(out), field="--resume")
    return manifest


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
) -> SweepOutcome:
    """Run ``spec`` into folder ``out`` and write every output.

    resume: continue the unfinished sweep in ``out`` (same sweep, same chunking).
    force: overwrite a previous sweep in ``out``. dtype: override the file's dtype.
    chunk_runs: runs per chunk (default: what ``memory_mb`` of working memory holds).
    record: ``record(out, spec, scenarios, summary_rows, heatmap_paths) -> Path | None`` writes the
    Rerun recording (see :mod:`apfjax.recording`). executor: where chunks run
    (:mod:`apfjax.sweep.executors`; default this process). Raises :class:`InputError` for bad
    input before writing anything, :class:`SweepError` if a chunk comes out non-finite.
    """
    t_start = time.perf_counter()
    out = Path(out)
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if dtype is not None:
        spec = dataclasses.replace(spec, dtype=dtype)
    t = time.perf_counter()
    scenarios = spec.load_scenarios()
    scenarios_s = time.perf_counter() - t
    K = max(next((a.values for a in spec.grid if a.name == "K"), (spec.grid_point(0)["K"],)))
    if chunk_runs is None:
        chunk_runs = chunking.default_chunk_runs(K, scenarios.capacity, memory_mb)
    if chunk_runs < 1:
        raise InputError(f"must be >= 1, got {chunk_runs}", source="command line", field="--chunk-size")
    plan = chunking.plan_chunks(spec, len(scenarios), chunk_runs)
    fingerprint = spec.fingerprint() + f":{spec.dtype}:{chunk_runs}"
    previous = prepare_folder(out, resume=resume, force=force, fingerprint=fingerprint)

    chunk_dir = out / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    chunk_path = lambda c: chunk_dir / f"chunk-{c.index:06d}.parquet"  # noqa: E731
    done = set(previous["chunks"]["done"]) if previous else set()
    done = {i for i in done if i < len(plan) and chunk_path(plan.chunks[i]).exists()}
    manifest = {
        "sweep": spec.name,
        "fingerprint": fingerprint,
        "complete": False,
        "started": previous.get("started") if previous else _now(),
        "versions": _versions(),
        "devices": _devices(),
        "dtype": spec.dtype,
        "scenarios": len(scenarios),
        "grid_points": spec.grid_size,
        "runs": spec.grid_size * len(scenarios),
        "max_steps": spec.max_steps,
        "chunks": {"total": len(plan), "runs_per_chunk": chunk_runs, "shape": list(plan.chunks[0].shape), "done": sorted(done)},
        "timings": {},
    }
    _write_json(out / MANIFEST, manifest)
    if done:
        log(f"resuming: {len(done)} of {len(plan)} chunks already done")

    from apfjax.sweep.executors import LocalExecutor

    executor = executor or LocalExecutor()
    total_runs = sum(c.runs for c in plan.chunks)
    done_runs = sum(plan.chunks[i].runs for i in done)
    write_s = 0.0
    from tqdm import tqdm

    bar = tqdm(total=total_runs, initial=done_runs, unit="run", unit_scale=True, disable=not progress,
               desc=spec.name, dynamic_ncols=True, file=sys.stderr, smoothing=0.1)
    pending = [c for c in plan.chunks if c.index not in done]
    try:
        for chunk, metrics in executor.run(spec, scenarios, pending):
            bad = chunking.non_finite(metrics)
            if bad:
                raise SweepError(
                    f"chunk {chunk.index} (grid points {chunk.grid[0]}..{chunk.grid[1] - 1}, scenarios "
                    f"{chunk.scenarios[0]}..{chunk.scenarios[1] - 1}) gave non-finite {bad}; it was not written"
                )
            t = time.perf_counter()
            table = chunking.metrics_table(metrics)
            with atomic_write(chunk_path(chunk)) as tmp:
                pq.write_table(table, tmp)
            done.add(chunk.index)
            manifest["chunks"]["done"] = sorted(done)
            manifest["timings"] = {"compile_s": executor.compile_s, "kernel_s": executor.kernel_s}
            _write_json(out / MANIFEST, manifest)
            write_s += time.perf_counter() - t
            bar.update(chunk.runs)
    finally:
        bar.close()
        executor.close()

    t = time.perf_counter()
    results = out / "results.parquet"
    outputs.write_results(results, (pq.read_table(chunk_path(c)) for c in plan.chunks), spec, scenarios)
    rows = outputs.summarise(results, spec)
    summary_csv = out / "summary.csv"
    outputs.write_summary(summary_csv, rows)
    from apfjax.plots import write_heatmaps

    axes = [(a.name, a.values) for a in spec.grid]
    heatmaps = write_heatmaps(out / "heatmaps", rows, axes, spec.heatmap_x, spec.heatmap_y, spec.params, spec.name)
    tables_s = time.perf_counter() - t
    t = time.perf_counter()
    recording = record(out, spec, scenarios, rows, heatmaps) if record else None
    record_s = time.perf_counter() - t
    import tomli_w

    with atomic_write(out / "sweep.toml") as tmp:
        tmp.write_text(f"# resolved from {Path(spec.path).name} by apfjax\n" + tomli_w.dumps(spec.resolved()))
    manifest.update(complete=True, finished=_now(), execution=executor.describe())
    manifest["timings"] = {
        "scenarios_s": round(scenarios_s, 4),
        "compile_s": round(executor.compile_s, 4),
        "kernel_s": round(executor.kernel_s, 4),
        "chunk_write_s": round(write_s, 4),
        "tables_and_heatmaps_s": round(tables_s, 4),
        "recording_s": round(record_s, 4),
        "total_s": round(time.perf_counter() - t_start, 4),
        "runs_computed": total_runs - done_runs,
    }
    _write_json(out / MANIFEST, manifest)
    return SweepOutcome(out, rows, results, summary_csv, heatmaps, recording, manifest)
