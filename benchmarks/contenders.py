"""Benchmark 10: every implementation of the adaptive step at 10, 100 and 1,000 obstacles.

One process, float32 unless said, the same scenes for everyone: 4,096 random scenes, at
most 100 steps a run (the budget never ends one), rate = the workload's scenario-steps
(scenes x 100) over the best wall time of interleaved repeats, each after a pause
(``common.settle``). Scenes as ``culling.py``'s (10 obstacles in 20 x 20, 100 in 63 x 63,
1,000 in 100 x 100, four times denser) and the Numba table's dense clutter (100 in
20 x 20).

* apfjax: what ``apfjax.rollout`` runs without trajectories (the work queue, or every run
  in a lane of its own where most runs cannot reach their goal, culled as it chooses); its
  two programs apart (``throughput.apfjax_runner``: the queue, and ``planner.simulate_batch``
  with every run in a lane of its own until the last has ended, both culled as
  ``apfjax.rollout`` culls); and the every-lane program on every obstacle slot.
* Numba (``numba_baseline.py``, with the ``bench`` extra): a thread per scenario, with and
  without the exact per-step cull and the fast float32 exp.
* NumPy, on one core: the careful batched form (``common.numpy_careful``) and the simple
  one (``common.numpy_batched``), both over every run at every step, so they are timed on
  1,024 scenes over fewer steps (their cost per step does not change as runs end); and
  the per-scenario loop in float64 (``common.numpy_loop``, a port of the paper's code),
  which ends each run at its end, on 32 scenes over all 100 steps.

Then apfjax's two programs, the work queue and every lane, over budgets of 100 to 500
steps, with the share of runs that cannot reach their goal in them (from which
``apfjax.rollout`` takes the every-lane program).

Before timing, each contender's outcomes (status and steps of every run) are compared
with ``apfjax.rollout``'s on the first scenes (float32; the loop against float64).

    python benchmarks/contenders.py [--scenarios 4096] [--steps 100] [--repeats 3] [--quick] [--markdown]
"""

from __future__ import annotations

import argparse
import json

import common

common.setup()

import jax  # noqa: E402
import numpy as np  # noqa: E402
from culling import scenes  # noqa: E402
from results_tables import contenders_table  # noqa: E402
from throughput import PARAMS, apfjax_runner  # noqa: E402

import apfjax  # noqa: E402
from apfjax import rollouts  # noqa: E402

SETTINGS = ((10, 20.0, "10 in 20 x 20"), (100, 63.2, "100 in 63 x 63"), (1000, 100.0, "1,000 in 100 x 100"),
            (100, 20.0, "100 in 20 x 20 (dense)"))
NUMBA = {"Numba": dict(cull=False, fast_exp=False), "Numba, cull": dict(cull=True, fast_exp=False),
         "Numba, fast exp": dict(cull=False, fast_exp=True), "Numba, cull + fast exp": dict(cull=True, fast_exp=True)}


def numpy_steps(M: int, steps: int) -> int:
    """Steps the batched NumPy contenders are timed over at ``M`` obstacles (their time per
    step grows with ``M`` and does not change as runs end): 50 at 10 obstacles, 5 at 100,
    2 at 1,000."""
    return max(2, min(steps, 500 // M))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--check-scenarios", type=int, default=64)
    ap.add_argument("--budgets", type=int, nargs="*", default=[100, 200, 300, 500],
                    help="step budgets at which apfjax's two programs are compared")
    ap.add_argument("--quick", action="store_true", help="512 scenes, 40 steps, 2 repeats (a smoke run)")
    ap.add_argument("--markdown", action="store_true", help="print the performance page's table from results/contenders.json, run nothing")
    args = ap.parse_args()
    if args.markdown:
        print(contenders_table(json.loads((common.RESULTS / "contenders.json").read_text())))
        return
    if args.quick:
        args.scenarios, args.steps, args.repeats, args.check_scenarios, args.budgets = 512, 40, 2, 16, [40, 80]
    try:
        import numba_baseline
    except ImportError:
        numba_baseline = None
        print("numba is not installed (pip install -e '.[bench]'): the Numba rows are left out", flush=True)
    n, steps = args.scenarios, args.steps
    point = apfjax.Params(**PARAMS, budget_ratio=1e6)  # as apfjax_runner's: the budget never ends a run
    scene_sets = {label: scenes(n, M, arena, seed=20 + M + int(arena)) for M, arena, label in SETTINGS}
    rows = []
    for M, arena, label in SETTINGS:
        sc = scene_sets[label]
        check = sc.subset(range(min(n, args.check_scenarios)))
        ref32 = apfjax.rollout(check, point, max_steps=steps, trajectories=False)
        ref64 = apfjax.rollout(check, point, max_steps=steps, trajectories=False, dtype="float64")
        same = lambda out, ref=ref32: float(np.mean((out[0] == ref.status) & (out[1] == ref.steps)))  # noqa: E731

        contenders = {}  # name -> (call, runs, steps, agreement, compile s)
        run, compile_s = apfjax_runner(sc, steps)
        contenders["apfjax.rollout"] = (run, n, steps, 1.0, compile_s)
        run, compile_s = apfjax_runner(sc, steps, queue=True)
        contenders["apfjax, work queue"] = (run, n, steps, None, compile_s)
        run, compile_s = apfjax_runner(sc, steps, every_lane=True)
        contenders["apfjax, every lane"] = (run, n, steps, None, compile_s)
        run, compile_s = apfjax_runner(sc, steps, cull=0, every_lane=True)
        contenders["apfjax, every lane, every slot"] = (run, n, steps, None, compile_s)
        if numba_baseline is not None:
            for name, kw in NUMBA.items():
                call = (lambda kw=kw: numba_baseline.rollout_numba(sc, PARAMS, steps, np.float32, **kw))
                call()  # compiled or loaded from Numba's cache
                agree = same(numba_baseline.rollout_numba(check, PARAMS, steps, np.float32, **kw))
                contenders[name] = (call, n, steps, agree, None)
        t_np = numpy_steps(M, steps)
        sub = sc.subset(range(min(n, 1024)))
        contenders["NumPy, careful batched"] = ((lambda: common.numpy_careful(sub, PARAMS, t_np)), len(sub), t_np,
                                                same(common.numpy_careful(check, PARAMS, steps)), None)
        contenders["NumPy, batched"] = ((lambda: common.numpy_batched(sub, PARAMS, t_np)), len(sub), t_np,
                                        same(common.numpy_batched(check, PARAMS, steps)), None)
        loop = sc.subset(range(min(n, 32)))
        contenders["NumPy loop, float64"] = ((lambda: common.numpy_loop(loop, PARAMS, steps)), len(loop), steps,
                                             same(common.numpy_loop(check, PARAMS, steps), ref64), None)

        calls = {name: (lambda call=call: jax.block_until_ready(call())) for name, (call, *_) in contenders.items()}
        for call in calls.values():
            call()  # warm
        best = common.interleaved_best(calls, args.repeats)
        rate = {name: runs * k / best[name] for name, (_, runs, k, _, _) in contenders.items()}
        for name, (_, runs, k, agree, compile_s) in contenders.items():
            row = {"obstacles": M, "arena": arena, "scenes": label, "implementation": name, "runs timed": runs,
                   "steps timed": k, "steps_per_s": rate[name], "x_rollout": rate[name] / rate["apfjax.rollout"],
                   "outcomes_equal": agree, "compile_s": compile_s}
            rows.append(row)
            print(f"{label}: {name}: {rate[name] / 1e6:.3f} M/s ({row['x_rollout']:.2f}x apfjax.rollout)"
                  + ("" if agree is None else f", outcomes equal on {agree:.0%}"), flush=True)
    # apfjax's two programs over longer budgets, with the share of runs that cannot reach
    # their goal in them (apfjax.rollout takes the every-lane program from UNREACHABLE_SHARE).
    budget_rows = []
    for label, sc in scene_sets.items():
        for k in args.budgets:
            t = common.interleaved_best({"queue": apfjax_runner(sc, k, queue=True)[0],
                                         "every": apfjax_runner(sc, k, every_lane=True)[0]}, args.repeats)
            row = {"scenes": label, "steps": k, "unreachable_share": rollouts.unreachable_share(sc, point, k),
                   "queue_steps_per_s": n * k / t["queue"], "every_lane_steps_per_s": n * k / t["every"],
                   "every_lane_x_queue": t["queue"] / t["every"]}
            budget_rows.append(row)
            print(f"{label}, {k} steps: every lane {row['every_lane_x_queue']:.2f}x the queue "
                  f"({row['unreachable_share']:.0%} of the runs cannot reach their goal)", flush=True)
    result = {"scenarios": n, "steps": steps, "repeats": args.repeats, "check_scenarios": args.check_scenarios, "rows": rows,
              "budgets": budget_rows, "unreachable_share_threshold": rollouts.UNREACHABLE_SHARE}
    print()
    print(contenders_table(result))
    path = common.write("contenders", result)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
