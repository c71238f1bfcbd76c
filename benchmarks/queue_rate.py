"""The sweep's work queue against the fixed workload: how many useful
scenario-steps per second (steps of runs still going) the queue delivers on a real sweep's
runs, against the fixed-workload rate at the same obstacle count (a plain scan in which
every scenario steps the whole scan, as ``benchmarks/throughput.py`` runs it, over the
same scenes, split over the devices).

For each obstacle count: the runs of a random-clutter sweep (the bundled random sweep's
density: 20 x 20 arena, radii 0.3 to 1, start and goal at least 10 apart) over a 4 x 4
(sigma, w2) grid with their natural step budgets, as one chunk through
``simulate_queue_sharded`` as the sweep runs a chunk (its width kept to the end).
``useful``: the runs' own steps (sum of ``steps``) over the queue's time. Where the rest goes is estimated from the
queue's schedule replayed in NumPy from the runs' steps: lane steps after a run ended
(idle until its lane's next refill, every ``refill_every`` steps) and in the chunk's tail
(lanes without a run while the last ones finish); the rest is the refills' bookkeeping.

    python benchmarks/queue_rate.py [--runs 65536] [--obstacles 10 100]
"""

from __future__ import annotations

import argparse
import heapq

import common

common.setup()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from throughput import apfjax_runner  # noqa: E402

import apfjax  # noqa: E402
from apfjax import culling, kernels  # noqa: E402
from apfjax.generators import generate  # noqa: E402

MAX_STEPS = 300
LANES = 4096
REFILL = 8


def schedule(steps: np.ndarray, lanes: int, devices: int, refill: int) -> dict:
    """Lane steps of the queue's schedule for runs taking ``steps`` (in run order, as the
    queue takes them), split over ``devices`` as the sharded queue splits them (contiguous
    shares), each device's ``lanes`` lanes refilled every ``refill`` steps:
    {"lane_steps", "useful", "idle", "tail"}."""
    total = {"lane_steps": 0, "useful": int(steps.sum()), "idle": 0, "tail": 0}
    per = -(-len(steps) // devices)  # contiguous shares, as simulate_queue_sharded splits the runs
    for d in range(devices):
        share = steps[d * per:(d + 1) * per]
        if not len(share):
            continue
        B = min(lanes, len(share))
        heap = [(0, lane) for lane in range(B)]  # (block at which the lane is free, lane): refilled in lane order
        end = 0
        for s in share:
            start, lane = heapq.heappop(heap)
            done = start + max(1, -(-int(s) // refill))  # a run is seen to end at the end of its last block
            end = max(end, done)
            heapq.heappush(heap, (done, lane))
        lane_steps = end * refill * B
        busy_blocks = sum(max(1, -(-int(s) // refill)) for s in share)
        total["lane_steps"] += lane_steps
        total["idle"] += busy_blocks * refill - int(share.sum())  # within a run's last block
        total["tail"] += lane_steps - busy_blocks * refill  # lanes without a run while others finish
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=65536)
    ap.add_argument("--obstacles", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--lanes", type=int, default=LANES, help="lanes per device (the sweep's: 4096)")
    ap.add_argument("--arena", type=float, default=20.0, help="side of the square arena (default 20, the bundled random sweep's)")
    args = ap.parse_args()
    devices = tuple(jax.devices())
    rows = []
    for M in args.obstacles:
        S = args.runs // 16
        sc = generate("random", {"count": S, "seed": 5, "obstacles": M, "radius": [0.3, 1.0], "arena": [0, 0, args.arena, args.arena],
                                 "min_distance": 10.0})
        sigma, w2 = np.meshgrid(np.linspace(0.25, 2.0, 4), np.geomspace(50, 1000, 4))
        params = apfjax.Params(sigma=sigma.ravel(), w2=w2.ravel()).as_arrays("float32")  # natural step budgets
        batch = sc.batch("float32")
        n = jnp.int32(len(sc) * 16)
        culled = culling.choose_layout(sc.capacity, args.lanes) is not None  # the sweep runs culled chunks on one device
        if len(devices) > 1 and not culled:
            compiled = kernels.simulate_queue_sharded_jit.lower(batch, params, n, max_steps=MAX_STEPS, lanes=args.lanes,
                                                                devices=devices, tail=0).compile()
        else:
            compiled = kernels.simulate_queue_jit.lower(batch, params, n, max_steps=MAX_STEPS, lanes=args.lanes, tail=0).compile()
            batch = jax.device_put(batch, devices[0])
        run = lambda: jax.block_until_ready(compiled(batch, params, n))  # noqa: E731
        steps = np.asarray(run().steps).reshape(-1)
        seconds = common.best_time(run, 3)
        # the fixed workload as the throughput benchmark runs it: a plain scan of MAX_STEPS steps over the same scenes
        scan, _ = apfjax_runner(sc, MAX_STEPS, every_lane=True)
        scan()
        scan_rate = len(sc) * MAX_STEPS / common.best_time(scan, 3)
        useful_rate = steps.sum() / seconds
        replayed = schedule(steps, args.lanes, 1 if culled else len(devices), REFILL)
        lane_rate = replayed["lane_steps"] / seconds  # lane steps per second the queue ran at
        rows.append({
            "obstacles": M, "arena": args.arena, "culled": culled, "runs": len(steps), "mean_steps": round(float(steps.mean()), 1), "queue_s": round(seconds, 3),
            "useful_M_s": round(useful_rate / 1e6, 3), "fixed_M_s": round(scan_rate / 1e6, 3),
            "useful_over_fixed": round(useful_rate / scan_rate, 3),
            "idle_share": round(replayed["idle"] / replayed["lane_steps"], 3), "tail_share": round(replayed["tail"] / replayed["lane_steps"], 3),
            "lane_steps_over_fixed": round(lane_rate / scan_rate, 3),
        })
        print(rows[-1], flush=True)
    print(f"the sweep's work queue, {args.lanes} lanes per device, refill every {REFILL} steps, {len(devices)} devices, float32, "
          f"max_steps {MAX_STEPS}")
    print(common.table(rows, list(rows[0])))
    print("useful_over_fixed: the target is >= 0.8. idle_share, tail_share: lane steps (from the schedule replayed in NumPy) "
          "after a run ended before its lane's refill, and with no run left in the chunk's tail; lane_steps_over_fixed: the "
          "queue's lane steps per second (useful or not) against the fixed workload's rate (below 1: the refills' bookkeeping)")
    print(f"written: {common.write('queue_rate', {'rows': rows})}")


if __name__ == "__main__":
    main()
