"""The sweep's compute: the kernels that give a chunk's metrics (and trajectories), and
the replay of chosen runs with their trajectories (for the recording).

:func:`simulate_queue` (and :func:`simulate_queue_sharded`, its split over devices) steps
``lanes`` runs together with :func:`apfjax.planner.plan_step` and refills a finished
run's lane with the next pending run: for chunks with more runs than lanes.
:func:`simulate_block_grid` holds every run of a smaller chunk in a lane of its own and
steps them together until all have finished, writing their trajectories as it goes
(:func:`run_lanes`), so that a small sweep's recording needs no second program.
:func:`replay` rolls chosen runs out again with :func:`run_lanes`, for the runs of larger
chunks. Every program takes the restore rule as a traced value (one program serves both
rules); the variant, ``K`` and the collision check stay static. No I/O: the sweep writes the tables
(:mod:`apfjax.sweep.chunks`) and the recording logs the trajectories
(:mod:`apfjax.recording`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from apfjax import choice, culling
from apfjax.metrics import TIMEOUT, Metrics, check_dtypes
from apfjax.params import RESTORES, Params
from apfjax.planner import RUNNING, PlanState, culled_headings, heading_constant, init_state, plan_step, run_metrics, step_budget
from apfjax.scenarios import ScenarioBatch, Scenarios

REPLAY_BATCH = 1024  # runs per replay call (padded, so one compile per program)
REFILL_LANES = 512  # lanes of the work queue refilled at most per block
# A block refills at most an eighth of the lanes (at least 16): a refill gathers and sets
# up that many lanes whether or not they are free, and a few lanes finish a block (runs
# take tens to hundreds of steps). Measured on 2 cores (AMD EPYC, float32, 4,096 scenes, 128
# lanes a device, 100 steps): 2.25 against 1.82 M scenario-steps/s refilling all 128 at 100
# culled obstacles, 5.49 against 5.36 at 10; the same steps bit for bit.
REFILL_SHARE = 8
MIN_REFILL_LANES = 16
# The queue's tail: once no run is pending and a quarter of the lanes can hold every run
# left, those runs move to a queue a quarter as wide (at least 16 lanes), for 0.9 s more
# compile time. Measured on 2 cores (AMD EPYC with AVX-512, float32, 4,096 scenes at 10
# obstacles, 128 lanes a device): 1.11x over 500 steps (1.14x with the tail culled per step
# too, for 0.9 s more; 1.07x with a tail of 16 lanes), 1.09x over 300, 1.02x over 200 and
# 1.0x over 100; about 1.03x for a sweep chunk of 65,536 runs (4,096 lanes a device, 300
# steps), where a second, narrower level gained nothing more; 1.04x at 100 obstacles
# culled in blocks, whose compile time it doubled.
TAIL_SHARE = 4
MIN_TAIL_LANES = 16
TAIL_LEVELS = 1  # narrower queues at most
TAIL_STEPS = 256  # the default tail from this step budget on


class _Queue(NamedTuple):
    """Carry of :func:`simulate_queue`: ``B`` lanes working through ``N`` runs."""

    run: jax.Array  # (B,) int32 run held by each lane; N when idle
    state: PlanState  # (B,) leaves
    scenario: ScenarioBatch  # (B,) leaves: each lane's scenario (no obstacle slots when culled: see slots)
    slots: culling.Slots | None  # (M, B) leaves: each lane's obstacles, slot-major, when culled
    params: Params  # (B,) numeric leaves: each lane's parameter point
    budget: jax.Array  # (B,) int32
    next_run: jax.Array  # () int32 first run not yet started
    out: Metrics  # (N,) leaves


def _take(tree, index):
    return jax.tree.map(lambda a: a[index], tree)


def simulate_queue(batch: ScenarioBatch, params: Params, n_runs=None, first_run=0, gradual=None, *, max_steps: int,
                   lanes: int, refill_every: int = 8, cull="auto", tail: int | None = None):
    """Metrics of every (grid point, scenario) run, computed by ``lanes`` lanes that each
    take the next pending run as soon as theirs finishes (a work queue).

    batch: ``S`` scenarios; params: numeric leaves of shape ``(G,)``; run ``r`` is grid
    point ``r // S`` with scenario ``r % S``. Only runs ``first_run <= r < n_runs`` are
    computed (the rest is padding, or another device's share; their metrics are zeros);
    default all ``G * S``. gradual: () bool, the restore rule as a traced value
    (one per chunk), so that one program serves both rules; default ``params.restore``.
    Returns Metrics with leaves ``(G, S)``. Unlike a fixed-length scan over the whole batch, finished
    runs cost nothing: the loop ends when the last run does, and a free lane takes the
    next pending run at the end of its block (at most an eighth of the lanes, 16 to
    :data:`REFILL_LANES`, a block;
    more wait a block). Each run follows exactly the steps of :func:`apfjax.planner.simulate`.
    cull: obstacle culling (:func:`apfjax.culling.choose_layout`; the same results either way): the
    lanes' obstacles are then kept slot-major and each block of ``refill_every`` steps runs
    on the lanes' near slots (:func:`apfjax.culling.advance`).
    tail: the queue's tail runs narrower: once no run is pending and at most ``tail`` lanes
    hold a run, those lanes move to a queue of ``tail`` lanes (:func:`tail_widths`), which
    steps them on every obstacle slot, so that the last runs to finish no longer step every
    lane; default :func:`tail_width` from :data:`TAIL_STEPS` steps on, else 0 (none), and
    0 when culled in blocks.
    """
    S, M = batch.obstacle_mask.shape
    G = params.w2.shape[0]
    N = G * S
    B = min(lanes, N)
    cull_layout = culling.choose_layout(M, B, cull)
    # (B, narrower widths for the tail ...); by default none for short budgets (where the
    # tail is short) or a queue culled in blocks (its three compiled copies of the block
    # would double its compile time for a few per cent)
    if tail is None and (cull_layout is not None or max_steps < TAIL_STEPS):
        tail = 0
    widths = tail_widths(B, tail)
    capacity = choice.step_capacity(M, params, cull) if cull_layout is None else None  # the per-step cull's
    if cull_layout is not None:
        all_slots = culling.slot_major(batch)  # (M, S)
        lite = culling.without_obstacles(batch)

    def load(run):
        """(L,) runs -> their scenarios, slots, parameters, initial states and budgets."""
        safe = jnp.minimum(run, N - 1)
        pa = _take(params, safe // S)
        if cull_layout is None:
            sc, sl = _take(batch, safe % S), None
            state = jax.vmap(init_state)(sc, pa)
        else:
            # The start's clearance from the lane-major obstacles, as without culling: the
            # same expression in the same place gives the same float64 bits (computed apart,
            # over the whole batch, it was measured 1 ulp off in 2 runs of 120).
            sc, sl = _take(lite, safe % S), jax.tree.map(lambda a: a[:, safe % S], all_slots)
            state = jax.vmap(init_state)(_take(batch, safe % S), pa)
        budget = jax.vmap(lambda s, p: step_budget(s, p, max_steps))(sc, pa)
        return sc, sl, pa, state, budget

    n_runs = jnp.asarray(N if n_runs is None else n_runs, jnp.int32)
    first_run = jnp.asarray(first_run, jnp.int32)
    run0 = first_run + jnp.arange(B, dtype=jnp.int32)
    run0 = jnp.where(run0 < n_runs, run0, N)
    sc0, sl0, pa0, st0, bu0 = load(run0)
    # The output buffers take each metric's dtype from what the step computes (checked
    # against its kind in apfjax.metrics), never from a list kept in step with Metrics.
    lane_metrics = check_dtypes(jax.eval_shape(jax.vmap(run_metrics), st0, sc0), batch.start.dtype)
    out0 = jax.tree.map(lambda m: jnp.zeros((N,), m.dtype), lane_metrics)
    carry = _Queue(run0, st0, sc0, sl0, pa0, bu0, first_run + B, out0)
    if B == 0:  # no runs at all
        return jax.tree.map(lambda a: a.reshape(G, S), out0)

    headings = heading_constant(params.K, batch.start.dtype)
    lane_step = jax.vmap(lambda st, sc, pa, bu, k: plan_step(st, st.steps, sc, pa, headings, bu, gradual, heading=k)[0])

    def step(st, sc, pa, bu, slots, capacity):
        return lane_step(st, sc, pa, bu, culled_headings(st, st.steps, bu, sc, slots, pa, capacity))

    L = max(1, min(B, REFILL_LANES, max(MIN_REFILL_LANES, B // REFILL_SHARE)))  # lanes refilled at most per block

    def cond(q: _Queue, narrower: int):
        holding = q.run < N
        pending = q.next_run < n_runs
        go = jnp.any(holding) | pending
        if narrower:  # hand over to the narrower queue once its lanes hold every run left
            go &= pending | (jnp.sum(holding.astype(jnp.int32)) > narrower)
        return go

    def steps(sc, lanes, capacity=capacity):
        st, pa, bu = lanes
        # Without block culling the heading choice is culled per step (apfjax.choice), on the
        # lanes' obstacles slot-major, made once a block (the scenarios do not change within it).
        slots = culling.slot_major(sc) if capacity is not None else None
        return jax.lax.fori_loop(0, refill_every, lambda _, st: step(st, sc, pa, bu, slots, capacity), st)

    def body(q: _Queue, width: int, refill: bool):
        # Several steps between refills: a finished run idles at most refill_every - 1
        # steps, and the gathers and scatters of a refill are paid once per block, for at
        # most L lanes (a free lane beyond them waits a block).
        holding = q.run < N
        if cull_layout is None:
            # The tail steps every slot: few lanes, and one compiled copy of the potential less
            # (the per-step cull's every-slot fix-up): 0.9 s less compile time, 3% slower.
            state = steps(q.scenario, (q.state, q.params, q.budget), capacity if refill else None)
        else:
            running = holding & (q.state.status == RUNNING) & (q.state.steps < q.budget)
            state = culling.advance(steps, q.scenario, (q.state, q.params, q.budget), q.state.p, q.params, running,
                                    steps=refill_every, layout=culling.choose_layout(M, width, cull), slots=q.slots,
                                    full=lambda: culling.lane_major(q.scenario, q.slots))
        finished = holding & ((state.status != RUNNING) | (state.steps >= q.budget))
        metrics = jax.vmap(run_metrics)(state, q.scenario)
        out = jax.tree.map(lambda o, m: o.at[jnp.where(finished, q.run, N)].set(m, mode="drop"), q.out, metrics)
        if not refill:  # the tail: no run is pending
            return q._replace(run=jnp.where(finished, N, q.run), state=state, out=out)
        free = finished | ~holding
        rank = (jnp.cumsum(free.astype(jnp.int32)) - 1).astype(jnp.int32)
        candidate = q.next_run + rank
        take = free & (rank < L) & (candidate < n_runs)
        run = jnp.where(take, candidate, jnp.where(free, N, q.run))
        lane = jnp.nonzero(take, size=L, fill_value=width)[0]  # (L,) the lanes refilled, width: none
        sc_new, sl_new, pa_new, st_new, bu_new = load(run[jnp.minimum(lane, width - 1)])
        put = lambda old, new: old.at[lane].set(new, mode="drop")  # noqa: E731
        return _Queue(
            run=run,
            state=jax.tree.map(put, state, st_new),
            scenario=jax.tree.map(put, q.scenario, sc_new),
            slots=None if sl_new is None else jax.tree.map(lambda o, n: o.at[:, lane].set(n, mode="drop"), q.slots, sl_new),
            params=jax.tree.map(put, q.params, pa_new),
            budget=put(q.budget, bu_new),
            next_run=(q.next_run + jnp.sum(take.astype(jnp.int32))).astype(jnp.int32),
            out=out,
        )

    q = carry
    for level, width in enumerate(widths):
        narrower = widths[level + 1] if level + 1 < len(widths) else 0
        q = jax.lax.while_loop(lambda q, n=narrower: cond(q, n), lambda q, w=width, r=level == 0: body(q, w, r), q)
        if narrower:
            q = _narrow(q, narrower, N)
    return jax.tree.map(lambda a: a.reshape(G, S), q.out)


def tail_width(lanes: int) -> int:
    """The narrower queue's width for the tail of a ``lanes``-lane queue: a quarter of the
    lanes, 0 (none) below :data:`MIN_TAIL_LANES`."""
    width = lanes // TAIL_SHARE
    return width if width >= MIN_TAIL_LANES else 0


def tail_widths(lanes: int, tail: int | None = None) -> tuple[int, ...]:
    """(lanes, narrower widths ...): the widths a queue of ``lanes`` lanes runs at, each
    next one taking over once no run is pending and it can hold every run left; ``tail``:
    the first narrower width (0: none; default :func:`tail_width`), the next ones from
    :func:`tail_width` of it, at most :data:`TAIL_LEVELS` in all."""
    widths = [lanes]
    width = tail_width(lanes) if tail is None else min(int(tail), lanes - 1)
    while width > 0 and len(widths) <= TAIL_LEVELS:
        widths.append(width)
        width = tail_width(width)
    return tuple(widths)


def _narrow(q: _Queue, width: int, N: int) -> _Queue:
    """The queue's lanes that hold a run, moved to the first of ``width`` lanes (the rest
    idle); no run may be pending and at most ``width`` lanes hold one."""
    holding = q.run < N
    lane = jnp.nonzero(holding, size=width, fill_value=0)[0]
    kept = jnp.arange(width) < jnp.sum(holding.astype(jnp.int32))
    return _Queue(
        run=jnp.where(kept, q.run[lane], N),
        state=_take(q.state, lane),
        scenario=_take(q.scenario, lane),
        slots=None if q.slots is None else jax.tree.map(lambda a: a[:, lane], q.slots),
        params=_take(q.params, lane),
        budget=q.budget[lane],
        next_run=q.next_run,
        out=q.out,
    )


simulate_queue_jit = jax.jit(simulate_queue, static_argnames=("max_steps", "lanes", "refill_every", "cull", "tail"))


def simulate_queue_sharded(batch: ScenarioBatch, params: Params, n_runs, gradual=None, *, max_steps: int, lanes: int,
                           devices, refill_every: int = 8, cull="auto", tail: int | None = None):
    """:func:`simulate_queue` with the runs split over ``devices`` (for example the host
    CPU devices that ``jax_num_cpu_devices`` makes, one per core): each device works
    through a contiguous share with its own lanes, so every core stays busy, small
    operations included. Returns Metrics (G, S) like ``simulate_queue``."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("d",))
    D = len(devices)

    def share(batch, params, n_runs, gradual):
        d = jax.lax.axis_index("d")
        per = (n_runs + D - 1) // D
        lo = jnp.minimum(d * per, n_runs)
        hi = jnp.minimum(lo + per, n_runs)
        m = simulate_queue(batch, params, hi, lo, gradual, max_steps=max_steps, lanes=lanes, refill_every=refill_every,
                           cull=cull, tail=tail)
        return jax.tree.map(lambda a: a[None], m)

    parts = jax.shard_map(share, mesh=mesh, in_specs=(P(), P(), P(), P()), out_specs=P("d"), check_vma=False)(
        batch, params, n_runs, gradual
    )
    per = (n_runs + D - 1) // D
    owner = jnp.minimum(jnp.arange(parts.status.shape[1] * parts.status.shape[2]) // jnp.maximum(per, 1), D - 1)
    owner = owner.reshape(parts.status.shape[1:])
    return jax.tree.map(lambda a: jnp.take_along_axis(a, owner[None], axis=0)[0], parts)


simulate_queue_sharded_jit = jax.jit(simulate_queue_sharded,
                                     static_argnames=("max_steps", "lanes", "devices", "refill_every", "cull", "tail"))


class Trajectories(NamedTuple):
    """The trajectories of a batch of runs (frozen once a run finishes)."""

    position: jax.Array  # (runs, max_steps + 1, 2) p_0 .. p_max_steps
    w2cur: jax.Array  # (runs, max_steps) the w2cur each step used


def _lane_axis(x):
    return None if x is None or jnp.ndim(x) == 0 else 0


def run_lanes(scenario: ScenarioBatch, params: Params, live, gradual=None, *, max_steps: int, trajectories: bool,
              refill_every: int = 8, cull="auto"):
    """Step ``B`` runs together, one per lane, from their first step until every live
    lane has finished (or ``max_steps``): no queue, one shared step index, so the
    trajectories are written with one slice update per block of ``refill_every`` steps.

    scenario, params: ``(B,)`` leaves (each lane's own); live: (B,) bool (a lane that is
    not live is idle from the start); gradual: () or (B,) bool, the restore rule as a
    traced value (default ``params.restore``). Returns ``(Metrics (B,), Trajectories or
    None)``. Each live run follows exactly the steps of :func:`apfjax.planner.simulate`
    and its trajectory is what ``simulate`` returns. cull: obstacle culling
    (:func:`apfjax.culling.choose_layout`; the same results either way).
    """
    B = live.shape[0]
    dtype = scenario.start.dtype
    state = jax.vmap(init_state)(scenario, params)
    state = state._replace(status=jnp.where(live, state.status, TIMEOUT).astype(jnp.int32))
    budget = jax.vmap(lambda s, p: step_budget(s, p, max_steps))(scenario, params)
    headings = heading_constant(params.K, dtype)
    per_lane = _lane_axis(gradual) == 0
    lane_step = jax.vmap(lambda st, t, sc, pa, bu, g, k: plan_step(st, t, sc, pa, headings, bu, g, heading=k),
                         in_axes=(0, None, 0, 0, 0, 0 if per_lane else None, 0))
    cull_layout = culling.choose_layout(scenario.obstacle_mask.shape[-1], B, cull)
    capacity = choice.step_capacity(scenario.obstacle_mask.shape[-1], params, cull) if cull_layout is None else None
    # Slot-major obstacles: for the block cull's near rule, or, without it, for the heading
    # choice culled per step (apfjax.choice).
    slots = culling.slot_major(scenario) if cull_layout is not None or capacity is not None else None

    def step(st, t, sc, pa, bu, g):  # capacity None: every slot, or (block culled) sc holds the block's near slots
        return lane_step(st, t, sc, pa, bu, g, culled_headings(st, t, bu, sc, slots, pa, capacity))
    width = max_steps + refill_every  # room for the last block's (inactive) steps
    if trajectories:
        positions = jnp.zeros((B, width + 1, 2), dtype).at[:, 0].set(scenario.start)
        w2 = jnp.zeros((B, width), dtype)
    else:
        positions = w2 = None

    def running(st, t):
        return (st.status == RUNNING) & (st.steps < budget) & (t < max_steps)

    def block(carry):
        t0, st, pos, w = carry

        def steps(sc, lanes):
            st, pa, bu, g = lanes

            def one(st, j):
                st, trace = step(st, t0 + j, sc, pa, bu, g if per_lane else gradual)
                return st, ((trace.position, trace.w2cur) if trajectories else None)

            st, traces = jax.lax.scan(one, st, jnp.arange(refill_every, dtype=jnp.int32))
            return st, (None if traces is None else jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), traces))  # lanes first

        lanes = (st, params, budget, gradual if per_lane else jnp.zeros((B,), bool))
        st, traces = culling.advance(steps, scenario, lanes, st.p, params, running(st, t0), steps=refill_every, layout=cull_layout,
                                   slots=slots)
        if trajectories:
            zero = jnp.zeros((), jnp.int32)
            pos = jax.lax.dynamic_update_slice(pos, traces[0], (zero, t0 + 1, zero))
            w = jax.lax.dynamic_update_slice(w, traces[1], (zero, t0))
        return t0 + refill_every, st, pos, w

    t_end, state, positions, w2 = jax.lax.while_loop(lambda c: jnp.any(running(c[1], c[0])), block,
                                                     (jnp.asarray(0, jnp.int32), state, positions, w2))
    metrics = jax.vmap(run_metrics)(state, scenario)
    if not trajectories:
        return metrics, None
    # Past the last block every run is frozen: its final position and w2cur, as simulate returns them.
    t_end = jnp.minimum(t_end, max_steps)
    j = jnp.arange(max_steps + 1)
    positions = jnp.where((j <= t_end)[None, :, None], positions[:, : max_steps + 1], state.p[:, None, :])
    w2 = jnp.where((j[:-1] < t_end)[None, :], w2[:, :max_steps], state.w2cur[:, None])
    return metrics, Trajectories(positions, w2)


def simulate_block(batch: ScenarioBatch, params: Params, n_runs=None, first_run=0, gradual=None, *, max_steps: int,
                   lanes: int, trajectories: bool, refill_every: int = 8, cull="auto"):
    """Metrics (and, with ``trajectories``, the trajectories) of the runs ``first_run <= r < n_runs``
    of a chunk small enough to hold all its runs at once: run ``first_run + i`` in lane
    ``i`` of ``lanes``, all stepping together (:func:`run_lanes`), as the work queue
    would hold them when no run is pending. Shapes as :func:`simulate_queue`; returns
    ``(Metrics (lanes,), Trajectories (lanes, ...) or None)`` in lane order."""
    S = batch.start.shape[0]
    N = params.w2.shape[0] * S
    n_runs = jnp.asarray(N if n_runs is None else n_runs, jnp.int32)
    run = jnp.asarray(first_run, jnp.int32) + jnp.arange(lanes, dtype=jnp.int32)
    safe = jnp.minimum(run, N - 1)
    return run_lanes(_take(batch, safe % S), _take(params, safe // S), run < n_runs, gradual, max_steps=max_steps,
                     trajectories=trajectories, refill_every=refill_every, cull=cull)


def simulate_block_grid(batch: ScenarioBatch, params: Params, n_runs, gradual=None, *, max_steps: int, trajectories: bool,
                        devices=None, refill_every: int = 8, cull="auto"):
    """:func:`simulate_block` over the whole chunk, split over ``devices`` (contiguous
    shares, as :func:`simulate_queue_sharded` splits them; None: one device). Returns
    ``(Metrics (G, S), Trajectories (G, S, ...) or None)``."""
    S = batch.start.shape[0]
    G = params.w2.shape[0]
    N = G * S
    if not devices or len(devices) == 1:
        metrics, kept = simulate_block(batch, params, n_runs, 0, gradual, max_steps=max_steps, lanes=N, trajectories=trajectories,
                                       refill_every=refill_every, cull=cull)
    else:
        from jax.sharding import Mesh
        from jax.sharding import PartitionSpec as P

        D = len(devices)
        per = -(-N // D)

        def share(batch, params, n_runs, gradual):
            d = jax.lax.axis_index("d")
            return simulate_block(batch, params, n_runs, d * per, gradual, max_steps=max_steps, lanes=per, trajectories=trajectories,
                                  refill_every=refill_every, cull=cull)

        metrics, kept = jax.shard_map(share, mesh=Mesh(np.array(devices), ("d",)), in_specs=(P(), P(), P(), P()),
                                      out_specs=P("d"), check_vma=False)(batch, params, n_runs, gradual)
    shaped = lambda a: a[:N].reshape((G, S) + a.shape[1:])  # noqa: E731
    return jax.tree.map(shaped, metrics), (None if kept is None else jax.tree.map(shaped, kept))


simulate_block_grid_jit = jax.jit(simulate_block_grid,
                                  static_argnames=("max_steps", "trajectories", "devices", "refill_every", "cull"))
run_lanes_jit = jax.jit(run_lanes, static_argnames=("max_steps", "trajectories", "refill_every", "cull"))


def without_restore(params: Params) -> tuple[Params, jax.Array]:
    """``params`` with its static restore rule set to the default and the rule as a
    traced () bool (True: gradual): the form the sweep's programs take, so that both
    rules share one compiled program."""
    return params.replace(restore=RESTORES[0]), jax.device_put(np.bool_(params.restore == "gradual"))


def replay(scenarios: Scenarios, points: list[dict], scenario_index: np.ndarray, grid_index: np.ndarray,
           *, max_steps: int, dtype: str = "float32"):
    """Roll out the chosen runs again, keeping their trajectories (:func:`run_lanes`).

    Runs are grouped by program (``K``, ``variant``, ``collision_check``; the restore rule is a traced value)
    and replayed in padded batches of at most REPLAY_BATCH. Returns (positions (runs,
    max_steps + 1, 2), w2cur (runs, max_steps), status (runs,), steps (runs,)) in the order given.
    """
    n_runs = len(scenario_index)
    positions = np.zeros((n_runs, max_steps + 1, 2), dtype=dtype)
    w2cur = np.zeros((n_runs, max_steps), dtype=dtype)
    status = np.zeros(n_runs, dtype=np.int32)
    steps = np.zeros(n_runs, dtype=np.int32)
    programs = {}
    for r, g in enumerate(grid_index):
        p = points[g]
        programs.setdefault((p["K"], p["variant"], p["collision_check"]), []).append(r)
    for rows in programs.values():
        rows = np.asarray(rows)
        size = min(REPLAY_BATCH, 1 << (len(rows) - 1).bit_length())  # one padded shape per program
        for b0 in range(0, len(rows), size):
            part = rows[b0 : b0 + size]
            pad = np.concatenate([part, np.full(size - len(part), part[-1])])
            chosen = [points[grid_index[r]] for r in pad]
            gradual = np.array([p["restore"] == "gradual" for p in chosen])
            params = Params.stack({**p, "restore": RESTORES[0]} for p in chosen)
            with jax.enable_x64(dtype == "float64"):
                metrics, traces = run_lanes_jit(
                    scenarios.subset(scenario_index[pad]).batch(dtype), params.as_arrays(dtype), jnp.ones(size, bool),
                    jnp.asarray(gradual), max_steps=max_steps, trajectories=True,
                )
                n = len(part)
                positions[part] = np.asarray(traces.position)[:n]
                w2cur[part] = np.asarray(traces.w2cur)[:n]
                status[part] = np.asarray(metrics.status)[:n]
                steps[part] = np.asarray(metrics.steps)[:n]
    return positions, w2cur, status, steps
