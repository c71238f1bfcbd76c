"""Benchmark 3: how time grows with scenarios, obstacles, steps and grid points; peak
memory; compile time against obstacle capacity. Fixed workload, float32, every run in a lane
of its own until the last has ended (the program the machine's limit is measured on).

    python benchmarks/scaling.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import common

common.setup()

import jax  # noqa: E402
import numpy as np  # noqa: E402
from throughput import apfjax_runner  # noqa: E402

import apfjax  # noqa: E402
from apfjax import planner  # noqa: E402


def grid_runner(sc, points: int, steps: int):
    params = apfjax.Params(sigma=np.linspace(0.3, 2.0, points), w2=np.linspace(50, 1000, points), budget_ratio=1e6).as_arrays("float32")
    batch = sc.batch("float32")
    t = time.perf_counter()
    compiled = planner.simulate_batch_jit.lower(batch, params, max_steps=steps, trajectories=False, grid=True).compile()
    compile_s = time.perf_counter() - t
    return (lambda: jax.block_until_ready(compiled(batch, params)[0])), compile_s


def measure(run, runs: int, steps: int) -> dict:
    run()
    t = common.best_time(run, 2)
    return {"seconds": t, "steps_per_s": runs * steps / t, "peak_rss_mb": common.peak_rss_mb()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    args = ap.parse_args()
    steps = 50
    out = {"scenarios": [], "obstacles": [], "steps": [], "grid": []}
    sizes = [1, 16, 256, 4096, 16384] if args.quick else [1, 16, 256, 4096, 16384, 65536]
    for n in sizes:
        run, c = apfjax_runner(common.scenarios(n, 10, seed=1), steps, every_lane=True)
        out["scenarios"].append({"scenarios": n, "compile_s": c, **measure(run, n, steps)})
        print("scenarios", out["scenarios"][-1], flush=True)
    for m in [0, 1, 4, 16, 64, 128, 256] if not args.quick else [0, 4, 16, 64]:
        run, c = apfjax_runner(common.scenarios(1024, m, seed=2), steps, every_lane=True)
        out["obstacles"].append({"obstacles": m, "compile_s": c, **measure(run, 1024, steps)})
        print("obstacles", out["obstacles"][-1], flush=True)
    for t in [10, 50, 200, 800]:
        run, c = apfjax_runner(common.scenarios(1024, 10, seed=3), t, every_lane=True)
        out["steps"].append({"steps": t, "compile_s": c, **measure(run, 1024, t)})
        print("steps", out["steps"][-1], flush=True)
    for g in [1, 4, 16, 64]:
        run, c = grid_runner(common.scenarios(256, 10, seed=4), g, steps)
        out["grid"].append({"grid_points": g, "compile_s": c, **measure(run, 256 * g, steps)})
        print("grid", out["grid"][-1], flush=True)
    for key, rows in out.items():
        print(f"\n{key}:")
        cols = list(rows[0])
        print(common.table([{k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows], cols))
    path = common.write("scaling", out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
