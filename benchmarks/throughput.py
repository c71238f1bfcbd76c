"""Benchmark 1: planner throughput in scenario-steps per second (float32, fixed workload).

apfjax (the program ``apfjax.rollout`` runs without trajectories: every run takes its
steps until its goal, a collision or ``max_steps``, the budget never ending one; the runs
split over the host's CPU devices) against two NumPy baselines run in the same process on
the same scenarios: a per-scenario loop (float64, like a port of the paper's MATLAB code)
and NumPy batched over scenarios (float32), and the strongest Numba baseline of
``numba_baseline.py`` (with the ``bench`` extra). At 1, 10 and 100 obstacles. Outcomes are
compared before anything is timed.

    python benchmarks/throughput.py [--scenarios 4096] [--steps 500] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import common

common.setup()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import apfjax  # noqa: E402
from apfjax import culling, planner  # noqa: E402

PARAMS = dict(w_a=1.0, w2=300.0, sigma=0.75, lam=0.2, kappa=0.5, w2_floor_ratio=1e-3, stall_ratio=1.5, goal_ratio=1.0)


def apfjax_runner(sc, steps: int, cull=None, every_lane: bool = False, queue: bool = False):
    """A compiled fixed-workload rollout of ``sc`` and its compile time: the program
    :func:`apfjax.rollout` runs without trajectories (the work queue of
    :func:`apfjax.rollouts.queue_lanes` where it takes one, which refills finished runs'
    lanes), with the near-slot capacity it measures for these scenes. ``cull``: a capacity
    instead (0: every obstacle slot). ``every_lane``: every run in a lane of its own until
    the last has ended (:func:`apfjax.planner.simulate_batch`), the work that the flop
    counts of the machine's limit assume; ``queue``: the work queue even where
    :func:`apfjax.rollout` would take the every-lane program
    (:func:`apfjax.rollouts.metrics_lanes`)."""
    from apfjax import rollouts

    point = apfjax.Params(**PARAMS, budget_ratio=1e6)  # the budget never ends a run
    params = point.as_arrays("float32")
    devices = tuple(jax.devices())
    runs = -(-len(sc) // len(devices))
    lanes = None if every_lane else rollouts.queue_lanes(runs) if queue else rollouts.metrics_lanes(sc, point, steps, runs)
    if lanes is None:
        batch = common.sharded(sc.batch("float32"))
        cull = culling.measured_cull(batch, params, grid=False) if cull is None else cull
        t = time.perf_counter()
        split = devices if len(devices) > 1 and len(sc) % len(devices) == 0 else None  # as apfjax.rollout splits
        compiled = planner.simulate_batch_jit.lower(batch, params, max_steps=steps, trajectories=False, devices=split,
                                                    cull=cull).compile()
        compile_s = time.perf_counter() - t
        call = lambda: compiled(batch, params)[0]  # noqa: E731
    else:
        program, args, static = rollouts.queue_program(sc.batch("float32"), params, grid=False, max_steps=steps,
                                                       cull="auto" if cull is None else cull, devices=devices, lanes=lanes)
        t = time.perf_counter()
        compiled = program.lower(*args, **static).compile()
        compile_s = time.perf_counter() - t
        call = lambda: compiled(*args)  # noqa: E731

    def run():
        return jax.block_until_ready(call())

    return run, compile_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loop-scenarios", type=int, default=16)
    ap.add_argument("--batched-scenarios", type=int, default=1024)
    ap.add_argument("--baseline-steps", type=int, default=50)
    args = ap.parse_args()

    rows = []
    for M in (1, 10, 100):
        sc = common.scenarios(args.scenarios, M, seed=M)
        # Check first: on a shared sample, the three implementations agree on outcomes.
        check = sc.subset(range(args.loop_scenarios))
        n_check = 150
        ref = apfjax.rollout(check, apfjax.Params(**PARAMS, budget_ratio=1e6), max_steps=n_check, dtype="float32", trajectories=False)
        loop_status, loop_steps = common.numpy_loop(check, PARAMS, n_check)
        bat_status, bat_steps = common.numpy_batched(check, PARAMS, n_check)
        agree_loop = float(np.mean((ref.status == loop_status) & (ref.steps == loop_steps)))
        agree_bat = float(np.mean((ref.status == bat_status) & (ref.steps == bat_steps)))
        assert agree_loop >= 0.9 and agree_bat >= 0.9, (M, agree_loop, agree_bat)

        run, compile_s = apfjax_runner(sc, args.steps)
        run()
        t_jax = common.best_time(run, args.repeats)
        jax_rate = common.scenario_steps_per_s(len(sc), args.steps, t_jax)

        lsc = sc.subset(range(args.loop_scenarios))
        taken = {}

        def loop():
            taken["n"] = common.numpy_loop(lsc, PARAMS, args.baseline_steps)[1].sum()

        t_loop = common.best_time(loop, 1)
        loop_rate = taken["n"] / t_loop

        bsc = sc.subset(range(min(args.batched_scenarios, len(sc))))
        t_bat = common.best_time(lambda: common.numpy_batched(bsc, PARAMS, args.baseline_steps), max(1, args.repeats - 1))
        bat_rate = common.scenario_steps_per_s(len(bsc), args.baseline_steps, t_bat)

        numba = common.numba_runner(sc, args.steps)  # the strongest Numba baseline, None without numba
        numba_rate = common.scenario_steps_per_s(len(sc), args.steps, common.best_time(numba, args.repeats)) if numba else None

        flops = K_FLOPS(M)
        rows.append({
            "obstacles": M, "apfjax_steps_per_s": jax_rate, "compile_s": compile_s,
            "numpy_loop_steps_per_s": loop_rate, "numpy_batched_steps_per_s": bat_rate,
            "x_loop": jax_rate / loop_rate, "x_batched": jax_rate / bat_rate,
            "fma_gflops": jax_rate * flops["fma_flops"] / 1e9, "agree_loop": agree_loop, "agree_batched": agree_bat,
            "numba_steps_per_s": numba_rate, "x_numba": jax_rate / numba_rate if numba_rate else None,
        })
        print(f"M={M}: apfjax {jax_rate / 1e6:.2f} M/s (compile {compile_s:.2f} s), loop {loop_rate / 1e3:.1f} k/s, "
              f"batched {bat_rate / 1e6:.3f} M/s", flush=True)

    print()
    print(common.table([{**r, "apfjax_steps_per_s": f"{r['apfjax_steps_per_s'] / 1e6:.2f} M", "numpy_loop_steps_per_s": f"{r['numpy_loop_steps_per_s'] / 1e3:.1f} k",
                         "numpy_batched_steps_per_s": f"{r['numpy_batched_steps_per_s'] / 1e6:.3f} M", "x_loop": f"{r['x_loop']:.0f}x",
                         "x_batched": f"{r['x_batched']:.1f}x", "fma_gflops": f"{r['fma_gflops']:.1f}",
                         "numba_steps_per_s": f"{r['numba_steps_per_s'] / 1e6:.2f} M" if r["numba_steps_per_s"] else "-",
                         "x_numba": f"{r['x_numba']:.2f}x" if r["x_numba"] else "-"} for r in rows],
                       ["obstacles", "apfjax_steps_per_s", "compile_s", "numpy_loop_steps_per_s", "numpy_batched_steps_per_s", "x_loop",
                        "x_batched", "numba_steps_per_s", "x_numba", "fma_gflops"]))
    path = common.write("throughput", {"scenarios": args.scenarios, "steps": args.steps, "rows": rows})
    print(f"\nwrote {path}")


def K_FLOPS(M: int) -> dict:
    """Flops of one scenario-step of the adaptive variant, as counted here:
    per (heading, obstacle) pair two multiply-adds (4 flops) and a min (1); per heading
    the attractive term (two multiply-adds, 4 flops), one exp, the scale and the sum (2),
    and the heading choice (2 compares). FMA flops: the pair and attractive multiply-adds."""
    k = common.K
    return {"fma_flops": k * (4 * M + 4), "flops": k * (5 * M + 8), "exp": k}


if __name__ == "__main__":
    main()
