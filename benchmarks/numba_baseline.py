"""A Numba baseline of the adaptive method: one scenario per thread, compiled loops.

The strongest CPU baseline written here outside JAX: ``@numba.njit(parallel=True)``
with ``numba.prange`` over chunks of scenarios (each chunk one thread's, its scratch
arrays allocated once), the same algebra as apfjax's kernel (docs/method.md, numerics:
the attractive term expanded, ``|c_k - o_i|^2`` expanded, one ``exp`` per heading of
``min_i x_i``), the first-minimum tie rule, and the stall / w2 (reset restore) /
collision / goal rules of :func:`common.numpy_careful` and apfjax, fixed workload (the
step budget ``min(steps, ceil(budget_ratio |g - start| / lam))``, ``budget_ratio`` huge).

Two options on top of the plain loops:

* ``cull``: an exact per-step cull of the obstacles that cannot be the minimum at any
  heading (:func:`_lower_bounds`; the same bits as without it, in either dtype).
* ``fast_exp`` (float32 only): a vectorisable Cephes-style ``exp`` (:func:`_exp_neg_f32`)
  instead of a libm call per heading.

Not part of the package: numba is the ``bench`` extra. Run from the repository root::

    python benchmarks/numba_baseline.py --check            # float64 decisions equal apfjax's, cull exact
    python benchmarks/numba_baseline.py --time [--scenarios 4096] [--steps 100]
"""

from __future__ import annotations

import argparse
import math
import time

import numba
import numpy as np

K = 120
PARAMS = dict(w_a=1.0, w2=300.0, sigma=0.75, lam=0.2, kappa=0.5, w2_floor_ratio=1e-3, stall_ratio=1.5, goal_ratio=1.0)
BUDGET_RATIO = 1e6  # the budget never ends a run: a fixed workload, as benchmarks/throughput.py

# consts layout (one array of the working dtype, so that every scalar in the kernel has that dtype)
_LAM, _WA, _W2, _SIGMA, _KAPPA, _FLOOR, _STALL, _GOAL, _BUDGET, _ZERO, _ONE1, _TWO, _MTWO, _INF, _TOL, _WIDE, _WIDE_ABS = range(17)

# ------------------------------------------------------------------ fast float32 exp

# Cephes expf (S. L. Moshier): exp(a) = 2^n exp(r), n = round(a / ln 2), r = a - n ln 2 with
# ln 2 in two parts (C1 exact in 9 bits, so n * C1 is exact for |n| < 2^15), exp(r) on
# |r| <= ln2 / 2 as 1 + r + r^2 P(r), P of degree 5 (a degree-7 polynomial in all).
_LOG2E = np.float32(1.44269504088896341)
_C1 = np.float32(0.693359375)
_C2 = np.float32(-2.12194440e-4)
_P0, _P1, _P2 = np.float32(1.9875691500e-4), np.float32(1.3981999507e-3), np.float32(8.3334519073e-3)
_P3, _P4, _P5 = np.float32(4.1665795894e-2), np.float32(1.6666665459e-1), np.float32(5.0000001201e-1)
_HALF, _ONE, _F0 = np.float32(0.5), np.float32(1.0), np.float32(0.0)
_LO = np.float32(-87.33654)  # below: 0 (np.exp gives subnormals down to -103.3; w2cur * those is far below any potential's ulp)
_HI = np.float32(88.0)  # above: clamped (never reached here: the exponents are >= -(R^2 + r^2) / (sigma s)^2)
_SCALE = np.float32(8388608.0)  # 2^23: n * 2^23 + 127 * 2^23 is the bit pattern of 2^n, exact in float32
_BIAS = np.float32(1065353216.0)  # 127 * 2^23


@numba.njit(fastmath=False, cache=True)
def _exp_neg_f32(x, out, bits):
    """``out[k] = exp(-x[k])`` for float32 ``x`` (K,), ``+inf`` giving 0; ``bits``: (K,)
    int32 scratch. Two branch-free loops that LLVM vectorises (8 lanes, AVX2): the range
    reduction, the polynomial and the bit pattern of ``2^n`` (formed in float32, where
    ``n 2^23 + 127 2^23`` is exact, then converted), then the scale by ``2^n`` through an
    int32 -> float32 view of the scratch.

    Measured max relative error against ``np.exp`` in float64 (:func:`exp_error`, 2e7
    float32 arguments ``a = -x`` in [-87.3, 30], half random, half an even grid): 8.2e-8,
    about 0.7 of a float32 ulp (libm ``expf``, which the kernel's float32 ``np.exp`` calls:
    6.0e-8; NumPy's own float32 ``np.exp``: 2.1e-7). Below ``a = -87.34`` it gives 0 where
    ``expf`` gives subnormals down to -103.3: ``w2cur`` times those is far below one ulp
    of any total potential here.
    """
    fbits = bits.view(np.float32)
    for k in range(x.shape[0]):
        a = -x[k]
        a = max(min(a, _HI), _LO)
        n = np.floor(a * _LOG2E + _HALF)
        r = (a - n * _C1) - n * _C2
        z = r * r
        # 1 + r + z P(r), P's degree 5 by Estrin's scheme (a shorter dependency chain than Horner's)
        q0 = _P5 + _P4 * r
        q1 = _P3 + _P2 * r
        q2 = _P1 + _P0 * r
        y = (z * (q0 + z * (q1 + z * q2)) + r) + _ONE
        bits[k] = np.int32(n * _SCALE + _BIAS)
        out[k] = y
    for k in range(x.shape[0]):
        out[k] = out[k] * fbits[k] if -x[k] >= _LO else _F0


@numba.njit(fastmath=False, cache=True)
def _exp_neg_array(x):
    out = np.empty_like(x)
    bits = np.empty(x.shape[0], np.int32)
    _exp_neg_f32(x, out, bits)
    return out


@numba.njit(fastmath=False, cache=True)
def _exp_libm_array(a):
    out = np.empty_like(a)
    for k in range(a.shape[0]):
        out[k] = np.exp(a[k])  # what the kernel's np.exp calls in float32 (libm expf)
    return out


def exp_error(lo: float = -87.3, hi: float = 30.0, n: int = 10_000_000, seed: int = 0) -> dict:
    """Max relative error of :func:`_exp_neg_f32`, of libm's ``expf`` (the kernel's float32
    ``np.exp``) and of NumPy's float32 ``np.exp`` against ``np.exp`` in float64, over
    ``exp(a)``, ``a`` in [lo, hi]: ``n`` random float32 plus an even grid of the same size.
    Exponents here run from about -(R^2 + r^2) / (sigma s)^2 (a candidate inside an
    obstacle) up, so ``exp(-x)`` needs ``a <= 30`` or so; below -87.3 the fast exp gives 0."""
    rng = np.random.default_rng(seed)
    a = np.concatenate([rng.uniform(lo, hi, n), np.linspace(lo, hi, n)]).astype(np.float32)
    exact = np.exp(a.astype(np.float64))
    rel = lambda v: float(np.max(np.abs(v.astype(np.float64) - exact) / exact))  # noqa: E731
    return {"range": (lo, hi), "arguments": int(a.size), "fast exp": rel(_exp_neg_array(-a)), "libm expf": rel(_exp_libm_array(a)),
            "numpy float32 exp": rel(np.exp(a))}


# ------------------------------------------------------------------ the kernel


@numba.njit(fastmath=False, cache=True, inline="always")
def _pair(b, sx, sy, ux, uy):
    """The exponent of one (obstacle, heading) pair, as apfjax forms it: ``b + sx ux + sy uy``
    left to right (no fused multiply-add: fastmath off)."""
    return (b + sx * ux) + sy * uy


@numba.njit(fastmath=False, cache=True)
def _fold_pairs(src, dst, b, sx, sy, count, ux, uy):
    """Fold obstacles ``0 .. count-1`` (``count`` even; a padding slot is ``(inf, 0, 0)``)
    into the running per-heading min ``src`` (K,), two obstacles a pass, each pass writing
    the other buffer; returns the buffer that holds the result.

    The ping-pong keeps every store unconditional: ``x[k] = v if v < x[k] else x[k]`` in
    place is compiled to a masked store (``vmaskmovps``), which measured 6 times slower per
    pair on this AMD CPU than a select into the other buffer, two obstacles a pass."""
    for i in range(0, count, 2):
        b0, sx0, sy0, b1, sx1, sy1 = b[i], sx[i], sy[i], b[i + 1], sx[i + 1], sy[i + 1]
        for k in range(ux.shape[0]):
            u, w = ux[k], uy[k]
            v0 = _pair(b0, sx0, sy0, u, w)
            v1 = _pair(b1, sx1, sy1, u, w)
            m = v0 if v0 < v1 else v1
            cur = src[k]
            dst[k] = m if m < cur else cur
        src, dst = dst, src
    return src


@numba.njit(fastmath=False, cache=True)
def _run_scenario(s, start, goal, R, ox, oy, r2, inv, gap, n, ux, uy, c, steps, fast_exp, cull, record,
                  status_out, steps_out, stalls_out, headings_out, evaluated_out,
                  ua, xa, xb, tot, bits, b, sx, sy, lb, ub, kb, ksx, ksy, dd, reach2, touch):
    """One scenario, all its steps. The present obstacles are ``ox[:n]`` ... (compacted);
    the scratch arrays (obstacle ones of M + 1 slots, for the padding slot) are the calling
    thread's."""
    Kh = ux.shape[0]
    lam, w_a, w2 = c[_LAM], c[_WA], c[_W2]
    kappa, floor, stall_ratio, goal_ratio = c[_KAPPA], c[_FLOOR], c[_STALL], c[_GOAL]
    zero, two, mtwo, inf, tol = c[_ZERO], c[_TWO], c[_MTWO], c[_INF], c[_TOL]
    lam2 = lam * lam
    two_lam = two * lam
    slope_a = (mtwo * w_a) * lam
    R2 = R * R
    gx, gy = goal[0], goal[1]
    px, py = start[0], start[1]
    qx, qy = px, py  # p_prev
    w2cur = w2
    dgx0, dgy0 = gx - px, gy - py
    dist0 = np.sqrt(dgx0 * dgx0 + dgy0 * dgy0)
    raw = math.ceil((c[_BUDGET] * dist0) / lam)
    budget = steps if raw >= steps else int(raw)
    status = -1
    taken = 0
    stalls = 0
    evaluated = 0
    floor_w2 = floor * w2
    stall_len = stall_ratio * lam
    goal_len = goal_ratio * lam
    padded = n + n % 2
    j = 0  # cull: the obstacle of least upper bound at the last step
    b[n], sx[n], sy[n] = inf, zero, zero  # the padding slot of an odd count (no cull)
    for t in range(budget):
        # attractive: w_a (|g - p|^2 + lam^2) - 2 w_a lam u.(g - p)
        dgx, dgy = gx - px, gy - py
        offset = w_a * ((dgx * dgx + dgy * dgy) + lam2)
        ax, ay = slope_a * dgx, slope_a * dgy
        for k in range(Kh):
            ua[k] = (offset + ax * ux[k]) + ay * uy[k]
        # obstacle exponents b_i + sx_i ux + sy_i uy; x: their min over the present obstacles
        for i in range(n):
            dx, dy = px - ox[i], py - oy[i]
            dd[i] = dx * dx + dy * dy
            b[i] = (((dd[i] + lam2) - R2) - r2[i]) * inv[i]
            sx[i] = (two_lam * dx) * inv[i]
            sy[i] = (two_lam * dy) * inv[i]
        for k in range(Kh):
            xa[k] = inf
        near = 0
        if not cull:
            x = _fold_pairs(xa, xb, b, sx, sy, padded, ux, uy)
            evaluated += n
        elif n > 0:
            # Bounds on every computed exponent of obstacle i over the headings (see
            # _lower_bounds): lb_i <= x_i(k) <= ub_i. Any ub_j bounds min_i x_i(k) from above
            # at every k, so an obstacle with lb_i > ub_j is never a minimum. j: the obstacle
            # of least ub at the last step (ub's argmin is tracked on the way).
            for i in range(n):
                si = np.sqrt(sx[i] * sx[i] + sy[i] * sy[i])
                slack = tol * (abs(b[i]) + si)
                lb[i] = (b[i] - si) - slack
                ub[i] = (b[i] + si) + slack
            hi = ub[j]
            kept = 0
            for i in range(n):
                if lb[i] <= hi:
                    kb[kept], ksx[kept], ksy[kept] = b[i], sx[i], sy[i]
                    kept += 1
                if ub[i] < ub[j]:
                    j = i
                if dd[i] < reach2[i]:  # can be touched by this step
                    touch[near] = i
                    near += 1
            kb[kept], ksx[kept], ksy[kept] = inf, zero, zero
            x = _fold_pairs(xa, xb, kb, ksx, ksy, kept + kept % 2, ux, uy)
            evaluated += kept
        else:
            x = xa
        # obstacle term w2cur exp(-x), exactly 0 when w2cur == 0; total; first minimum
        if w2cur > zero:
            if fast_exp:
                _exp_neg_f32(x, tot, bits)
                for k in range(Kh):
                    tot[k] = ua[k] + w2cur * tot[k]
            else:
                for k in range(Kh):
                    tot[k] = ua[k] + w2cur * np.exp(-x[k])
        else:
            for k in range(Kh):
                tot[k] = ua[k] + zero
        best = 0
        bv = tot[0]
        for k in range(1, Kh):  # the first minimum (a strict <)
            if tot[k] < bv:
                bv = tot[k]
                best = k
        nx, ny = px + lam * ux[best], py + lam * uy[best]
        # status: collided (strict), then reached
        hits = 0
        if cull:  # only the obstacles this step can reach (reach2: see _lower_bounds)
            for q in range(near):
                i = touch[q]
                dx, dy = nx - ox[i], ny - oy[i]
                hits += 1 if np.sqrt(dx * dx + dy * dy) < gap[i] else 0
        else:
            for i in range(n):
                dx, dy = nx - ox[i], ny - oy[i]
                hits += 1 if np.sqrt(dx * dx + dy * dy) < gap[i] else 0
        ex, ey = nx - gx, ny - gy
        reached = np.sqrt(ex * ex + ey * ey) <= goal_len
        fx, fy = nx - qx, ny - qy
        stall = t > 0 and np.sqrt(fx * fx + fy * fy) < stall_len
        if stall:
            stalls += 1
        taken = t + 1
        if record:
            headings_out[s, t] = best
        qx, qy = px, py
        px, py = nx, ny
        if hits:
            status = 1
            break
        if reached:
            status = 0
            break
        if stall:
            lowered = kappa * w2cur
            w2cur = lowered if lowered > floor_w2 else floor_w2
        else:
            w2cur = w2
    status_out[s] = 2 if status < 0 else status
    steps_out[s] = taken
    stalls_out[s] = stalls
    evaluated_out[s] = evaluated


@numba.njit(parallel=True, fastmath=False, cache=True)
def _rollout_kernel(start, goal, R, oxy, orad, oinfl, omask, ux, uy, c, steps, fast_exp, cull, record, chunks,
                    status_out, steps_out, stalls_out, headings_out, evaluated_out):
    S, M = omask.shape
    Kh = ux.shape[0]
    dt = ux.dtype
    sigma = c[_SIGMA]
    for ch in numba.prange(chunks):
        # one thread's scratch, allocated once for its chunk of scenarios
        ua = np.empty(Kh, dt)
        xa = np.empty(Kh, dt)
        xb = np.empty(Kh, dt)
        tot = np.empty(Kh, dt)
        bits = np.empty(Kh, np.int32)
        ox = np.empty(M + 1, dt)
        oy = np.empty(M + 1, dt)
        r2 = np.empty(M + 1, dt)
        inv = np.empty(M + 1, dt)
        gap = np.empty(M + 1, dt)
        b = np.empty(M + 1, dt)
        sx = np.empty(M + 1, dt)
        sy = np.empty(M + 1, dt)
        lb = np.empty(M + 1, dt)
        ub = np.empty(M + 1, dt)
        kb = np.empty(M + 1, dt)
        ksx = np.empty(M + 1, dt)
        ksy = np.empty(M + 1, dt)
        dd = np.empty(M + 1, dt)
        reach2 = np.empty(M + 1, dt)
        touch = np.empty(M + 1, np.int64)
        lo = ch * S // chunks
        hi = (ch + 1) * S // chunks
        for s in range(lo, hi):
            n = 0
            for i in range(M):
                if omask[s, i]:
                    ox[n] = oxy[s, i, 0]
                    oy[n] = oxy[s, i, 1]
                    r2[n] = orad[s, i] * orad[s, i]
                    w = sigma * oinfl[s, i]
                    inv[n] = c[_ONE1] / (w * w)  # 1 / (sigma s_i)^2
                    gap[n] = R[s] + orad[s, i]
                    reach = (gap[n] + c[_LAM]) * c[_WIDE] + c[_WIDE_ABS]
                    reach2[n] = reach * reach
                    n += 1
            _run_scenario(s, start[s], goal[s], R[s], ox, oy, r2, inv, gap, n, ux, uy, c, steps, fast_exp, cull, record,
                          status_out, steps_out, stalls_out, headings_out, evaluated_out,
                          ua, xa, xb, tot, bits, b, sx, sy, lb, ub, kb, ksx, ksy, dd, reach2, touch)


def rollout_numba(sc, params: dict, steps: int, dtype=np.float32, fast_exp: bool = True, cull: bool = True,
                  details: bool = False, budget_ratio: float = BUDGET_RATIO):
    """Roll out every scenario of ``sc`` (:class:`apfjax.scenarios.Scenarios`) for at most
    ``steps`` steps at ``params`` (the keys of :data:`PARAMS`), adaptive variant, reset
    restore. Returns ``(status, steps)`` (S,) as :func:`common.numpy_careful` (0 reached,
    1 collided, 2 timeout); with ``details``, also ``stall_events`` (S,), ``headings``
    (S, steps) int16 (-1 after a run ends) and ``evaluated`` (S,), the (obstacle, step)
    pairs evaluated at every heading (what the cull saves). ``fast_exp`` is used only in
    float32; float64 always calls ``np.exp``."""
    from apfjax.potentials import heading_table

    dtype = np.dtype(dtype).type
    f = lambda v: np.ascontiguousarray(np.asarray(v, dtype))  # noqa: E731
    u = heading_table(K).astype(dtype)
    c = np.zeros(17, dtype)
    for slot, name in ((_LAM, "lam"), (_WA, "w_a"), (_W2, "w2"), (_SIGMA, "sigma"), (_KAPPA, "kappa"), (_FLOOR, "w2_floor_ratio"),
                       (_STALL, "stall_ratio"), (_GOAL, "goal_ratio")):
        c[slot] = params[name]
    c[_BUDGET], c[_ZERO], c[_ONE1], c[_TWO], c[_MTWO], c[_INF] = budget_ratio, 0.0, 1.0, 2.0, -2.0, np.inf
    c[_TOL] = 64 * np.finfo(dtype).eps  # the exponent bounds' slack (_lower_bounds)
    c[_WIDE], c[_WIDE_ABS] = 1 + 1e-3, 1e-3  # the reach of a step, widened (_lower_bounds)
    S, M = sc.obstacle_mask.shape
    status = np.empty(S, np.int32)
    taken = np.empty(S, np.int32)
    stalls = np.empty(S, np.int32)
    evaluated = np.empty(S, np.int64)
    headings = np.full((S, steps) if details else (1, 1), -1, np.int16)
    chunks = max(1, min(S, 8 * numba.get_num_threads()))
    _rollout_kernel(f(sc.start), f(sc.goal), f(sc.robot_radius), f(sc.obstacle_xy), f(sc.obstacle_radius), f(sc.obstacle_influence),
                    np.ascontiguousarray(sc.obstacle_mask), u[:, 0].copy(), u[:, 1].copy(), c, int(steps),
                    bool(fast_exp and dtype is np.float32), bool(cull), bool(details), chunks, status, taken, stalls, headings, evaluated)
    if details:
        return status, taken, stalls, headings, evaluated
    return status, taken


def _lower_bounds():
    """Why the cull is exact (documentation only).

    At position p, obstacle i's exponent at heading k is computed as
    ``v_ik = fl(fl(b_i + fl(sx_i ux_k)) + fl(sy_i uy_k))`` from the per-step numbers
    ``b_i, sx_i, sy_i`` (the same numbers and the same expression with and without the
    cull: :func:`_pair`, no fused multiply-add). In exact arithmetic
    ``|sx ux + sy uy| <= |s| |u_k|`` and ``|u_k| <= 1 + eps`` (the table rounded to the
    dtype); the three roundings move the value by at most
    ``~3 eps (|b| + |sx ux| + |sy uy|) <= 3 eps (|b| + 1.5 |s|)``. So for every k
    ``b_i - |s_i| - 8 eps (|b_i| + |s_i|) <= v_ik <= b_i + |s_i| + 8 eps (|b_i| + |s_i|)``,
    and ``lb_i = (b_i - |s_i|) - 64 eps (|b_i| + |s_i|)``, ``ub_i = (b_i + |s_i|) + 64 eps (...)``,
    computed with their own few roundings (``|s_i|`` by a sqrt, a few eps relative), still
    bracket every ``v_ik``.
    For any obstacle j, ``ub_j >= v_jk >= min_i v_ik`` at every k. An obstacle with
    ``lb_i > ub_j`` has ``v_ik > ub_j >= v_jk`` at every k: it is never the minimum (j is
    kept, as ``lb_j <= b_j <= ub_j``), and leaving it out leaves each heading's min, a
    value (the order of a min of non-NaN numbers does not change it; ``-0`` and ``+0``
    both give ``exp(0) = 1``), exactly as it was. So the potentials, headings, statuses are
    the same bits. j is the obstacle of least ``ub`` at the step before (any j is exact; a
    good one keeps few: about 1.3 of 10 and 3.4 of 100 per step in the benchmark scenes).

    The collision test after the step looks only at the obstacles with
    ``|p - o_i|^2 < ((R + r_i + lam) (1 + 1e-3) + 1e-3)^2``: a step of length ``lam``
    cannot come within ``R + r_i`` of the others, by a margin far above the rounding of
    ``p + lam u``, the squares and the sqrt (for coordinates below about 1e3 in float32).
    """


# ------------------------------------------------------------------ check and timing


def _apfjax_rollout(sc, steps, dtype):
    import apfjax

    return apfjax.rollout(sc, apfjax.Params(**PARAMS, budget_ratio=BUDGET_RATIO), max_steps=steps, dtype=dtype, trajectories=True)


def dense_scenes(n: int, seed: int = 0, capacity: int = 100):
    """``n`` crowded scenes for the cull's exactness: 60 to ``capacity`` obstacles (the rest
    padding slots) of radius 0.1 to 0.6 and influence 0.5 to 2 in a 10 x 10 arena, robot
    radius 0.1 to 0.4, start and goal clear of them."""
    from apfjax.scenarios import Scenarios

    rng = np.random.default_rng(seed)
    records = []
    for i in range(n):
        R = float(rng.uniform(0.1, 0.4))
        start, goal = rng.uniform(0, 2, 2), rng.uniform(8, 10, 2)
        obstacles = []
        for _ in range(int(rng.integers(60, capacity + 1))):
            x, y, r, s = *rng.uniform(0, 10, 2), rng.uniform(0.1, 0.6), rng.uniform(0.5, 2.0)
            if min(np.hypot(x - start[0], y - start[1]), np.hypot(x - goal[0], y - goal[1])) > R + r + 0.05:
                obstacles.append([float(x), float(y), float(r), float(s)])
        records.append({"name": f"dense{i}", "start": start.tolist(), "goal": goal.tolist(), "robot_radius": R, "obstacles": obstacles})
    return Scenarios.from_records(records, capacity=capacity)


def check_dense(n: int = 200, steps: int = 150) -> dict:
    """Crowded scenes (:func:`dense_scenes`) at the benchmark parameters and at wide fields
    (sigma 1.5, w2 100: many obstacles near the min at once): float64 decisions equal
    apfjax's; the cull changes no bit in float64 or float32 (np.exp and fast exp)."""
    import apfjax

    out = {}
    sc = dense_scenes(n, seed=7)
    for label, params in (("benchmark params", PARAMS), ("sigma 1.5, w2 100", {**PARAMS, "sigma": 1.5, "w2": 100.0})):
        ref = apfjax.rollout(sc, apfjax.Params(**params, budget_ratio=BUDGET_RATIO), max_steps=steps, dtype="float64", trajectories=True)
        full = rollout_numba(sc, params, steps, np.float64, cull=False, details=True)
        culled = rollout_numba(sc, params, steps, np.float64, cull=True, details=True)
        equal_ref = int(np.sum((full[0] == ref.status) & (full[1] == ref.steps) & (full[2] == ref.stall_events) & (full[3] == ref.heading).all(axis=1)))
        same = {"float64": all(np.array_equal(a, b) for a, b in zip(full[:4], culled[:4]))}
        for fast in (False, True):
            a = rollout_numba(sc, params, steps, np.float32, fast_exp=fast, cull=False, details=True)
            b = rollout_numba(sc, params, steps, np.float32, fast_exp=fast, cull=True, details=True)
            same[f"float32{' fast exp' if fast else ''}"] = all(np.array_equal(p, q) for p, q in zip(a[:4], b[:4]))
        row = {"dense scenes": label, "scenarios": n, "steps": steps, "statuses (reached, collided, timeout)": np.bincount(full[0], minlength=3).tolist(),
               "stall events": int(full[2].sum()), "f64 runs equal apfjax (status, steps, stalls, every heading)": f"{equal_ref}/{n}",
               "cull == no cull (bits)": same, "f64 pairs evaluated, cull / all": float(culled[4].sum() / full[4].sum())}
        out[label] = row
        for key, value in row.items():
            print(f"  {key}: {value}")
        print(flush=True)
        assert equal_ref == n, f"dense, {label}: float64 decisions differ from apfjax ({equal_ref}/{n} runs equal)"
        assert all(same.values()), f"dense, {label}: the cull changed a result {same}"
    return out


def check(n: int = 300, steps: int = 150) -> dict:
    """float64: every decision equal apfjax's; cull on and off the same bits (both dtypes);
    float32: agreement fractions. Asserts the exact parts, returns the counts."""
    import common

    out = {}
    for M in (10, 100):
        sc = common.scenarios(n, M, seed=1000 + M)
        ref = _apfjax_rollout(sc, steps, "float64")
        st, tk, sl, hd, ev_full = rollout_numba(sc, PARAMS, steps, np.float64, cull=False, details=True)
        st_c, tk_c, sl_c, hd_c, ev_c = rollout_numba(sc, PARAMS, steps, np.float64, cull=True, details=True)
        same_ref = (np.array_equal(st, ref.status) and np.array_equal(tk, ref.steps) and np.array_equal(sl, ref.stall_events)
                    and np.array_equal(hd, ref.heading))
        runs_equal = int(np.sum((st == ref.status) & (tk == ref.steps) & (sl == ref.stall_events) & (hd == ref.heading).all(axis=1)))
        same_cull = np.array_equal(st, st_c) and np.array_equal(tk, tk_c) and np.array_equal(sl, sl_c) and np.array_equal(hd, hd_c)
        r32 = _apfjax_rollout(sc, steps, "float32")
        a = rollout_numba(sc, PARAMS, steps, np.float32, fast_exp=False, cull=False, details=True)
        b = rollout_numba(sc, PARAMS, steps, np.float32, fast_exp=False, cull=True, details=True)
        e = rollout_numba(sc, PARAMS, steps, np.float32, fast_exp=True, cull=True, details=True)
        agree = lambda p, q: float(np.mean((p[0] == q[0]) & (p[1] == q[1])))  # noqa: E731
        ref32 = (r32.status, r32.steps)
        row = {
            "obstacles": M, "scenarios": n, "steps": steps,
            "f64 runs equal apfjax (status, steps, stalls, every heading)": f"{runs_equal}/{n}",
            "f64 cull == no cull (bits)": same_cull,
            "f64 pairs evaluated, cull / all": float(ev_c.sum() / ev_full.sum()),
            "f32 cull == no cull (bits)": all(np.array_equal(p, q) for p, q in zip(a[:4], b[:4])),
            "f32 fast exp vs np.exp (status, steps)": agree(e, b),
            "f32 np.exp vs apfjax f32": agree(b, ref32),
            "f32 fast exp vs apfjax f32": agree(e, ref32),
            "f32 headings equal, fast exp vs np.exp (runs)": float(np.mean((e[3] == b[3]).all(axis=1))),
            "f32 headings equal, np.exp vs apfjax (runs)": float(np.mean((b[3] == r32.heading).all(axis=1))),
        }
        out[M] = row
        for key, value in row.items():
            print(f"  {key}: {value}")
        print(flush=True)
        assert same_ref, f"M={M}: float64 decisions differ from apfjax ({runs_equal}/{n} runs equal)"
        assert same_cull and row["f32 cull == no cull (bits)"], f"M={M}: the cull changed a result"
    return out


def time_all(scenarios: int = 4096, steps: int = 100, repeats: int = 3) -> list[dict]:
    """float32 scenario-steps/s of apfjax (benchmarks/throughput.py's compiled fixed-workload
    runner) and the Numba variants, interleaved in one process, best of ``repeats`` (wall
    time, and process CPU time: per CPU-second is the fairer figure on a loaded machine)."""
    import common
    from throughput import apfjax_runner  # the same parameters (PARAMS) and fixed workload

    variants = {"numba": dict(cull=False, fast_exp=False), "numba cull": dict(cull=True, fast_exp=False),
                "numba cull + fast exp": dict(cull=True, fast_exp=True), "numba fast exp": dict(cull=False, fast_exp=True)}
    rows = []
    for M in (10, 100):
        sc = common.scenarios(scenarios, M, seed=M)
        run_jax, compile_s = apfjax_runner(sc, steps)
        run_jax()
        fns = {"apfjax": run_jax}
        for name, kw in variants.items():
            fns[name] = (lambda kw=kw: rollout_numba(sc, PARAMS, steps, np.float32, **kw))
            fns[name]()  # warm
        best = {name: math.inf for name in fns}
        cpu = {name: math.inf for name in fns}
        for _ in range(repeats):  # interleaved
            for name, fn in fns.items():
                common.settle()  # the last contender's worker threads idle first
                t, c = time.perf_counter(), time.process_time()
                fn()
                best[name] = min(best[name], time.perf_counter() - t)
                cpu[name] = min(cpu[name], time.process_time() - c)
        rate = {name: scenarios * steps / s for name, s in best.items()}
        per_cpu = {name: scenarios * steps / s for name, s in cpu.items()}
        for name in fns:
            rows.append({"obstacles": M, "implementation": name, "M scenario-steps/s": f"{rate[name] / 1e6:.3f}",
                         "x apfjax": f"{rate[name] / rate['apfjax']:.2f}", "M per CPU-s": f"{per_cpu[name] / 1e6:.3f}",
                         "x apfjax (CPU)": f"{per_cpu[name] / per_cpu['apfjax']:.2f}", "best s": f"{best[name]:.3f}",
                         "compile s": f"{compile_s:.1f}" if name == "apfjax" else ""})
            print(f"M={M} {name}: {rate[name] / 1e6:.3f} M/s ({rate[name] / rate['apfjax']:.2f}x apfjax), "
                  f"{per_cpu[name] / 1e6:.3f} M per CPU-s ({per_cpu[name] / per_cpu['apfjax']:.2f}x)", flush=True)
    return rows


def compile_time() -> float:
    """Seconds to compile (or load from numba's cache) the kernel for both dtypes on a tiny batch."""
    import common

    sc = common.scenarios(2, 3, seed=0)
    t = time.perf_counter()
    for dt in (np.float32, np.float64):
        rollout_numba(sc, PARAMS, 2, dt, details=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="decisions against apfjax (float64), cull exactness, float32 agreement")
    ap.add_argument("--time", action="store_true", help="float32 throughput against apfjax at 10 and 100 obstacles")
    ap.add_argument("--exp-error", action="store_true", help="the fast exp's max relative error against np.exp in float64")
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--check-scenarios", type=int, default=300)
    ap.add_argument("--check-steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import common

    common.setup()  # one JAX CPU device per core, as the other benchmarks
    print(f"compile (or cache load), both dtypes: {compile_time():.2f} s", flush=True)
    print(f"numba {numba.__version__}, {numba.get_num_threads()} threads, {numba.threading_layer()} threading layer", flush=True)
    if args.exp_error:
        print(exp_error())
    if args.check:
        check(args.check_scenarios, args.check_steps)
        check_dense(max(1, args.check_scenarios * 2 // 3), args.check_steps)
    if args.time:
        rows = time_all(args.scenarios, args.steps, args.repeats)
        print()
        print(common.table(rows, ["obstacles", "implementation", "M scenario-steps/s", "x apfjax", "M per CPU-s", "x apfjax (CPU)", "best s", "compile s"]))
        path = common.write("numba_baseline", {"scenarios": args.scenarios, "steps": args.steps, "rows": rows})
        print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
