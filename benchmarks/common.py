"""Shared pieces of the benchmarks: setup in the entry point, scenarios, timing, output.

Run the benchmarks from the repository root: ``python benchmarks/throughput.py``.
Each one calls :func:`setup` first, which makes one JAX CPU device per core (before
JAX starts), then prints a table and writes JSON to ``benchmarks/results/``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
K = 120


def setup() -> None:
    """One JAX CPU device per core (set before JAX starts, never at import), as the
    ``apfjax`` command line does."""
    from apfjax.cli import use_all_cores

    use_all_cores()


def machine() -> dict:
    import jax

    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model, "cores": len(os.sched_getaffinity(0)), "python": platform.python_version(),
        "jax": jax.__version__, "numpy": np.__version__, "devices": [str(d) for d in jax.devices()],
    }


def scenarios(n: int, obstacles: int, seed: int = 0):
    """``n`` scenarios with exactly ``obstacles`` discs each, in a 20 x 20 arena."""
    from apfjax.generators import generate

    return generate("random", {"count": n, "seed": seed, "obstacles": obstacles, "min_distance": 12.0})


def numba_runner(sc, steps: int):
    """The strongest Numba baseline (benchmarks/numba_baseline.py: a thread per scenario,
    the exact per-step cull, the fast float32 exp) as a fixed-workload float32 rollout of
    ``sc`` (warmed: compiled or loaded from numba's cache), or None without numba (the
    ``bench`` extra)."""
    try:
        import numba_baseline
    except ImportError:
        return None

    def run():
        return numba_baseline.rollout_numba(sc, numba_baseline.PARAMS, steps, np.float32, cull=True, fast_exp=True)

    run()
    return run


def sharded(tree):
    """``tree`` (arrays or a pytree of them) with its leading axis split over the host's
    JAX devices, one share per core; unchanged on one device or when the axis does not
    split evenly."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    if len(devices) == 1 or jax.tree.leaves(tree)[0].shape[0] % len(devices):
        return tree
    return jax.device_put(tree, NamedSharding(Mesh(np.array(devices), ("s",)), PartitionSpec("s")))


# Each timed call starts after this pause. Numba's OpenMP worker threads keep spinning for
# a while after a parallel loop ends (and XLA's after a program), and a contender started
# right after them was measured to lose up to 15% (apfjax after the Numba baseline: 12.4
# against 14.1 M scenario-steps/s after a 50 ms pause, 10 obstacles, AMD EPYC with AVX-512, 2 cores).
SETTLE_S = 0.1


def settle() -> None:
    """Let the worker threads of the previous contender go idle before timing the next."""
    time.sleep(SETTLE_S)


def best_time(fn, repeats: int = 3) -> float:
    """Best wall time of ``repeats`` calls of ``fn`` (which must block until done), each
    after :func:`settle`."""
    times = []
    for _ in range(repeats):
        settle()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def interleaved_best(calls: dict, repeats: int = 3) -> dict:
    """{name: best wall time} of ``calls`` ({name: a function that blocks until done}),
    called in turn ``repeats`` times, each after :func:`settle`: the contenders share
    whatever the machine does meanwhile."""
    best = {name: math.inf for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            best[name] = min(best[name], best_time(call, 1))
    return best


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def table(rows: list[dict], columns: list[str]) -> str:
    from apfjax.tables import format_table

    return format_table(rows, columns)


def write(name: str, payload: dict) -> Path:
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {"benchmark": name, "machine": machine(), "argv": sys.argv[1:], **payload}
    path.write_text(json.dumps(payload, indent=1, default=float) + "\n")
    return path


# ------------------------------------------------------------------ NumPy baselines


def numpy_loop(sc, params: dict, steps: int):
    """A per-scenario NumPy port of the method (docs/method.md) (float64, one scenario at a time,
    each step vectorised over headings and obstacles), as a port of the paper's MATLAB
    code runs. Returns (status codes, steps taken) per scenario; every run takes all
    ``steps`` steps (fixed workload) unless it collides or arrives."""
    from apfjax.potentials import heading_table

    u = heading_table(K)
    lam, w_a, w2, sigma = params["lam"], params["w_a"], params["w2"], params["sigma"]
    kappa, floor, stall_ratio, goal_ratio = params["kappa"], params["w2_floor_ratio"], params["stall_ratio"], params["goal_ratio"]
    status = np.full(len(sc), 2)
    taken = np.zeros(len(sc), dtype=int)
    for s in range(len(sc)):
        m = sc.obstacle_mask[s]
        o, r, infl = sc.obstacle_xy[s][m], sc.obstacle_radius[s][m], sc.obstacle_influence[s][m]
        R, g = sc.robot_radius[s], sc.goal[s]
        p = sc.start[s].copy()
        prev = None
        w2cur = w2
        for t in range(steps):
            c = p + lam * u  # (K, 2)
            ua = w_a * ((g - c) ** 2).sum(axis=1)
            if len(o):
                d2 = ((c[:, None, :] - o[None]) ** 2).sum(axis=2)  # (K, M)
                uob = w2cur * np.exp(-(d2 - R * R - r * r) / (sigma * infl) ** 2).max(axis=1)
            else:
                uob = 0.0
            k = int(np.argmin(ua + uob))
            nxt = c[k]
            stall = prev is not None and np.hypot(*(nxt - prev)) < stall_ratio * lam
            w2cur = max(kappa * w2cur, floor * w2) if stall else w2
            prev, p = p, nxt
            taken[s] = t + 1
            if len(o) and (np.hypot(*(p - o).T) < R + r).any():
                status[s] = 1
                break
            if np.hypot(*(p - g)) <= goal_ratio * lam:
                status[s] = 0
                break
    return status, taken


def numpy_batched(sc, params: dict, steps: int, dtype=np.float32):
    """The same method in NumPy, batched over scenarios: each step is a handful of
    (S, K, M) array operations. Runs every scenario for ``steps`` steps, freezing
    finished ones. Returns (status codes, steps taken)."""
    from apfjax.potentials import heading_table

    u = heading_table(K).astype(dtype)
    f = lambda v: np.asarray(v, dtype)  # noqa: E731
    lam, w_a, w2, sigma = (f(params[k]) for k in ("lam", "w_a", "w2", "sigma"))
    kappa, floor, stall_ratio, goal_ratio = (f(params[k]) for k in ("kappa", "w2_floor_ratio", "stall_ratio", "goal_ratio"))
    o, r, infl, mask = f(sc.obstacle_xy), f(sc.obstacle_radius), f(sc.obstacle_influence), sc.obstacle_mask
    R, g = f(sc.robot_radius), f(sc.goal)
    S = len(sc)
    p = f(sc.start).copy()
    prev = p.copy()
    w2cur = np.full(S, w2, dtype)
    status = np.full(S, -1)
    taken = np.zeros(S, dtype=int)
    inv = 1.0 / (sigma * infl) ** 2  # (S, M)
    ux, uy = u[:, 0], u[:, 1]
    for t in range(steps):
        # The same algebra as apfjax (docs/method.md, numerics): |c - o|^2 expanded, one exp per heading.
        gd = g - p  # (S, 2)
        ua = w_a * ((gd**2).sum(axis=1) + lam * lam)[:, None] - (2 * w_a * lam) * (gd[:, 0:1] * ux + gd[:, 1:2] * uy)
        d = p[:, None, :] - o  # (S, M, 2)
        base = np.where(mask, ((d**2).sum(axis=2) + lam * lam - (R * R)[:, None] - r * r) * inv, np.inf)  # (S, M)
        sx, sy = (2 * lam) * d[..., 0] * inv, (2 * lam) * d[..., 1] * inv
        x = (base[:, None, :] + sx[:, None, :] * ux[None, :, None] + sy[:, None, :] * uy[None, :, None]).min(axis=2) if o.shape[1] else np.full((S, len(u)), np.inf, dtype)
        uob = w2cur[:, None] * np.exp(-x)
        k = np.argmin(ua + uob, axis=1)
        nxt = p + lam * u[k]
        running = status < 0
        stall = (t > 0) & (np.hypot(*(nxt - prev).T) < stall_ratio * lam)
        w2next = np.where(stall, np.maximum(kappa * w2cur, floor * w2), w2)
        hit = (mask & (np.hypot(nxt[:, None, 0] - o[..., 0], nxt[:, None, 1] - o[..., 1]) < R[:, None] + r)).any(axis=1)
        home = np.hypot(*(nxt - g).T) <= goal_ratio * lam
        prev = np.where(running[:, None], p, prev)
        p = np.where(running[:, None], nxt, p)
        w2cur = np.where(running, w2next, w2cur)
        taken = np.where(running, t + 1, taken)
        status = np.where(running & hit, 1, np.where(running & home, 0, status))
    return np.where(status < 0, 2, status), taken


def scenario_steps_per_s(runs: int, steps: int, seconds: float) -> float:
    return runs * steps / seconds if seconds > 0 else math.inf


def numpy_careful(sc, params: dict, steps: int, dtype=np.float32, chunk: int = 1024):
    """The best batched NumPy of the adaptive method written here: headings on the last
    axis, the one-``exp``-per-heading min form with ``|c - o|^2`` expanded (docs/method.md,
    numerics), the min over obstacles folded one obstacle at a time into (chunk, K)
    buffers with in-place operations (no (S, K, M) temporary at all; ``chunk`` scenarios at a
    time so that the buffers stay in cache), every buffer allocated once.
    Same outputs as :func:`numpy_batched` (status codes, steps taken)."""
    from apfjax.potentials import heading_table

    u = heading_table(K).astype(dtype)
    ux, uy = u[:, 0].copy(), u[:, 1].copy()
    f = lambda v: np.asarray(v, dtype)  # noqa: E731
    lam, w_a, w2, sigma = (f(params[k]) for k in ("lam", "w_a", "w2", "sigma"))
    kappa, floor, stall_ratio, goal_ratio = (f(params[k]) for k in ("kappa", "w2_floor_ratio", "stall_ratio", "goal_ratio"))
    mask = sc.obstacle_mask
    o, r, infl = f(sc.obstacle_xy), f(sc.obstacle_radius), f(sc.obstacle_influence)
    R, g = f(sc.robot_radius), f(sc.goal)
    S, M = mask.shape
    p = f(sc.start).copy()
    prev = p.copy()
    w2cur = np.full(S, w2, dtype)
    status = np.full(S, -1)
    taken = np.zeros(S, dtype=int)
    inv = np.where(mask, 1.0 / (sigma * np.where(mask, infl, 1)) ** 2, 0).astype(dtype)  # (S, M)
    shift = (lam * lam - (R * R)[:, None] - r * r).astype(dtype)  # (S, M)
    two_lam = dtype(2) * lam
    x = np.empty((S, K), dtype)
    term = np.empty((S, K), dtype)
    total = np.empty((S, K), dtype)
    total_tmp = np.empty((S, K), dtype)
    for t in range(steps):
        gd = g - p  # (S, 2)
        # attractive: w_a (|g - p|^2 + lam^2) - 2 w_a lam u.(g - p)
        np.multiply((-two_lam * w_a) * gd[:, 0:1], ux, out=total)
        np.multiply((-two_lam * w_a) * gd[:, 1:2], uy, out=term)
        total += term
        total += (w_a * ((gd * gd).sum(axis=1) + lam * lam))[:, None]
        d = p[:, None, :] - o  # (S, M, 2)
        base = np.where(mask, ((d * d).sum(axis=2) + shift) * inv, np.inf).astype(dtype)  # (S, M)
        sx, sy = two_lam * d[..., 0] * inv, two_lam * d[..., 1] * inv
        x.fill(np.inf)
        for c0 in range(0, S, chunk):
            xc, tc, tc2 = x[c0:c0 + chunk], term[c0:c0 + chunk], total_tmp[c0:c0 + chunk]
            for m in range(M):
                np.multiply(sx[c0:c0 + chunk, m:m + 1], ux, out=tc)
                tc += base[c0:c0 + chunk, m:m + 1]
                np.multiply(sy[c0:c0 + chunk, m:m + 1], uy, out=tc2)
                tc += tc2
                np.minimum(xc, tc, out=xc)
        np.negative(x, out=x)
        np.exp(x, out=x)
        x *= w2cur[:, None]
        total += x
        k = np.argmin(total, axis=1)
        nxt = p + lam * u[k]
        running = status < 0
        stall = (t > 0) & (np.hypot(*(nxt - prev).T) < stall_ratio * lam)
        w2next = np.where(stall, np.maximum(kappa * w2cur, floor * w2), w2)
        dn = nxt[:, None, :] - o
        hit = (mask & ((dn * dn).sum(axis=2) < ((R[:, None] + r) ** 2))).any(axis=1)
        home = np.hypot(*(nxt - g).T) <= goal_ratio * lam
        prev = np.where(running[:, None], p, prev)
        p = np.where(running[:, None], nxt, p)
        w2cur = np.where(running, w2next, w2cur).astype(dtype)
        taken = np.where(running, t + 1, taken)
        status = np.where(running & hit, 1, np.where(running & home, 0, status))
    return np.where(status < 0, 2, status), taken
