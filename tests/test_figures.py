"""Heatmaps drawn fast: one figure per layout (blitted PNGs) and worker processes, with
the same pictures as figures drawn one by one; and the rows the workers lay out from."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from PIL import Image

from apfjax import plots
from apfjax.errors import OutputError
from apfjax.sweep import outputs
from apfjax.sweep.figures import HeatmapWorkers, split
from apfjax.sweep.spec import load_sweep

pytestmark = pytest.mark.slow  # a sweep from the command line and worker processes: left out of the quick loop


@pytest.fixture(scope="module")
def small_summary(small_run):
    path, out, _ = small_run
    spec = load_sweep(path)
    return spec, outputs.summarise(out / "results.parquet", spec), out


def _pixels(path):
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def test_reused_figures_draw_what_fresh_ones_draw(small_summary, tmp_path):
    spec, rows, _ = small_summary
    maps = spec.heatmaps()
    painter = plots.Painter()
    assert painter.prepare(outputs.expected_rows(spec, spec.load_sources()[1]), maps, spec.params, spec.name) >= 1
    drawn = painter.write(tmp_path / "reused", rows, maps, spec.params, spec.name)
    assert len(drawn) == len(maps) and len(painter.drawn) < len(maps)  # layouts were shared
    for m, path in zip(maps, drawn):
        alone = plots.write_heatmaps(tmp_path / "alone", rows, [m], spec.params, spec.name)[0]
        a, b = _pixels(path), _pixels(alone)
        assert a.shape == b.shape, m.name()
        differ = np.abs(a - b).max(axis=2) > 0
        # the same picture; glyphs of the title may sit a pixel apart (its layout came from another map's title)
        if differ.mean() > 0.01:
            Image.fromarray(np.concatenate([a, b, differ[..., None] * np.full(3, 255)], axis=1).astype(np.uint8)).save(
                tmp_path / "diff.png")
        assert differ.mean() < 0.01, (m.name(), differ.mean(), str(tmp_path / "diff.png"))
        assert a.std() > 10  # not blank


def test_svg_from_a_reused_figure_holds_its_own_values(small_summary, tmp_path):
    spec, rows, _ = small_summary
    maps = spec.heatmaps()[:3]
    reused = plots.write_heatmaps(tmp_path / "r", rows, maps, spec.params, spec.name, fmt="svg")
    for m, path in zip(maps, reused):
        alone = plots.write_heatmaps(tmp_path / "a", rows, [m], spec.params, spec.name, fmt="svg")[0]
        assert path.read_text() == alone.read_text(), m.name("svg")


def test_workers_draw_the_same_files(small_summary, tmp_path):
    spec, rows, _ = small_summary
    maps = spec.heatmaps()
    expected = outputs.expected_rows(spec, spec.load_sources()[1])
    with HeatmapWorkers() as workers:
        assert len(workers.procs) == 2
        workers.prepare(expected, maps, spec.params, spec.name, fmt="png", dpi=200)
        paths = workers.draw(tmp_path / "w", rows, maps, spec.params, spec.name, fmt="png", dpi=200)()
    assert [p.name for p in paths] == [m.name() for m in maps]
    for part in split(maps, 2):  # what each worker drew, drawn here by a painter of its own
        painter = plots.Painter()
        painter.prepare(expected, part, spec.params, spec.name)
        for path in painter.write(tmp_path / "here", rows, part, spec.params, spec.name):
            assert np.array_equal(_pixels(path), _pixels(tmp_path / "w" / path.name)), path.name


def test_a_worker_that_cannot_write_reports_the_file(small_summary, tmp_path):
    spec, rows, _ = small_summary
    maps = spec.heatmaps()
    folder = tmp_path / "h"
    (folder / maps[-1].name()).mkdir(parents=True)  # a folder where the last map's file goes: its rename fails
    with HeatmapWorkers() as workers:
        wait = workers.draw(folder, rows, maps, spec.params, spec.name, fmt="png", dpi=200)
        with pytest.raises(OutputError, match=maps[-1].name()):
            wait()
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no temporary left


def test_workers_end_with_the_sweep_process(small_summary, tmp_path):
    """Killed while its workers draw: they end, quietly (their answers meet a closed pipe)."""
    spec, rows, _ = small_summary
    import pickle

    job = tmp_path / "job.pickle"
    job.write_bytes(pickle.dumps((rows, spec.heatmaps(), spec.params, spec.name)))
    script = textwrap.dedent(f"""
        import os, pickle, sys
        from pathlib import Path
        from apfjax.sweep.figures import HeatmapWorkers
        rows, maps, fixed, title = pickle.loads(Path({str(job)!r}).read_bytes())
        workers = HeatmapWorkers()
        workers.draw(Path({str(tmp_path / "h")!r}), rows, maps, fixed, title, fmt="png", dpi=200)
        print(" ".join(str(p.pid) for p in workers.procs), flush=True)
        sys.stdin.readline()
        os._exit(0)  # gone without closing them, as a kill leaves them
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    pids = [int(p) for p in parent.stdout.readline().split()]
    assert len(pids) == 2
    parent.stdin.write("\n")
    parent.stdin.flush()
    parent.wait(timeout=30)
    deadline = time.time() + 10
    alive = pids
    while alive and time.time() < deadline:
        alive = []
        for pid in pids:
            try:
                os.kill(pid, 0)
                with open(f"/proc/{pid}/stat") as fh:
                    if fh.read().split()[2] != "Z":
                        alive.append(pid)
            except (ProcessLookupError, FileNotFoundError):
                pass
        time.sleep(0.1)
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive
    err = parent.stderr.read()
    assert "Traceback" not in err and "Error" not in err, err


def test_expected_rows_hold_the_summary_runs(small_summary):
    spec, rows, out = small_summary
    import pyarrow.parquet as pq

    ref = pq.read_table(out / "reference.parquet", columns=["feasible"]).column("feasible").to_numpy()
    expected = outputs.expected_rows(spec, spec.load_sources()[1], ref)
    key = lambda r: (r["grid_index"], r["source"])  # noqa: E731
    assert sorted(map(key, expected)) == sorted(map(key, rows))
    by_key = {key(r): r for r in rows}
    for r in expected:
        assert (r["runs"], r["feasible_runs"]) == (by_key[key(r)]["runs"], by_key[key(r)]["feasible_runs"])
        assert {k: r[k] for k in spec.params if k in r} == {k: by_key[key(r)][k] for k in spec.params if k in r}
