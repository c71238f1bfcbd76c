"""How a sweep runs: :class:`SweepOptions`, and the two parts it plugs in, declared as
protocols: an :class:`Executor` (where the chunks run) and a :class:`Recorder` (the Rerun
recording of a sweep).

``run_sweep``, ``prepare_sweep`` and ``dry_run`` all take one ``SweepOptions``; the
command line builds it once from its flags.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol, runtime_checkable

from apfjax import limits as sizing
from apfjax.errors import InputError, short
from apfjax.limits import Limits
from apfjax.plots import FORMATS as FIGURE_FORMATS
from apfjax.sweep.chunks import DEFAULT_MEMORY_MB

__all__ = ["Executor", "Recorder", "SweepOptions"]


@runtime_checkable
class Executor(Protocol):
    """Where a sweep's chunks run (:mod:`apfjax.sweep.executors`).

    ``run`` yields ``(chunk, metrics)`` as chunks finish, in any order; ``metrics``:
    {name: (G_c, S_c) array} of the chunk's runs. ``compile_s`` / ``kernel_s``: seconds
    spent so far compiling and running. ``describe`` says where it ran (manifest
    ``execution``); ``close`` frees what it holds."""

    compile_s: float
    kernel_s: float

    def run(self, spec, scenarios, pending: Iterable) -> Iterator: ...

    def describe(self) -> dict: ...

    def close(self) -> None: ...


@runtime_checkable
class Recorder(Protocol):
    """The Rerun recording of a sweep (:func:`apfjax.recording.sweep_recorder`).

    ``logged_runs(G, S)`` sizes it before anything runs; ``prepare()`` starts what it can
    while the chunks run; ``collect(metrics)`` sees each chunk's metrics (with the
    trajectories its kernel kept); calling it, ``(out, spec, scenarios, rows, heatmaps,
    reference=...)``, writes the recording and returns its path (or None)."""

    def logged_runs(self, grid_points: int, scenarios: int) -> int: ...

    def prepare(self) -> None: ...

    def collect(self, metrics: dict) -> None: ...

    def __call__(self, out: Path, spec, scenarios, rows: list, heatmaps: Callable, *, reference=None) -> Path | None: ...


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


@dataclasses.dataclass(frozen=True)
class SweepOptions:
    """How to run a sweep into its out folder.

    resume: continue the unfinished sweep there (same sweep and dtype; its chunk size is
    taken from the folder unless ``chunk_runs`` is given, which must then match).
    force: replace a previous sweep there (only the files it wrote are removed).
    dtype: override the sweep file's dtype ("float32" or "float64").
    chunk_runs: runs per chunk (default: what ``memory_mb`` of working memory holds).
    progress: show a progress bar. log: where messages go (default standard error).
    recorder: writes the Rerun recording (:class:`Recorder`; None: no recording).
    executor: where chunks run (:class:`Executor`; None: this process).
    limits: what the sweep may cost (:class:`apfjax.limits.Limits`).
    figure_format, dpi: the heatmaps' format ("png", "svg" or "pdf"; the recording shows
    PNG heatmaps only) and resolution.
    report: write ``report.html`` at the end (a complete folder whose report is missing or
    changed gets it written again).
    """

    resume: bool = False
    force: bool = False
    dtype: str | None = None
    chunk_runs: int | None = None
    memory_mb: float = DEFAULT_MEMORY_MB
    progress: bool = True
    log: Callable[[str], None] = _stderr
    recorder: Recorder | None = None
    executor: Executor | None = None
    limits: Limits = sizing.DEFAULT
    figure_format: str = "png"
    dpi: int = 200
    report: bool = True

    def checked(self) -> SweepOptions:
        """These options, or InputError naming the first impossible one."""
        if self.dtype not in (None, "float32", "float64"):
            raise InputError(f"must be 'float32' or 'float64', got {short(self.dtype)}", field="dtype")
        if self.figure_format not in FIGURE_FORMATS:
            raise InputError(f"must be one of {', '.join(FIGURE_FORMATS)}, got {short(self.figure_format)}", field="figure_format")
        if isinstance(self.dpi, bool) or not isinstance(self.dpi, int) or not 10 <= self.dpi <= 2000:
            raise InputError(f"must be an integer in [10, 2000], got {short(self.dpi)}", field="dpi")
        if self.chunk_runs is not None and (isinstance(self.chunk_runs, bool) or not isinstance(self.chunk_runs, int)
                                            or self.chunk_runs < 1):
            raise InputError(f"must be an integer >= 1, got {short(self.chunk_runs)}", field="chunk_runs")
        if self.resume and self.force:
            raise InputError("resume and force exclude each other", field="resume")
        if self.recorder is not None and not isinstance(self.recorder, Recorder):
            raise InputError(f"must be a recorder (apfjax.recording.sweep_recorder(N)), got {short(self.recorder)}",
                             field="recorder")
        if self.executor is not None and not isinstance(self.executor, Executor):
            raise InputError(f"must be an executor (apfjax.sweep.executors), got {short(self.executor)}", field="executor")
        return self
