"""Drawing a sweep's heatmaps in worker processes, while the sweep process writes its
other outputs (the recording above all): :class:`HeatmapWorkers`.

The workers are started (``python -m apfjax.sweep.figures``) when the sweep starts; while
the chunks run they import matplotlib and lay out the figures of the rate maps (whose
scale is fixed, and whose titles need only the runs per cell,
:func:`apfjax.sweep.outputs.expected_rows`), so that once the summary exists each map is
drawn onto a figure already laid out (:class:`apfjax.plots.Painter`). Each worker draws
whole groups of maps of one layout. A worker writes its
files as every apfjax file is written (a temporary renamed into place). It ends with the
sweep process: on Ctrl-C or SIGTERM the sweep process ends its workers first (each
removes its temporaries, quietly) and then itself; a worker whose sweep process is gone
(killed) ends within a fraction of a second.
Where worker processes cannot be started, the maps are drawn in the sweep process.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from apfjax import plots

WORKERS = 2
_PARENT_POLL_S = 0.2


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(_PARENT_POLL_S)
        if os.getppid() != parent:  # the sweep process is gone
            from apfjax import files

            files.remove_live_temporaries()
            os._exit(1)


def _send(stream, obj) -> None:
    data = pickle.dumps(obj)
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


def _receive(stream):
    head = stream.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    return pickle.loads(stream.read(n))


def worker_main() -> None:
    """A worker process (``python -m apfjax.sweep.figures``): draws the jobs its parent
    sends on standard input, answers each on standard output; ends at end of input."""
    from apfjax import interrupts

    interrupts.set_message(None)  # Ctrl-C reaches the whole process group: end quietly
    interrupts.install()
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True, name="apfjax-parent-watch").start()
    import matplotlib.figure  # noqa: F401  (imported now, while the sweep computes)

    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # standard output carries the answers only
    try:
        _serve(stdin, stdout)
    except (BrokenPipeError, EOFError, OSError, pickle.UnpicklingError):  # the sweep process is gone: end quietly
        from apfjax import files

        files.remove_live_temporaries()
        os._exit(0)


def _serve(stdin, stdout) -> None:
    painter = plots.Painter()
    while (job := _receive(stdin)) is not None:
        kind, args = job
        if kind == "prepare":  # no answer: a layout that fails now is made again when drawn
            rows, maps, fixed, title, dpi = args
            try:
                painter.prepare(rows, maps, fixed, title, dpi=dpi)
            except Exception:  # noqa: BLE001
                painter = plots.Painter()
            continue
        folder, rows, maps, fixed, title, fmt, dpi = args
        try:
            result = ("ok", [str(p) for p in painter.write(Path(folder), rows, maps, fixed, title, fmt=fmt, dpi=dpi)])
        except Exception as exc:  # noqa: BLE001 (handed to the sweep process, which raises it)
            result = ("error", exc)
        _send(stdout, result)


def split(maps: list, parts: int) -> list[list]:
    """``maps`` in at most ``parts`` lists of about equal length, in order (maps of one
    layout are neighbours in it, so each list holds few layouts, each laid out once)."""
    parts = max(1, min(parts, len(maps)))
    bounds = [round(i * len(maps) / parts) for i in range(parts + 1)]
    return [maps[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


class HeatmapWorkers:
    """Up to WORKERS worker processes that draw heatmaps; use as a context manager
    (the workers are stopped when it exits, whatever happened). Plain child processes
    talking over pipes (no multiprocessing machinery, which leaves semaphores to warn
    about when the sweep process ends at once on an interrupt)."""

    def __init__(self, workers: int = WORKERS):
        from apfjax import interrupts

        self.procs: list = []
        try:
            for _ in range(workers):
                proc = subprocess.Popen([sys.executable, "-m", "apfjax.sweep.figures"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE)
                self.procs.append(proc)
                interrupts.add_child(proc)  # ended before this process ends on Ctrl-C or SIGTERM
        except OSError:
            self.close()  # drawn in this process

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self) -> None:
        from apfjax import interrupts

        for proc in self.procs:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        for proc in self.procs:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            with contextlib.suppress(OSError):
                proc.stdout.close()
            interrupts.remove_child(proc)
        self.procs = []

    def prepare(self, rows: list[dict], maps: list, fixed: dict, title: str, *, fmt: str, dpi: int) -> None:
        """Have the workers lay out the figures of ``maps`` now (:meth:`apfjax.plots.Painter.prepare`;
        ``rows``: the runs per cell, before any value exists), each those it will draw."""
        if fmt != "png" or not self.procs or len(maps) < 2:
            return
        for proc, part in zip(self.procs, split(maps, len(self.procs))):
            with contextlib.suppress(OSError):
                _send(proc.stdin, ("prepare", (rows, part, fixed, title, dpi)))

    def draw(self, folder: Path, rows: list[dict], maps: list, fixed: dict, title: str, *, fmt: str, dpi: int):
        """Start drawing ``maps``; returns a function that waits for them and returns
        their paths in ``maps``' order (raising what a worker raised, an OutputError
        for a file it could not write)."""
        folder.mkdir(parents=True, exist_ok=True)
        parts = split(maps, len(self.procs)) if self.procs and len(maps) > 1 else []
        if not parts:
            paths = plots.write_heatmaps(folder, rows, maps, fixed, title, fmt=fmt, dpi=dpi)
            return lambda: paths
        busy = []
        for proc, part in zip(self.procs, parts):
            try:
                _send(proc.stdin, ("draw", (str(folder), rows, part, fixed, title, fmt, dpi)))
                busy.append((proc, part))
            except OSError:  # a worker that is gone: its maps are drawn here
                busy.append((None, part))
        done: list = []

        def wait() -> list[Path]:
            if not done:
                drawn = {}
                for proc, part in busy:
                    answer = _receive(proc.stdout) if proc is not None else None
                    if answer is None:  # no worker, or it died: draw its maps here
                        paths = plots.write_heatmaps(folder, rows, part, fixed, title, fmt=fmt, dpi=dpi)
                    elif answer[0] == "error":
                        raise answer[1]
                    else:
                        paths = answer[1]
                    drawn.update({Path(p).name: Path(p) for p in paths})
                done.append([drawn[m.name(fmt)] for m in maps])
            return done[0]

        return wait


if __name__ == "__main__":
    worker_main()
