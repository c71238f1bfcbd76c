"""Benchmark 5: the shortest-path reference (``apfjax.tangent_graph``), time per scenario.

The exact shortest free path by the tangent visibility graph and Dijkstra (float64 NumPy
and SciPy, one process; JAX is not used). Per-scenario time in random clutter at 10, 100
and 500 obstacles, the arena growing with the count so that the density of obstacles
stays near the bundled random sweep's (10 in 20 x 20), batched over many scenarios (one
``shortest_paths`` call) and with each scenario alone (one call each); the median of
``repeats`` timings after one warm-up call, against the targets (<= 5 ms a scenario at
10 obstacles, <= 100 ms at 100; none at 500). Then the reference's time for all the
scenarios of each bundled sweep, beside the scenario count and the sweep's runs.

    python benchmarks/shortest_paths.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import common

common.setup()

from apfjax.generators import generate  # noqa: E402
from apfjax.sweep.bundled import BUNDLED, bundled_sweep  # noqa: E402
from apfjax.sweep.spec import load_sweep  # noqa: E402
from apfjax.tangent_graph import shortest_paths  # noqa: E402

# (obstacles, arena side, scenarios batched, scenarios timed alone, repeats, target ms a scenario or None)
CASES = [(10, 20.0, 1000, 20, 5, 5.0), (100, 63.0, 50, 10, 5, 100.0), (500, 140.0, 3, 1, 3, None)]
QUICK = [(10, 20.0, 200, 10, 3, 5.0), (100, 63.0, 10, 3, 3, 100.0), (500, 140.0, 1, 1, 2, None)]
SWEEP_ORDER = ("random", "traps", "paper")


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def clutter(obstacles: int, side: float, count: int, seed: int):
    return generate("random", {"count": count, "seed": seed, "obstacles": obstacles, "arena": [0.0, 0.0, side, side]})


def recorded_sweep_wall() -> dict:
    """{sweep name: wall seconds} from ``end_to_end.json`` where that benchmark has run here."""
    path = common.RESULTS / "end_to_end.json"
    try:
        data = json.loads(path.read_text())
        return {data["sweep"]: float(data["wall_s"])}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer scenarios and repeats (about 20 s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t_all = time.perf_counter()

    rows = []
    for M, side, n_batch, n_alone, repeats, target in QUICK if args.quick else CASES:
        sc = clutter(M, side, n_batch, args.seed + M)
        alone = [sc.subset([s]) for s in range(min(n_alone, n_batch))]
        shortest_paths(alone[0])  # warm-up: imports, caches
        out = {}

        def batched():
            out["ref"] = shortest_paths(sc)

        t_batch = median_time(batched, repeats) / n_batch
        t_alone = median_time(lambda: [shortest_paths(one) for one in alone], repeats) / len(alone)
        ref = out["ref"]
        feasible = float(ref.feasible.mean())
        rows.append({
            "obstacles": M, "arena": f"{side:g} x {side:g}", "density": M / side ** 2, "batched": n_batch, "alone": len(alone),
            "repeats": repeats, "feasible": feasible, "batched_ms": 1e3 * t_batch, "alone_ms": 1e3 * t_alone, "target_ms": target,
            "met_batched": None if target is None else bool(1e3 * t_batch <= target),
            "met_alone": None if target is None else bool(1e3 * t_alone <= target),
        })
        print(f"M={M}: {1e3 * t_batch:.2f} ms a scenario batched over {n_batch}, {1e3 * t_alone:.2f} ms alone, "
              f"feasible {feasible:.0%}", flush=True)

    walls = recorded_sweep_wall()
    sweeps = []
    for name in [n for n in SWEEP_ORDER if n in BUNDLED] + [n for n in BUNDLED if n not in SWEEP_ORDER]:
        spec = load_sweep(bundled_sweep(name))
        sc = spec.load_scenarios()
        counts = sc.obstacle_counts
        shortest_paths(sc.subset([0]))  # warm-up
        out = {}

        def whole():
            out["ref"] = shortest_paths(sc)

        seconds = median_time(whole, 2 if args.quick else 3)
        wall = walls.get(spec.name)
        sweeps.append({
            "sweep": spec.name, "scenarios": len(sc), "obstacles": f"{counts.min()}..{counts.max()}" if counts.min() != counts.max() else str(counts.min()),
            "grid_points": spec.grid_size, "runs": len(sc) * spec.grid_size, "reference_s": seconds, "ms_per_scenario": 1e3 * seconds / len(sc),
            "feasible": float(out["ref"].feasible.mean()), "sweep_wall_s": wall,
            "share_of_sweep": None if wall is None else seconds / (seconds + wall),
        })
        print(f"{spec.name}: {len(sc)} scenarios, reference {seconds:.2f} s", flush=True)

    def ms(v):
        return f"{v:.2f}" if v < 100 else f"{v:.0f}"

    def met(v):
        return "-" if v is None else ("yes" if v else "NO")

    print()
    print(common.table([{**r, "density": f"{r['density']:.4f}", "feasible": f"{r['feasible']:.0%}", "batched_ms": ms(r["batched_ms"]),
                         "alone_ms": ms(r["alone_ms"]), "target_ms": "-" if r["target_ms"] is None else f"<= {r['target_ms']:g}",
                         "met_batched": met(r["met_batched"]), "met_alone": met(r["met_alone"])} for r in rows],
                       ["obstacles", "arena", "density", "batched", "alone", "repeats", "feasible", "batched_ms", "alone_ms", "target_ms",
                        "met_batched", "met_alone"]))
    print()
    print(common.table([{**r, "reference_s": f"{r['reference_s']:.3f}", "ms_per_scenario": ms(r["ms_per_scenario"]), "feasible": f"{r['feasible']:.0%}",
                         "sweep_wall_s": "-" if r["sweep_wall_s"] is None else f"{r['sweep_wall_s']:.1f}",
                         "share_of_sweep": "-" if r["share_of_sweep"] is None else f"{r['share_of_sweep']:.1%}"} for r in sweeps],
                       ["sweep", "scenarios", "obstacles", "grid_points", "runs", "reference_s", "ms_per_scenario", "feasible", "sweep_wall_s",
                        "share_of_sweep"]))
    print("(the reference is computed once a scenario, not once a run; sweep_wall_s: the sweep's wall time recorded by "
          "end_to_end.py here, share_of_sweep: reference / (reference + sweep))")
    total = time.perf_counter() - t_all
    path = common.write("shortest_paths", {"quick": args.quick, "seed": args.seed, "rows": rows, "sweeps": sweeps, "wall_s": total,
                                           "peak_rss_mb": common.peak_rss_mb()})
    print(f"\n{total:.0f} s; wrote {path}")


if __name__ == "__main__":
    main()
