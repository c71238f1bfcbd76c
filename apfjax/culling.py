"""Exact obstacle culling: the few obstacle slots that can decide any of a block's steps.

A step's obstacle term needs only the obstacles that can win the min (adaptive) or add a
non-zero term to the sum (traditional) at some heading, and its status and clearance only
those that can be touched or be the nearest. Over a block of ``T`` steps the robot stays
within ``T * lam`` of where the block starts, and every candidate within ``T * lam`` of
there too, so bounds over that disc, widened by more than the rounding of the step's own
arithmetic, give a set of slots that always holds every obstacle that decides a step of
the block (docs/method.md, "Culling"). The block is then stepped on a scenario of just
those slots (gathered in slot order, the rest padding), which gives the same bits as all
of them: a min is exact in any order, a sum in slot order with exact zeros left out is
the same sum, and padding slots change nothing. (In float32 the compiler may round the
smaller program's arithmetic differently, so a near-tie can go the other way.)

Shapes are fixed under ``vmap``: each lane keeps its first ``capacity`` near slots in slot
order; a few lanes with more spill to a larger capacity, and otherwise the whole batch
steps that block on every slot (:func:`advance`), so results never depend on the
capacities; only the speed does.

Pure functions of one lane (:func:`near_mask`, :func:`first_slots`, :func:`gather_slots`)
and of ``B`` lanes (:func:`advance`).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from apfjax import potentials

if TYPE_CHECKING:
    from apfjax.params import Params
    from apfjax.scenarios import ScenarioBatch

# Measured (float32, random scenes at benchmarks/culling.py's densities, the work queue, an
# AMD EPYC, 2 cores). With 128 lanes a device (apfjax.rollout of 4,096 scenes, 100 steps),
# blocks of 8 steps with 8 near slots run 0.98x the every-slot program at 10 obstacles,
# 1.08x at 11, 1.06x at 12, 1.21x at 14, 1.29x at 16 and 1.43x at 20 (4 near slots: 0.6 to
# 0.7x). With a sweep chunk's 4,096 lanes (16,384 runs, 300 steps) more lanes overflow: 0.77x
# at 14 (culled on one device, as the sweep runs it; 0.70x on two) and 1.26x at 20. Culled
# with the measured capacity, 5.1x at 100, 9x at 300 and 15x at 1,000 (benchmarks/results/
# culling.json). At 1,000 obstacles (four times denser) 8 slots overflow in too many lanes
# and 16 do not. A culled program compiles two to three times longer than an unculled one.
CULL_ABOVE = 20  # obstacle capacities above this are culled (below, every slot is cheaper in a sweep)
CAPACITY = 8  # near slots every lane keeps, up to WIDE_ABOVE slots
WIDE_ABOVE = 512  # above this many slots every lane keeps WIDE_CAPACITY
WIDE_CAPACITY = 16
SPILL_CAPACITY = 64  # near slots of a lane that has more than CAPACITY
SPILL_SHARE = 64  # up to one lane in SPILL_SHARE (at least MIN_SPILL_LANES) may spill
MIN_SPILL_LANES = 8
REACH_SLACK = 1e-4  # relative widening of the block's reach and of the distance bounds
WORD = 32  # slots per bit word in first_slots
NEAR_QUANTILE = 0.95  # measured_cull: this share of runs starts within the capacity
NEAR_SAMPLE = 1024  # runs whose start counts measured_cull takes


class CullLayout(NamedTuple):
    """How :func:`advance` culls a batch: the near-slot capacities and how many lanes may spill."""

    capacity: int
    spill_capacity: int
    spill_lanes: int


def choose_layout(M: int, lanes: int, cull="auto") -> CullLayout | None:
    """How to cull ``lanes`` lanes of ``M`` obstacle slots, or None for no culling.

    cull: ``"auto"`` (cull above :data:`CULL_ABOVE` slots, keeping :data:`CAPACITY` near
    slots a lane, :data:`WIDE_CAPACITY` above :data:`WIDE_ABOVE` slots),
    ``0`` / ``None`` / ``False`` (never), or a capacity (cull whenever it is below ``M``;
    spill to four times as many slots). :func:`measured_cull` turns ``"auto"`` into a
    capacity that fits the scenes when the default one would overflow.
    """
    if cull == "auto":
        capacity = default_capacity(M)
    elif not cull:
        capacity = None
    elif isinstance(cull, bool) or not isinstance(cull, int) or cull < 1:
        raise ValueError(f"cull must be 'auto', 0 or a positive capacity, got {cull!r}")
    else:
        capacity = cull if cull < M else None
    if capacity is None:
        return None
    spill_capacity = min(M, SPILL_CAPACITY if cull == "auto" else 4 * capacity)
    return CullLayout(capacity, spill_capacity, max(MIN_SPILL_LANES, lanes // SPILL_SHARE) if spill_capacity > capacity else 0)


def default_capacity(M: int) -> int | None:
    """The near-slot capacity ``"auto"`` keeps for ``M`` slots (None: no culling)."""
    return None if M <= CULL_ABOVE else (CAPACITY if M <= WIDE_ABOVE else WIDE_CAPACITY)


def capacity_for(M: int, near: int) -> str | int:
    """The ``cull`` argument for ``M`` slots when :data:`NEAR_QUANTILE` of the runs start
    with at most ``near`` near slots: ``"auto"`` when its capacity holds them, else the
    next power of two up from ``near`` while that is at most a third of the slots, else
    ``0`` (no culling: a lane would keep most of its slots anyway)."""
    default = default_capacity(M)
    if default is None or near <= default:
        return "auto"
    capacity = 1 << (int(near) - 1).bit_length()
    return capacity if 3 * capacity <= M else 0


def start_near_counts(batch: ScenarioBatch, params: Params, *, grid: bool, steps: int = 8, sample: int = NEAR_SAMPLE):
    """(n,) int32: how many near slots (:func:`near_words`, over ``steps`` steps) each of
    up to ``sample`` runs has at its start, the runs spread evenly over every (grid point,
    scenario) pair (``grid``: params has ``(G,)`` leaves and every scenario runs at every
    point; else params are scalars or one per scenario)."""
    import numpy as np

    S = batch.start.shape[0]
    leaves = [a for a in jax.tree.leaves(params) if getattr(a, "ndim", 0) > 0]
    G = leaves[0].shape[0] if grid and leaves else 1
    runs = np.unique(np.linspace(0, G * S - 1, min(sample, G * S)).round().astype(np.int64))
    s, g = runs % S, runs // S
    lanes = jax.tree.map(lambda a: np.asarray(a)[s], batch)
    per_run = g if grid else s
    lane_params = jax.tree.map(lambda a: np.asarray(a)[per_run] if np.ndim(a) else np.full(len(runs), a), params)
    return np.asarray(_start_counts(lanes, lane_params, steps))


@functools.partial(jax.jit, static_argnames="steps")
def _start_counts(lanes, params, steps):
    return near_words(lanes.start, slot_major(lanes), lanes.robot_radius, params, steps)[1]


def measured_cull(batch: ScenarioBatch, params: Params, *, grid: bool) -> str | int:
    """``"auto"`` made to fit the scenes: :func:`capacity_for` the :data:`NEAR_QUANTILE`
    quantile of :func:`start_near_counts` (the count at a run's start was measured to
    track the count along its path: at 100 obstacles in a 20 x 20 arena, quantiles 13,
    20, 23 at the start and 16, 22, 24 over the first 100 steps for the median, 90% and
    95%). Without culling by default (``M`` up to :data:`CULL_ABOVE`) nothing is
    computed."""
    import numpy as np

    if default_capacity(batch.obstacle_mask.shape[-1]) is None:
        return "auto"
    counts = start_near_counts(batch, params, grid=grid)
    return capacity_for(batch.obstacle_mask.shape[-1], int(np.ceil(np.quantile(counts, NEAR_QUANTILE))))


class Slots(NamedTuple):
    """``B`` lanes' obstacle slots, slot-major: each leaf (M, B), so that a pass over the
    slots is a loop over rows of lanes (XLA:CPU vectorises over the lanes and reduces over
    the slots without a horizontal reduction)."""

    x: jax.Array
    y: jax.Array
    radius: jax.Array
    influence: jax.Array
    mask: jax.Array  # bool


def slot_major(scenario: ScenarioBatch) -> Slots:
    """:class:`Slots` (M, B) of a (B,)-leading scenario."""
    return Slots(scenario.obstacle_xy[..., 0].T, scenario.obstacle_xy[..., 1].T, scenario.obstacle_radius.T,
                 scenario.obstacle_influence.T, scenario.obstacle_mask.T)


def lane_major(scenario: ScenarioBatch, slots: Slots) -> ScenarioBatch:
    """The (B,)-leading scenario with its obstacle leaves from :class:`Slots` (M, B)."""
    return scenario._replace(obstacle_xy=jnp.stack([slots.x.T, slots.y.T], axis=-1), obstacle_radius=slots.radius.T,
                             obstacle_influence=slots.influence.T, obstacle_mask=slots.mask.T)


def without_obstacles(scenario: ScenarioBatch) -> ScenarioBatch:
    """The scenario with zero obstacle slots (its obstacles kept apart, as :class:`Slots`)."""
    return scenario._replace(obstacle_xy=scenario.obstacle_xy[..., :0, :], obstacle_radius=scenario.obstacle_radius[..., :0],
                             obstacle_influence=scenario.obstacle_influence[..., :0],
                             obstacle_mask=scenario.obstacle_mask[..., :0])


def _near_rule(p, slots: Slots, robot_radius, params: Params, steps: int, hint=None):
    """The near rule of ``B`` lanes' next ``steps`` steps from p (B, 2): a function of rows
    of slots (n, B) (the :class:`Slots` leaves in order) to (n, B) bool, and those leaves.
    robot_radius: (B,), params: (B,) leaves.

    A slot is near when it can win the adaptive min at some candidate within
    ``steps * lam`` of p, or (the traditional variant) is within reach of one, or can be
    the nearest obstacle, or be touched, at a position within that distance. Each bound is
    widened by far more than the rounding of the step's arithmetic in the working dtype.
    Two passes over the slots: the bounds' minima (folded over groups of rows, so that the
    slots are reduced lane-wise), then the mask. hint: (C, B) int32 slots (``M``: none), or
    None; given, the minima are taken over those slots only and the first pass is skipped.
    Any present slots give upper bounds of the minima, so the rule keeps every slot it
    keeps without a hint (and a few more when the hint misses the nearest); the last
    block's near slots, from a position at most a block's reach away, miss seldom.
    """
    adaptive = params.variant == "adaptive"
    eps = jnp.finfo(p.dtype).eps
    lam = params.lam
    px, py = p[:, 0], p[:, 1]
    # Where the floats of the block's positions can be: steps of lam (headings are unit up
    # to rounding) plus the rounding of each position update.
    reach = steps * lam * (1 + REACH_SLACK) + 4 * steps * eps * (jnp.abs(px) + jnp.abs(py) + steps * lam + 1)  # (B,)
    R = robot_radius

    def bounds(x, y, r, s, mask):  # (G, B) rows of slots -> their bounds
        dx, dy = px - x, py - y  # as the step's p - o
        dist = jnp.sqrt(dx * dx + dy * dy)
        slack = REACH_SLACK * (dist + reach + r + R + lam)  # rounding of distances and clearances, widely
        near = jnp.maximum(dist - reach - slack, 0.0)
        far = dist + reach + slack
        gap = r + R
        out = {"clear_lo": jnp.where(mask, near - gap, jnp.inf), "clear_hi": jnp.where(mask, far - gap, jnp.inf),
               "touched": near <= gap}
        if adaptive:
            inv = 1.0 / (params.sigma * s) ** 2  # as potentials.adaptive_exponent
            rr = R * R + r * r
            tol = 64 * eps * (far * far + rr) * inv  # the exponents' rounding, with room
            out["lo"] = jnp.where(mask, (near * near - rr) * inv - tol, jnp.inf)
            out["hi"] = jnp.where(mask, (far * far - rr) * inv + tol, jnp.inf)
        else:
            out["decides"] = near - gap <= params.rho0 * s * (1 + REACH_SLACK)  # rho0 s as traditional_obstacle
        return out

    columns = tuple(slots)

    def minima(carry, *rows):
        b = bounds(*rows)
        h = [potentials.tree_min(potentials.rows(b["clear_hi"]))]
        if adaptive:
            h.append(potentials.tree_min(potentials.rows(b["hi"])))
        return tuple(potentials.select_min(c, v) for c, v in zip(carry, h))

    inf = jnp.full(px.shape, jnp.inf, p.dtype)
    init = (inf, inf) if adaptive else (inf,)
    if hint is None:
        h = _fold_rows(minima, init, columns)
    else:
        h = minima(init, *take_slots(slots, hint))

    def near(x, y, r, s, mask):  # rows (n, B) -> near (n, B) and the bounds whose minima h holds
        b = bounds(x, y, r, s, mask)
        decides = b["lo"] <= h[1] if adaptive else b["decides"]
        return mask & (decides | (b["clear_lo"] <= h[0]) | b["touched"]), (b["clear_hi"], b["hi"] if adaptive else b["clear_hi"])

    return near, columns


def near_mask(p, slots: Slots, robot_radius, params: Params, steps: int, hint=None):
    """(M, B) bool: the present slots that can decide one of ``B`` lanes' next ``steps``
    steps from p (B, 2) (:func:`near_words` unpacked; for tests)."""
    words, _ = near_words(p, slots, robot_radius, params, steps, hint)
    M = slots.mask.shape[0]
    bits = (words[:, None, :] >> jnp.arange(WORD, dtype=jnp.uint32)[None, :, None]) & jnp.uint32(1)
    return bits.reshape(-1, words.shape[1])[:M].astype(bool)


def near_words(p, slots: Slots, robot_radius, params: Params, steps: int, hint=None, nearest: bool = False):
    """((G, B) uint32, (B,) int32): the near slots of :func:`near_mask` packed 32 to a word
    (slot ``32 g + i`` is bit ``i`` of word ``g``), and how many there are per lane, made
    group by group without an (M, B) mask in memory. hint: as :func:`_near_rule`'s.

    nearest: also return (2, B) int32, the slots whose bounds attain the near rule's two
    minima over every slot (the clearance's, then the adaptive exponent's; the
    clearance's twice for the traditional variant), found in the same pass. Put in the
    next block's hint, they keep its minima close to exact even when a lane's near slots
    overflow its capacity (its first near slots in slot order may miss the nearest)."""
    near, columns = _near_rule(p, slots, robot_radius, params, steps, hint)
    M, B = slots.mask.shape
    G = -(-M // WORD)
    weights = jnp.left_shift(jnp.uint32(1), jnp.arange(WORD, dtype=jnp.uint32))

    def pack(rows):  # (n, B) bool -> (B,) word, (B,) count
        word = functools.reduce(jnp.bitwise_or, [jnp.where(row, w, jnp.uint32(0)) for row, w in zip(potentials.rows(rows), weights)])
        return word, jax.lax.population_count(word).astype(jnp.int32)

    def earlier_min(a, b):  # (value, slot) pairs: the smaller value, the earlier slot on ties
        take = b[0] < a[0]
        return jax.lax.select(take, b[0], a[0]), jax.lax.select(take, b[1], a[1])

    def best(keys, first, best_so_far):  # keys: rows (n, B) each; first: () the rows' first slot
        return tuple(earlier_min(carry, potentials.tree_reduce(
            [(row, jnp.broadcast_to(first + i, (B,)).astype(jnp.int32)) for i, row in enumerate(potentials.rows(k))],
            earlier_min)) for k, carry in zip(keys, best_so_far))

    def step(count, found, rows, first):  # rows (n, B) from slot first -> their word, the counts and minima so far
        mask, keys = near(*rows)
        word, n = pack(mask)
        return word, count + n, (best(keys, first, found) if nearest else found)

    dtype = p.dtype
    none = (jnp.full((B,), jnp.inf, dtype), jnp.full((B,), M, jnp.int32))
    found0 = (none, none)

    def group(g, carry):
        words, count, found = carry
        word, count, found = step(count, found, [jax.lax.dynamic_slice_in_dim(a, g * WORD, WORD) for a in columns], g * WORD)
        return jax.lax.dynamic_update_index_in_dim(words, word, g, 0), count, found

    carry = (jnp.zeros((G, B), jnp.uint32), jnp.zeros((B,), jnp.int32), found0)
    full = M // WORD
    if full:
        carry = jax.lax.fori_loop(0, full, group, carry)
    words, count, found = carry
    if M % WORD:
        word, count, found = step(count, found, [a[full * WORD:] for a in columns], full * WORD)
        words = words.at[full].set(word)
    if not nearest:
        return words, count
    return words, count, jnp.stack([found[0][1], found[1][1]])


def first_slots(words, capacity: int, M: int):
    """(capacity, B) int32: per lane, the first ``capacity`` near slots in slot order
    (``M`` where there are fewer), from words (G, B) of :func:`near_words`. Each pick takes
    the lowest set bit of the first non-zero word: ``G`` operations, not ``M``."""
    G, B = words.shape

    def pick(j, carry):
        words, picked = carry
        slot = jnp.full((B,), M, jnp.int32)
        found = jnp.zeros((B,), bool)
        new = []
        for g in range(G):
            w = words[g]
            take = ~found & (w != 0)
            low = w & (jnp.uint32(0) - w)  # the lowest set bit
            bit = (WORD - 1) - jax.lax.clz(low).astype(jnp.int32)
            slot = jnp.where(take, g * WORD + bit, slot)
            new.append(jnp.where(take, w ^ low, w))
            found = found | take
        return jnp.stack(new), picked.at[j].set(slot)

    _, picked = jax.lax.fori_loop(0, capacity, pick, (words, jnp.full((capacity, B), M, jnp.int32)))
    return picked


def take_slots(slots: Slots, picked) -> Slots:
    """:class:`Slots` (C, B): the rows ``picked`` (C, B) int32 of each lane's slots (M, B),
    ``M`` giving an absent slot."""
    M = slots.mask.shape[0]
    safe = jnp.minimum(picked, M - 1)
    rows = [jnp.take_along_axis(a, safe, axis=0) for a in slots]
    return Slots(*rows[:-1], rows[-1] & (picked < M))


def gather_slots(scenario: ScenarioBatch, slots: Slots, picked) -> ScenarioBatch:
    """``B`` lanes' scenarios (B,) with only the obstacle slots ``picked`` (C, B) int32
    (``M``: a padding slot), taken from their :class:`Slots`; obstacle leaves (B, C)."""
    return lane_major(scenario, take_slots(slots, picked))


def advance(block, scenario: ScenarioBatch, lanes, p, params: Params, running, *, steps: int, layout: CullLayout | None,
            slots: Slots | None = None, full=None, hint=None):
    """``block(scenario, lanes)``, ``B`` lanes' next ``steps`` steps, on the lanes' near
    obstacles; the same outputs as on all of them.

    scenario: (B,) leaves (each lane's own, M slots); lanes: a pytree of (B,)-leading
    arrays, whatever else ``block`` takes per lane; block returns a pytree of (B,)-leading
    arrays and must work for any number of lanes. p: (B, 2) positions at the block's start,
    params: (B,) leaves, running: (B,) bool, the lanes still stepping (a finished lane's
    steps are discarded, so its near slots do not matter). slots: the scenario's
    :class:`Slots`, when the caller keeps them (else made here); then the scenario's own
    obstacle leaves may be empty, and full: a function that gives the scenario with them
    (for the blocks stepped on every slot; default: the scenario).

    Every lane gets its first ``layout.capacity`` near slots. Up to ``spill_lanes`` running
    lanes with more are stepped again, on their first ``spill_capacity``, and their outputs
    put in place; when more lanes overflow, or one overflows the spill capacity too, the
    whole batch steps the block on every slot (``layout``: the capacities, from :func:`choose_layout`;
    None: just ``block(scenario, lanes)``). Each of the three ways is a compiled copy of
    the block (a fourth, every lane on its spill capacity, was measured to cost about 2 s
    more compile time a program).

    hint: None, or (slots (C + 2, B) int32, ok (B,) bool): the near slots the last block
    kept (:func:`first_slots`) and the two that attained its minima (``M`` for none), and
    whether each lane has them (False at the start, or for a lane given a new scenario);
    C = ``layout.capacity``. When every running lane has them, the minima of the near rule
    are taken over those slots only, which halves the pass over all slots (the same slots
    are kept, or a few more: the outputs are the same). Given, advance returns
    ``(outputs, next hint)``, the hint for the block that follows.
    """
    everything = (lambda: block(scenario, lanes)) if full is None else (lambda: block(full(), lanes))
    if layout is None:
        return everything() if hint is None else (everything(), hint)
    slots = slot_major(scenario) if slots is None else slots
    if hint is None:
        words, count = near_words(p, slots, scenario.robot_radius, params, steps)  # (G, B), (B,)
    else:
        hinted = lambda: near_words(p, slots, scenario.robot_radius, params, steps, hint[0])  # noqa: E731
        unhinted = lambda: near_words(p, slots, scenario.robot_radius, params, steps)  # noqa: E731
        words, count = jax.lax.cond(jnp.any(running & ~hint[1]), unhinted, hinted)
    picked = first_slots(words, layout.capacity, slots.mask.shape[0])
    nearest = None if hint is None else (p, scenario.robot_radius, params, steps)
    out, extra, ok = _advance_culled(block, scenario, lanes, running, everything, layout, slots, words, count, picked, nearest)
    return out if hint is None else (out, (jnp.concatenate([picked, extra]), ok))


def _advance_culled(block, scenario, lanes, running, everything, layout, slots, words, count, picked, nearest):
    """:func:`advance` once the near slots are known: (outputs, (2, B) int32, (B,) bool),
    the outputs and the rest of the next block's hint (nearest: (p, robot radius, params,
    steps) to find it, or None when no hint is wanted). A lane within its capacity keeps all
    its near slots, the minima's among them. A respilled lane's first near slots may miss
    them, so they are found again on its slots alone (:func:`near_words`, ``nearest``). A
    lane that overflowed into the block on every slot gets no hint (the next block's near
    rule makes both passes)."""
    capacity, spill_capacity, spill_lanes = layout
    B = running.shape[0]
    M = slots.mask.shape[0]
    over = running & (count > capacity)
    n_over = jnp.sum(over.astype(jnp.int32))
    spill = spill_lanes > 0 and spill_capacity > capacity
    none = jnp.full((2, B), M, jnp.int32)
    # The culled block first, outside any cond; the fix-ups (few lanes, or rare) after it.
    out = block(gather_slots(scenario, slots, picked), lanes)
    unhinted = lambda out: (everything(), none, ~over)  # noqa: E731
    kept = lambda out: (out, none, jnp.ones((B,), bool))  # noqa: E731
    if not spill:
        return jax.lax.cond(n_over > 0, unhinted, kept, out)

    def respill(out):
        idx = jnp.nonzero(over, size=spill_lanes, fill_value=B)[0]
        safe = jnp.minimum(idx, B - 1)
        wide = first_slots(words[:, safe], spill_capacity, M)
        sub = jax.tree.map(lambda a: a[:, safe], slots)
        again = block(gather_slots(_take(scenario, safe), sub, wide), _take(lanes, safe))
        out = jax.tree.map(lambda o, a: o.at[idx].set(a, mode="drop"), out, again)
        if nearest is None:  # no hint wanted
            return out, none, jnp.ones((B,), bool)
        # Its near slots all lie within the wide ones (it fits the spill capacity), the
        # minima's among them: found over those alone.
        p, radius, params, steps = nearest
        _, _, at = near_words(p[safe], take_slots(sub, wide), radius[safe], _take(params, safe), steps, nearest=True)
        found = jnp.take_along_axis(wide, jnp.minimum(at, spill_capacity - 1), axis=0)
        found = jnp.where(at < spill_capacity, found, M)
        return out, none.at[:, idx].set(found, mode="drop"), jnp.ones((B,), bool)

    fits = (n_over <= spill_lanes) & jnp.all(~over | (count <= spill_capacity))
    fix = lambda out: jax.lax.cond(fits, respill, unhinted, out)  # noqa: E731
    return jax.lax.cond(n_over > 0, fix, kept, out)


def _fold_rows(fn, init, columns, size: int = WORD):
    """``fn(carry, *rows)`` folded over groups of ``size`` rows of columns (M, B) in order
    (a ``fori_loop`` over whole groups, then the rest), without copying the columns."""
    M = columns[0].shape[0]
    n = M // size
    carry = init
    if n:
        carry = jax.lax.fori_loop(
            0, n, lambda g, c: fn(c, *(jax.lax.dynamic_slice_in_dim(a, g * size, size) for a in columns)), carry)
    if M % size:
        carry = fn(carry, *(a[n * size:] for a in columns))
    return carry


def _take(tree, index):
    return jax.tree.map(lambda a: a[index], tree)
