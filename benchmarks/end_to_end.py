"""Benchmark 4: the bundled random sweep end to end, split into compile, kernel and
everything else (scenarios, chunk files, tables, heatmaps, Rerun), with each share; and
the work queue's useful against computed steps.

    python benchmarks/end_to_end.py [SWEEP.toml]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import common

common.setup()

import pyarrow.parquet as pq  # noqa: E402

from apfjax.recording import sweep_recorder  # noqa: E402
from apfjax.sweep import bundled_sweep, load_sweep, run_sweep  # noqa: E402
from apfjax.sweep import chunks as chunking  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="?", default=str(bundled_sweep("random")))
    ap.add_argument("--trajectories", default="20")
    args = ap.parse_args()
    spec = load_sweep(args.sweep)
    per = args.trajectories if args.trajectories in ("all", "none") else int(args.trajectories)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        outcome = run_sweep(spec, f"{tmp}/out", progress=False, record=sweep_recorder(per) if per != "none" else None)
        wall = time.perf_counter() - t
        steps = pq.read_table(outcome.results, columns=["steps"]).column("steps").to_numpy()
    tm = outcome.manifest["timings"]
    other = wall - tm["compile_s"] - tm["kernel_s"]
    runs = outcome.manifest["runs"]
    useful = int(steps.sum())
    rows = [
        {"part": "compile", "seconds": tm["compile_s"], "share": tm["compile_s"] / wall},
        {"part": "kernel", "seconds": tm["kernel_s"], "share": tm["kernel_s"] / wall},
        {"part": "everything else", "seconds": other, "share": other / wall},
        {"part": "  of which tables and heatmaps", "seconds": tm["tables_and_heatmaps_s"], "share": tm["tables_and_heatmaps_s"] / wall},
        {"part": "  of which recording", "seconds": tm["recording_s"], "share": tm["recording_s"] / wall},
        {"part": "total", "seconds": wall, "share": 1.0},
    ]
    print(f"{spec.name}: {runs} runs, max_steps {spec.max_steps}, lanes {chunking.Kernel.LANES}")
    print(common.table([{**r, "seconds": f"{r['seconds']:.2f}", "share": f"{r['share']:.0%}"} for r in rows], ["part", "seconds", "share"]))
    print(f"useful steps {useful:,} of {runs * spec.max_steps:,} a fixed-length scan would compute "
          f"({useful / (runs * spec.max_steps):.0%}); {useful / tm['kernel_s'] / 1e6:.2f} M useful scenario-steps/s in the kernel")
    path = common.write("end_to_end", {"sweep": spec.name, "runs": runs, "wall_s": wall, "timings": tm, "useful_steps": useful,
                                       "fixed_scan_steps": runs * spec.max_steps, "peak_rss_mb": common.peak_rss_mb()})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
