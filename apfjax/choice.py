"""The heading choice: the heading table as a compile-time constant, the total potential
over the headings, its first minimum, and for ``B`` lanes at one step the choice with the
exact per-step obstacle cull of the adaptive variant.

At position ``p`` slot ``i``'s exponent at heading ``u`` is ``b_i + s_i . u`` (docs/method.md,
numerics), so its computed values over all headings lie in ``[lo_i, hi_i] = b_i -+ (|s_i| +
slack_i)``. A slot with ``lo_i`` above ``H = min_j hi_j`` is above slot ``j``'s exponent at
every heading and never the minimum. :func:`choose_headings` keeps each lane's first
``capacity`` remaining slots in slot order and evaluates the potential over those only; the
minimum over them is the same bits as over every slot (a min is exact in any order, and
each kept term is the same expression of the same numbers), so the heading is too. A
running lane with more remaining slots is chosen again on every slot, a few lanes at a
time (gathered, then scattered back): results never depend on the capacity, only the
speed does.

XLA:CPU fuses a cheap value into each loop that reads it, and computes it again for every
element it writes there: the arrays that several loops, or one loop once per heading,
read are made once by :func:`made_once`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from apfjax import potentials

if TYPE_CHECKING:
    from apfjax.culling import Slots
    from apfjax.params import Params
    from apfjax.scenarios import ScenarioBatch

# Measured (float32, random scenes of 10 obstacles in a 20 x 20 arena, 100 steps): a running
# lane keeps 1.27 slots on average; 2.6% of the lane-steps keep more than 2, 0.15% more than
# 3, fewer than 0.01% more than 4 (at most 5). At 100 obstacles in that arena (ten times denser), 8% keep more than 4.
# apfjax.rollout's work queue (4,096 of those scenes, AMD EPYC with AVX-512, 2 cores) against every slot:
# 1.19x at 10 obstacles, 1.23x at 14, 1.15x at 20 with 4 slots a lane (3 slots: 1.14x, 1.17x,
# 1.13x; 2 slots at 10: 1.07x), and 1.0x at 7.
STEP_CAPACITY = 4  # slots a lane keeps at each step
STEP_CULL_ABOVE = 7  # the adaptive variant's choice on more slots than this is culled
SLACK = 64  # the bounds' widening, in eps of the working dtype times |b| + |s|
FIX_SHARE = 32  # lanes with more remaining slots are chosen again this share of the batch at a time
MIN_FIX_LANES = 8


def step_capacity(M: int, params: Params, cull="auto") -> int | None:
    """The slots a lane keeps at a step on ``M`` obstacle slots, or None (every slot).

    cull: the programs' culling argument (:func:`apfjax.culling.choose_layout`): ``0``,
    ``None`` or ``False`` turns this cull off too. Only the adaptive variant is culled, and
    only on more than :data:`STEP_CULL_ABOVE` slots (on fewer it was measured not to pay)."""
    if not cull or params.variant != "adaptive" or M <= max(STEP_CULL_ABOVE, STEP_CAPACITY):
        return None
    return STEP_CAPACITY


def heading_constant(K: int, dtype):
    """(K, 2) the heading table of :func:`potentials.heading_table`, made inside the
    traced program so that it is a compile-time constant: XLA then folds the headings
    into the compiled potential, which runs about 1.7 times faster than with the table
    passed in as a runtime argument."""
    return jnp.asarray(potentials.heading_table(K), dtype=dtype)


def total_potential(p, w2cur, scenario: ScenarioBatch, params: Params, headings):
    """(K,) attractive + obstacle potential at the candidates ``p + lam * u_k``.

    p: (2,), w2cur: (), headings: (K, 2); ``params.variant`` picks the obstacle term.
    """
    u_a = potentials.attractive(p, scenario, params, headings)
    if params.variant == "adaptive":
        x = potentials.adaptive_exponent(p, scenario, params, headings)
        return u_a + potentials.adaptive_obstacle(x, w2cur)
    return u_a + potentials.traditional_obstacle(p, scenario, params, headings)


def first_argmin(u):
    """() int32 index of the first minimum of u: (K,). Ties go to the lowest k.

    A sequential scan over the headings (keep the running best, replace it only when
    strictly smaller), unrolled, so that under ``vmap`` it is one fused elementwise loop
    over the batch. XLA:CPU compiles ``jnp.argmin`` (a variadic value/index reduction),
    and even a min followed by a min of matching indices, to reductions along the short
    heading axis that cost several times more.
    """
    cols = potentials.rows(u)
    best = cols[0]
    k = jnp.zeros((), jnp.int32)
    for j in range(1, len(cols)):
        better = cols[j] < best
        k = jax.lax.select(better, jnp.full((), j, jnp.int32), k)
        best = jax.lax.select(better, cols[j], best)
    return k


def full_choice(p, w2cur, scenario: ScenarioBatch, params: Params):
    """() int32 the first heading of least total potential over every obstacle slot (ties
    to the lowest index). p: (2,), w2cur: (); one scenario, scalar params."""
    return first_argmin(total_potential(p, w2cur, scenario, params, heading_constant(params.K, p.dtype)))


def choose_headings(p, w2cur, active, scenario: ScenarioBatch, slots: Slots, params: Params, capacity: int | None):
    """(B,) int32: each lane's :func:`full_choice`, on at most ``capacity`` remaining slots
    a lane (:func:`step_capacity`; None: every slot).

    p: (B, 2), w2cur: (B,), active: (B,) bool, the lanes still stepping (a finished lane's
    choice is not used, so it never costs a second pass); scenario: (B,)-leading, slots: its
    obstacles slot-major (:class:`apfjax.culling.Slots`, (M, B) leaves), params: (B,) leaves.
    """
    M, B = slots.mask.shape
    if capacity is None:
        return jax.vmap(full_choice)(p, w2cur, scenario, params)
    picked, more = remaining_slots(p, slots, scenario.robot_radius, params, capacity)
    k = _first_least(p, w2cur, scenario, params, slots, picked)
    again = more & active
    R = min(B, max(MIN_FIX_LANES, B // FIX_SHARE))

    def fix(carry):  # up to R lanes with more remaining slots, chosen again on every slot
        k, again = carry
        idx = jnp.nonzero(again, size=R, fill_value=B)[0]
        safe = jnp.minimum(idx, B - 1)
        take = lambda a: a[safe]  # noqa: E731
        sub = jax.vmap(full_choice)(take(p), take(w2cur), jax.tree.map(take, scenario), jax.tree.map(take, params))
        return k.at[idx].set(sub, mode="drop"), again.at[idx].set(False, mode="drop")

    k, _ = jax.lax.while_loop(lambda c: jnp.any(c[1]), fix, (k, again))
    return k


def remaining_slots(p, slots: Slots, robot_radius, params: Params, capacity: int):
    """((capacity, B), (B,)): each lane's first ``capacity`` slots that can be the exponent's
    minimum at some heading, as slot numbers in the working dtype (``M``: none), and
    whether it has more than that (bool). p: (B, 2), robot_radius: (B,), params: (B,) leaves.

    The bounds are widened by :data:`SLACK` eps relative, far more than the rounding of
    ``b + sx ux + sy uy`` and of the bounds themselves; ``|s|`` is bounded by
    ``2 lam |p - o| / (sigma s)^2``."""
    M, B = slots.mask.shape
    dtype = p.dtype
    eps = jnp.finfo(dtype).eps
    lam, sigma = params.lam, params.sigma
    R = robot_radius
    dx, dy = p[:, 0] - slots.x, p[:, 1] - slots.y  # (M, B)
    inv = 1.0 / (sigma * slots.influence) ** 2
    dd = dx * dx + dy * dy
    base = (dd + lam * lam - R * R - slots.radius * slots.radius) * inv
    spread = (2.0 * lam) * jnp.sqrt(dd) * inv
    spread = spread + SLACK * eps * (jnp.abs(base) + spread)
    lo = jnp.where(slots.mask, base - spread, jnp.inf)
    hi = jnp.where(slots.mask, base + spread, jnp.inf)
    top = made_once(potentials.tree_min(potentials.rows(hi)))  # (B,)
    return _first_kept(lo <= top, capacity, dtype)


def _first_kept(keep, capacity: int, dtype):
    """((capacity, B), (B,)): the first ``capacity`` slots with ``keep`` (M, B) bool in each
    lane, as slot numbers in ``dtype`` (a float type: ``M`` for none), and whether a lane
    keeps more."""
    M, B = keep.shape
    flags = potentials.rows(made_once(keep.astype(dtype)))  # (M,) rows of (B,): 1 kept, 0 not
    before, rank = [], jnp.zeros((B,), dtype)
    for f in flags:  # each slot's rank among the kept, unrolled
        before.append(rank)
        rank = rank + f
    picked = []
    for c in range(capacity + 1):  # the c-th kept slot's number, M for none
        v = jnp.full((B,), M, dtype)
        for i in range(c, M):
            v = jax.lax.select((flags[i] > 0) & (before[i] == c), jnp.full((B,), i, dtype), v)
        picked.append(v)
    picked = made_once(jnp.stack(picked))
    return picked[:capacity], picked[capacity] < M


def _take_rows(a, picked):
    """(C, B): rows ``picked`` (C, B) of a (M, B), by selects (no gather); 0 (False) for M."""
    M = a.shape[0]
    rows = potentials.rows(a)
    out = []
    for c in range(picked.shape[0]):
        v = jnp.zeros_like(rows[0])
        for i in range(c, M):  # the c-th kept slot is slot c or later
            v = jax.lax.select(picked[c] == i, rows[i], v)
        out.append(v)
    return jnp.stack(out)


def _first_least(p, w2cur, scenario: ScenarioBatch, params: Params, slots: Slots, picked):
    """(B,) int32 the first heading of least total potential over the slots ``picked``
    (C, B) of each lane (``M``: none): the kept slots' exponent terms, slot-major
    (:func:`apfjax.potentials.exponent_columns`), then the potential and its
    first minimum lane by lane (vectorised over the headings)."""
    M, B = slots.mask.shape
    dtype = p.dtype
    ox, oy, r, s = (_take_rows(a, picked) for a in (slots.x, slots.y, slots.radius, slots.influence))
    columns = potentials.exponent_columns(p[:, 0] - ox, p[:, 1] - oy, r, s, picked < M, scenario.robot_radius,
                                          params.lam, params.sigma)  # (C, B) each
    base, sx, sy = (made_once(a) for a in columns)

    def lane(p, w2cur, scenario, params, b, sx, sy):
        headings = heading_constant(params.K, dtype)
        x = potentials.exponent_min(b, sx, sy, headings)
        return first_argmin(potentials.attractive(p, scenario, params, headings) + potentials.adaptive_obstacle(x, w2cur))

    return jax.vmap(lane, in_axes=(0, 0, 0, 0, 1, 1, 1))(p, w2cur, scenario, params, base, sx, sy)


def made_once(a):
    """``a`` bit for bit, in a compiled loop of its own: divided by a one that the compiler
    cannot see is one (``a >= -inf`` for a NaN-free ``a``, elementwise). XLA does not copy
    a division into a consumer that reads its elements more than once, and no fused
    multiply-add absorbs a product that goes through it."""
    return a / (a >= -jnp.inf).astype(a.dtype)
