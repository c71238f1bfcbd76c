"""Benchmark 8: cluttered scenes with exact obstacle culling.

The fixed-workload rate (every scenario runs every step, float32, the batch split over the
host's CPU devices) from 0 to 1,000 obstacles, culled (``cull="auto"``, the default) and
not (``cull=0``), in one process; the targets as ratios to the 10-obstacle rate; and, at 10
obstacles, apfjax against the strongest batched NumPy written here (``numpy_careful``) and
the simpler one of benchmark 1, with the machine's FMA peak measured in the same run.

Scenes: ``random`` clutter, radius 0.3-1, start and goal at least 12 apart. Up to 100
obstacles the arena grows with the count so that the density stays that of the
10-obstacle scenes (10 in 20 x 20: 0.025 per unit area); 300 and 1,000 obstacles fill a
100 x 100 arena (0.03 and 0.1 per unit area, the latter four times denser).

Beside apfjax at every size, the strongest Numba baseline of ``numba_baseline.py`` (a
thread per scenario, an exact per-step cull, a fast float32 exp; with the ``bench``
extra), and at 10 obstacles apfjax's share of the step's cost floor
(``machine_limit.step_floor``) from peaks measured in the same run.

    python benchmarks/culling.py [--scenarios 4096] [--steps 100] [--quick] [--markdown]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import common

common.setup()

import jax  # noqa: E402
import numpy as np  # noqa: E402
from machine_limit import limits, step_floor  # noqa: E402
from results_tables import culling_table  # noqa: E402
from throughput import K_FLOPS, PARAMS  # noqa: E402

import apfjax  # noqa: E402
from apfjax import choice, culling, planner  # noqa: E402
from apfjax.generators import generate  # noqa: E402

SIZES = [(0, 20.0), (1, 20.0), (10, 20.0), (33, 36.3), (100, 63.2), (300, 100.0), (1000, 100.0)]


def scenes(n: int, obstacles: int, arena: float, seed: int):
    return generate("random", {"count": n, "seed": seed, "obstacles": obstacles, "min_distance": 12.0,
                               "arena": [0, 0, arena, arena]})


def runner(sc, steps: int, cull, variant: str = "adaptive"):
    """A compiled fixed-workload rollout (metrics only) and its compile time."""
    params = apfjax.Params(**PARAMS, budget_ratio=1e6, variant=variant).as_arrays("float32")
    batch = common.sharded(sc.batch("float32"))
    devices = tuple(jax.devices()) if len(jax.devices()) > 1 and len(sc) % len(jax.devices()) == 0 else None
    t = time.perf_counter()
    compiled = planner.simulate_batch_jit.lower(batch, params, max_steps=steps, trajectories=False, devices=devices,
                                                cull=cull).compile()
    compile_s = time.perf_counter() - t
    return (lambda: jax.block_until_ready(compiled(batch, params)[0])), compile_s


def rate(run, runs: int, steps: int, repeats: int) -> float:
    run()
    return runs * steps / common.best_time(run, repeats)


def markdown_table(result: dict) -> str:
    """The cluttered-scenes table of the documentation's performance page, from a result of
    this benchmark (``results/culling.json``)."""
    return culling_table(result)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--numpy-steps", type=int, default=30)
    ap.add_argument("--quick", action="store_true", help="1,024 scenarios, 50 steps")
    ap.add_argument("--markdown", action="store_true", help="print the performance page's culling table from results/culling.json, run nothing")
    args = ap.parse_args()
    if args.markdown:
        print(markdown_table(json.loads((Path(__file__).parent / "results" / "culling.json").read_text())))
        return
    if args.quick:
        args.scenarios, args.steps = 1024, 50
    n, steps = args.scenarios, args.steps
    rows = []
    for M, arena in SIZES:
        sc = scenes(n, M, arena, seed=M + 1)
        row = {"obstacles": M, "arena": arena}
        for variant in ("adaptive", "traditional"):
            for cull in (0, "auto"):
                if cull == "auto" and culling.choose_layout(M, n) is None and choice.step_capacity(M, apfjax.Params(variant=variant)) is None:
                    continue  # nothing is culled: "auto" is every slot
                run, compile_s = runner(sc, steps, cull, variant)
                key = f"{variant[:4]}_{'culled' if cull else 'all'}"
                row[key] = rate(run, n, steps, args.repeats)
                row[key + "_compile_s"] = compile_s
        numba = common.numba_runner(sc, steps)  # the strongest Numba baseline (adaptive), None without numba
        if numba is not None:
            row["numba"] = n * steps / common.best_time(numba, args.repeats)
        rows.append(row)
        print({k: (round(v / 1e6, 3) if isinstance(v, float) and v > 1e3 else v) for k, v in row.items()}, flush=True)

    best = lambda r, v: r.get(f"{v}_culled", r[f"{v}_all"])  # noqa: E731
    base = best(next(r for r in rows if r["obstacles"] == 10), "adap")  # the default (culled per step) rate
    table = []
    for r in rows:
        table.append({
            "obstacles": r["obstacles"], "arena": f"{r['arena']:g}",
            "adaptive, every slot": f"{r['adap_all'] / 1e6:.3f}",
            "adaptive, culled": f"{r['adap_culled'] / 1e6:.3f}" if "adap_culled" in r else "-",
            "vs 10 obstacles": f"{best(r, 'adap') / base:.0%}",
            "traditional, every slot": f"{r['trad_all'] / 1e6:.3f}",
            "traditional, culled": f"{r['trad_culled'] / 1e6:.3f}" if "trad_culled" in r else "-",
            "compile culled (s)": f"{r['adap_culled_compile_s']:.1f}" if "adap_culled" in r else "-",
            "compile every slot (s)": f"{r['adap_all_compile_s']:.1f}",
            "Numba (cull, fast exp)": f"{r['numba'] / 1e6:.3f}" if "numba" in r else "-",
            "apfjax / Numba": f"{best(r, 'adap') / r['numba']:.2f}" if "numba" in r else "-",
        })
    print("\nM scenario-steps/s (fixed workload, float32):")
    print(common.table(table, list(table[0])))
    at = {r["obstacles"]: r for r in rows}
    r100, r1000 = best(at[100], "adap") / base, best(at[1000], "adap") / base
    print(f"\n100 obstacles culled / 10 obstacles: {r100:.2f} (target 0.50: {'met' if r100 >= 0.5 else 'not met'})")
    print(f"1,000 obstacles culled / 10 obstacles: {r1000:.2f} (target 0.25: {'met' if r1000 >= 0.25 else 'not met'})")

    # NumPy baselines at 10 obstacles, on the first scenes of the same set.
    sc10 = scenes(n, 10, 20.0, seed=11)
    check = sc10.subset(range(256))
    ref = apfjax.rollout(check, apfjax.Params(**PARAMS, budget_ratio=1e6), max_steps=args.numpy_steps, trajectories=False)
    st_c, n_c = common.numpy_careful(check, PARAMS, args.numpy_steps)
    agree = float(np.mean((ref.status == st_c) & (ref.steps == n_c)))
    assert agree >= 0.9, agree
    numpy_n = min(n, 4096)
    sub = sc10.subset(range(numpy_n))
    t = time.perf_counter()
    common.numpy_careful(sub, PARAMS, args.numpy_steps)
    careful = numpy_n * args.numpy_steps / (time.perf_counter() - t)
    t = time.perf_counter()
    common.numpy_batched(sub, PARAMS, args.numpy_steps)
    simple = numpy_n * args.numpy_steps / (time.perf_counter() - t)
    run10, _ = runner(sc10, steps, "auto")
    jax10 = rate(run10, n, steps, args.repeats)
    lim = limits(1 << 20, 3)
    peak = lim["fma_peak"]
    floor10 = step_floor(10, peak, lim["exp_peak"])
    achieved = jax10 * K_FLOPS(10)["fma_flops"]
    print(f"\n10 obstacles: apfjax {jax10 / 1e6:.3f} M/s; careful batched NumPy {careful / 1e6:.3f} M/s "
          f"({jax10 / careful:.1f}x, target 30x: {'met' if jax10 / careful >= 30 else 'not met'}); "
          f"simple batched NumPy {simple / 1e6:.3f} M/s ({jax10 / simple:.1f}x); outcomes agree on {agree:.0%}")
    print(f"machine limit: float32 FMA peak {peak / 1e9:.1f} GFLOP/s, exp peak {lim['exp_peak'] / 1e9:.2f} G/s; apfjax at 10 "
          f"obstacles {achieved / 1e9:.1f} GFLOP/s of FMA = {achieved / peak:.0%}; the step's cost floor "
          f"{floor10 / 1e6:.2f} M scenario-steps/s, apfjax {jax10 / floor10:.0%} of it (target 50%)")
    numba10 = next(r for r in rows if r["obstacles"] == 10).get("numba")
    for r in rows:
        if "numba" in r and r["obstacles"] in (10, 100, 1000):
            x = best(r, "adap") / r["numba"]
            print(f"{r['obstacles']:,} obstacles: apfjax {x:.2f}x the Numba baseline (target 1.2x: {'met' if x >= 1.2 else 'not met'})")
    path = common.write("culling", {
        "scenarios": n, "steps": steps, "rows": rows, "ratio_100": r100, "ratio_1000": r1000,
        "numpy_careful_steps_per_s": careful, "numpy_simple_steps_per_s": simple, "apfjax_10_steps_per_s": jax10,
        "x_careful": jax10 / careful, "x_simple": jax10 / simple, "numpy_agreement": agree, "fma_peak": peak,
        "fma_fraction_10": achieved / peak, "exp_peak": lim["exp_peak"], "step_floor_10": floor10,
        "floor_fraction_10": jax10 / floor10, "numba_10_steps_per_s": numba10, "nan_check": not any(math.isnan(v) for r in rows for v in r.values()),
    })
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
