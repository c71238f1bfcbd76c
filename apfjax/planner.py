"""The planner: one step as a pure function, a rollout as a ``lax.scan`` of it, and the
batched, ``jit``-compiled rollout over scenarios and parameter grid points.

Everything here is a pure function of explicit pytrees (:class:`ScenarioBatch`,
:class:`Params`, :class:`PlanState`); the host-side entry point (validation, dtype,
NumPy results) is :func:`apfjax.rollouts.rollout`, the sweep's work-queue kernel is
:mod:`apfjax.kernels`, and the metrics are defined in :mod:`apfjax.metrics`.

Per scenario and parameter point (docs/method.md): pick the heading of least total
potential (ties to the lowest index), step, test collision (at the new position, or along
the step's segment with ``collision_check = "swept"``) then arrival, count a stall when
the step undoes the previous one, adapt ``w2cur``, and keep the deepest cut of a step's
segment into an obstacle whichever rule decides. A finished run is frozen.
Nothing raises inside ``jit``; statuses come back as integer codes.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from apfjax import choice, culling, potentials
from apfjax.choice import first_argmin, heading_constant, total_potential
from apfjax.errors import InputError, short
from apfjax.limits import check_max_steps
from apfjax.metrics import COLLIDED, REACHED, TIMEOUT, Metrics
from apfjax.params import Params, register_pytree
from apfjax.scenarios import ScenarioBatch

register_pytree()  # Params is handed to JAX from here on

RUNNING = -1  # internal: still stepping

__all__ = [
    "PlanState", "RUNNING", "StepTrace", "culled_headings", "first_argmin", "heading_constant", "init_state", "plan_step", "run_metrics", "simulate",
    "simulate_batch", "simulate_batch_jit", "simulate_runs", "simulate_runs_jit", "step_budget", "total_potential",
]


class PlanState(NamedTuple):
    """The scan carry of one run."""

    p: jax.Array  # (2,) position
    p_prev: jax.Array  # (2,) position one step earlier (== p before the first step)
    w2cur: jax.Array  # () obstacle scale for the next step
    status: jax.Array  # () int32, RUNNING or a final code
    steps: jax.Array  # () int32 steps taken
    stall_events: jax.Array  # () int32
    path_length: jax.Array  # ()
    turning: jax.Array  # () radians
    last_heading: jax.Array  # () int32, -1 before the first step
    min_clearance: jax.Array  # () over visited positions; +inf without obstacles
    p_cut: jax.Array  # () the cut at p, max over present obstacles of (R + r_i - |p - o_i|)+, while running (0 after the first step)
    max_cut: jax.Array  # () max over the steps taken of their segments' cuts
    cut_steps: jax.Array  # () int32 steps whose segment has a positive cut


class StepTrace(NamedTuple):
    """What one step leaves in the trajectory."""

    position: jax.Array  # (2,) position after the step (repeats once finished)
    w2cur: jax.Array  # () the w2cur this step used (unchanged once finished)
    heading: jax.Array  # () int32 chosen heading index, -1 when no step was taken


def _checked_max_steps(max_steps, source: str) -> int:
    """``max_steps`` as an int if it is an integer in ``[1, MAX_STEPS]`` (not a bool), else
    :class:`InputError`. Checked while tracing (it is static): a scan of 0 steps would
    report every run as a timeout, and 2.5 steps has no meaning."""
    if not isinstance(max_steps, numbers.Integral) or isinstance(max_steps, (bool, np.bool_)) or max_steps < 1:
        raise InputError(f"must be an integer >= 1, got {short(max_steps)}", source=source, field="max_steps")
    max_steps = int(max_steps)
    check_max_steps(max_steps, source)
    return max_steps


def step_budget(scenario: ScenarioBatch, params: Params, max_steps: int):
    """() int32 ``min(max_steps, ceil(budget_ratio * |goal - start| / lam),
    max(floor(time_limit / dt), 1))`` with ``dt = lam / speed``, in the working dtype.

    Every division is :func:`_quotient`'s (correctly rounded in every program), so each
    kernel, culled or not, work queue or not, computes the same budget, and in float64 the
    time term is the host's (:func:`apfjax.limits.time_steps`) bit for bit.
    ``time_limit = inf`` makes the time term inf, which leaves the budget exactly what it
    is without it. The minimum is taken in the working dtype before the cast, so that a
    huge quotient never overflows the int32."""
    dist = _norm(scenario.goal - scenario.start)
    raw = jnp.ceil(_quotient(params.budget_ratio * dist, params.lam))
    timed = jnp.maximum(jnp.floor(_quotient(params.time_limit, _quotient(params.lam, params.speed))), 1)
    return jnp.minimum(jnp.minimum(raw, timed), max_steps).astype(jnp.int32)


def init_state(scenario: ScenarioBatch, params: Params) -> PlanState:
    """The state before the first step of one run (one scenario, one parameter point)."""
    dtype = scenario.start.dtype
    dist = potentials.obstacle_distances(scenario.start, scenario)
    clear = _min_clearance(dist, scenario)
    return PlanState(
        p=scenario.start,
        p_prev=scenario.start,
        w2cur=jnp.asarray(params.w2, dtype),
        status=jnp.asarray(RUNNING, jnp.int32),
        steps=jnp.asarray(0, jnp.int32),
        stall_events=jnp.asarray(0, jnp.int32),
        path_length=jnp.asarray(0, dtype),
        turning=jnp.asarray(0, dtype),
        last_heading=jnp.asarray(-1, jnp.int32),
        min_clearance=clear,
        p_cut=_deepest_cut(scenario.robot_radius + scenario.obstacle_radius - dist, scenario),
        max_cut=jnp.asarray(0, dtype),
        cut_steps=jnp.asarray(0, jnp.int32),
    )


def _computed_once(k, steps):
    """() int32 ``k`` itself, from its own compiled loop, so that the heading scan that
    makes it runs once a step.

    XLA:CPU otherwise fuses the scan (120 compares and selects, cheap each) into the
    gather that reads the chosen heading, which evaluates its index once for every
    element it writes and every coordinate of the index: the scan ran several times a
    step and took as long as the potential itself (measured on AVX2, 10 obstacles). An
    integer division is one of the operations XLA will not copy into a consumer that reads
    an element more than once, so dividing by a one that the compiler cannot see is one
    (``steps >= 0``, always true: steps: () int32 count of steps taken) keeps the scan in a
    loop of its own whose (lanes,) result the gather reads. The value is exactly ``k``.
    """
    return jax.lax.div(k, (steps >= 0).astype(jnp.int32))


def culled_headings(state: PlanState, t, budget, scenario: ScenarioBatch, slots, params: Params, capacity: int | None):
    """(B,) int32 the headings ``B`` lanes' next step takes, chosen with the per-step cull
    (:func:`apfjax.choice.choose_headings`, ``capacity`` slots a lane), for
    :func:`plan_step`'s ``heading``; None (plan_step chooses over every slot) when
    ``capacity`` is None. state, budget, scenario, params: (B,)-leading; t: () or (B,)
    step index; slots: the scenario's obstacles slot-major (:class:`apfjax.culling.Slots`)."""
    if capacity is None:
        return None
    active = (state.status == RUNNING) & (t < budget)  # as plan_step's
    return choice.choose_headings(state.p, state.w2cur, active, scenario, slots, params, capacity)


def plan_step(state: PlanState, t, scenario: ScenarioBatch, params: Params, headings, budget, gradual=None, heading=None):
    """One step of one run: ``(state, t) -> (state', trace)``; absorbing once finished.

    t: () int32 step index, budget: () int32 step budget, headings: (K, 2).
    gradual: () bool, the restore rule as a traced value (True: gradual, False: reset),
    so that one compiled program serves both; default ``params.restore`` (static). The
    same arithmetic either way, so both give the same steps. heading: () int32, the
    heading this step takes when the caller has chosen it (:func:`apfjax.choice.choose_headings`,
    the same value as chosen here), or None.
    """
    K = headings.shape[0]
    active = (state.status == RUNNING) & (t < budget)

    if heading is None:
        heading = first_argmin(total_potential(state.p, state.w2cur, scenario, params, headings))
    # One gather from a (K, 3) table of (u_x, u_y, k) takes everything the rest of the
    # step needs from the chosen heading, and the index it reads is computed once
    # (:func:`_computed_once`).
    table = jnp.concatenate([headings, jnp.arange(K, dtype=headings.dtype)[:, None]], axis=1)
    chosen = table[_computed_once(heading, state.steps)]
    k = chosen[2].astype(jnp.int32)
    p_next = state.p + params.lam * chosen[:2]

    dist = potentials.obstacle_distances(p_next, scenario)
    gap = scenario.robot_radius + scenario.obstacle_radius  # (M,)
    step_cut = jnp.maximum(state.p_cut, _segment_cut(state.p, p_next, dist, gap, scenario))
    if params.collision_check == "swept":
        collided = step_cut > 0
    else:
        collided = jnp.any(scenario.obstacle_mask & (dist < gap))
    reached = _norm(p_next - scenario.goal) <= params.goal_ratio * params.lam
    status = jnp.where(collided, COLLIDED, jnp.where(reached, REACHED, RUNNING)).astype(jnp.int32)

    stall = (state.steps > 0) & (_norm(p_next - state.p_prev) < params.stall_ratio * params.lam)
    lowered = jnp.maximum(params.kappa * state.w2cur, params.w2_floor_ratio * params.w2)
    reset = jnp.asarray(params.w2, state.w2cur.dtype)
    gradual_restore = jnp.minimum(_quotient(state.w2cur, params.kappa), params.w2)
    if params.variant == "adaptive":
        restored = (reset if params.restore == "reset" else gradual_restore) if gradual is None else jnp.where(gradual, gradual_restore, reset)
        w2_next = jnp.where(stall, lowered, restored)
    else:
        w2_next = state.w2cur
    # A run that finishes on this step keeps the w2cur it used, so its w2 series ends flat.
    w2_next = jnp.where(status == RUNNING, w2_next, state.w2cur)

    dk = jnp.abs(k - state.last_heading) % K
    turn = jnp.where(state.last_heading >= 0, jnp.minimum(dk, K - dk) * (2.0 * math.pi / K), 0.0)
    clear = _min_clearance(dist, scenario)

    new = PlanState(
        p=p_next,
        p_prev=state.p,
        w2cur=w2_next,
        status=status,
        steps=state.steps + 1,
        stall_events=state.stall_events + stall.astype(jnp.int32),
        path_length=state.path_length + _norm(p_next - state.p),
        turning=state.turning + turn.astype(state.turning.dtype),
        last_heading=k,
        min_clearance=jnp.minimum(state.min_clearance, clear),
        p_cut=jnp.zeros_like(state.p_cut),  # a step that does not end the run ends clear of every obstacle
        max_cut=jnp.maximum(state.max_cut, step_cut),
        cut_steps=state.cut_steps + (step_cut > 0).astype(jnp.int32),
    )
    trace = StepTrace(position=jnp.where(active, p_next, state.p), w2cur=state.w2cur, heading=jnp.where(active, k, -1))
    state = jax.tree.map(lambda n, o: jnp.where(active, n, o), new, state)
    return state, trace


def simulate(scenario: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool = True):
    """Roll out one scenario at one parameter point for ``max_steps`` steps.

    scenario: one scenario (no batch axis), params: scalar leaves.
    Returns ``(Metrics, traces)`` where ``traces`` (or ``None`` when
    ``trajectories=False``) holds positions ``(max_steps + 1, 2)``, w2cur
    ``(max_steps,)`` and headings ``(max_steps,)``.
    """
    max_steps = _checked_max_steps(max_steps, "simulate")
    budget = step_budget(scenario, params, max_steps)
    headings = heading_constant(params.K, scenario.start.dtype)

    def body(state, t):
        state, trace = plan_step(state, t, scenario, params, headings, budget)
        return state, (trace if trajectories else None)

    state0 = init_state(scenario, params)
    final, traces = jax.lax.scan(body, state0, jnp.arange(max_steps, dtype=jnp.int32))
    metrics = run_metrics(final, scenario)
    if not trajectories:
        return metrics, None
    positions = jnp.concatenate([scenario.start[None, :], traces.position], axis=0)
    return metrics, StepTrace(position=positions, w2cur=traces.w2cur, heading=traces.heading)


def run_metrics(state: PlanState, scenario: ScenarioBatch) -> Metrics:
    """:class:`Metrics` with () leaves: one run's, from its final (or current) state; a run
    still stepping counts as a timeout. Each metric's dtype is its kind's (int32 or the state's
    float dtype; :func:`apfjax.metrics.check_dtypes` tells a mismatch)."""
    straight = _exact_norm(scenario.goal - scenario.start)
    return Metrics(
        status=jnp.where(state.status == RUNNING, TIMEOUT, state.status).astype(jnp.int32),
        steps=state.steps,
        path_length=state.path_length,
        path_ratio=_quotient(state.path_length, straight),  # correctly rounded in every program (see _quotient)
        min_clearance=state.min_clearance,
        stall_events=state.stall_events,
        final_distance=_exact_norm(state.p - scenario.goal),
        turning=state.turning,
        max_cut=state.max_cut,
        cut_steps=state.cut_steps,
    )


@jax.custom_batching.custom_vmap
def _quotient(a, b):
    """``a / b``, correctly rounded however the program is batched and compiled.

    XLA's algebraic simplifier compiles a division by a broadcast as a multiplication by the
    reciprocal (computed once), which is one ulp off in about a third of the quotients: the
    unculled batch, whose lanes share a point's kappa and lam (``vmap`` with the parameters
    unbatched), had its gradual restores ``w2cur / kappa`` one ulp away from the culled
    rollout's and the sweep kernels' (whose lanes each hold their own), and a step budget
    ``ceil(10 * 3 / 0.12)`` one step longer. So the divisor goes in lane-shaped (the rule
    below broadcasts what ``vmap`` left shared) behind an optimization barrier, which the
    simplifier does not look through: every program divides."""
    return a / jax.lax.optimization_barrier(b)


@_quotient.def_vmap
def _quotient_vmap(axis_size, in_batched, a, b):
    a, b = (x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)) for x, batched in zip((a, b), in_batched))
    return _quotient(a, b), True


def _exact_norm(v):
    """``_norm(v)`` with each square rounded on its own, in every program: XLA:CPU contracts
    a product and a sum into one fused multiply-add where both land in one loop, so the
    same expression rounds differently in differently fused programs. Each square goes
    through :func:`apfjax.choice.made_once` (a division by a one the compiler cannot see),
    which no multiply-add absorbs."""
    return jnp.sqrt(choice.made_once(v[..., 0] * v[..., 0]) + choice.made_once(v[..., 1] * v[..., 1]))


def _norm(v):
    return jnp.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _min_clearance(dist, scenario: ScenarioBatch):
    """() min over present obstacles of ``dist - r_i - R``; +inf without obstacles. dist: (M,)."""
    clear = jnp.where(scenario.obstacle_mask, dist - scenario.obstacle_radius - scenario.robot_radius, jnp.inf)
    return jnp.min(clear, initial=jnp.inf)


def _deepest_cut(cut, scenario: ScenarioBatch):
    """() ``max(0, max over present obstacles of cut)``; 0 without obstacles. cut: (M,)."""
    deepest = jnp.max(jnp.where(scenario.obstacle_mask, cut, -jnp.inf), initial=-jnp.inf)
    return jnp.maximum(deepest, 0.0).astype(cut.dtype)


def _segment_cut(p, p_next, dist, gap, scenario: ScenarioBatch):
    """() the deepest cut ``max(0, gap_i - dist(o_i, segment))`` of the step from p to
    p_next (2,) over present obstacles, but for the cut at p (the caller's); dist: (M,)
    ``|p_next - o_i|``, gap: (M,) ``R + r_i``.

    The segment's closest point to ``o_i`` is p, p_next, or, where the projection of ``o_i``
    falls strictly inside the step, its foot on the line, at ``|(p - o_i) x d| / |d|`` with
    ``d = p_next - p``: no square root per obstacle, and no cancellation. The cut at p is
    left out: it is 0 after the first step (a step that does not end the run ends clear of
    every present obstacle, under either collision check), and the start's is kept in the
    state. One reduction over the obstacles, per step.
    """
    d = p_next - p
    dd = d[0] * d[0] + d[1] * d[1]
    a = p - scenario.obstacle_xy  # (M, 2), as potentials' p - o
    along = a[:, 0] * d[0] + a[:, 1] * d[1]  # -(o - p).d
    across = jnp.abs(a[:, 0] * d[1] - a[:, 1] * d[0]) * (1.0 / jnp.sqrt(dd))
    inside = (along < 0) & (along > -dd)
    return _deepest_cut(jnp.maximum(gap - dist, jnp.where(inside, gap - across, -jnp.inf)), scenario)


def simulate_batch(batch: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool = True, grid: bool = False,
                   devices: tuple | None = None, cull="auto"):
    """``simulate`` over ``S`` scenarios and, when ``grid``, ``G`` parameter points.

    Outputs lead with ``(G, S)`` (grid) or ``(S,)``. ``devices``: split the scenarios over
    these JAX devices (``shard_map``), ``S`` a multiple of their number; each device runs
    the same vectorised program on its share (None or one device: not split). ``cull``:
    obstacle culling (:func:`apfjax.culling.choose_layout`; the same results either way).
    """
    max_steps = _checked_max_steps(max_steps, "simulate_batch")
    S, M = batch.obstacle_mask.shape
    # The layout from the whole batch's lanes, also when each device culls its share: every
    # device may then respill a 64th of the whole batch (measured at 1,000 obstacles, up to
    # 60 of 4,096 lanes overflow a block, more than a 64th of one device's share).
    cull_layout = culling.choose_layout(M, S * (params.w2.shape[0] if grid else 1), cull)

    def batched(b, p):
        if cull_layout is not None:
            return _simulate_culled(b, p, max_steps=max_steps, trajectories=trajectories, grid=grid, cull_layout=cull_layout)
        if not trajectories:
            return _simulate_until_done(b, p, max_steps=max_steps, grid=grid, cull=cull)
        capacity = choice.step_capacity(M, p, cull)
        if capacity is not None:
            return _simulate_choices_culled(b, p, max_steps=max_steps, grid=grid, capacity=capacity)
        run = lambda sc, pa: simulate(sc, pa, max_steps=max_steps, trajectories=trajectories)  # noqa: E731
        over_scenarios = jax.vmap(run, in_axes=(0, None))
        return jax.vmap(over_scenarios, in_axes=(None, 0))(b, p) if grid else over_scenarios(b, p)

    if devices is None or len(devices) < 2:
        return batched(batch, params)
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("d",))
    # The culled program too is split by shard_map (each device culls its own lanes). Measured
    # at 1,000 obstacles, 4,096 scenarios on two devices: 1.87 M scenario-steps/s against 1.54
    # with the batch laid over the devices by XLA's partitioner instead.
    return jax.shard_map(batched, mesh=mesh, in_specs=(P("d"), P()), out_specs=P(None, "d") if grid else P("d"),
                         check_vma=False)(batch, params)


CULL_BLOCK = 8  # steps per block of near obstacles in _simulate_culled
STAGE_BLOCK = 8  # steps of the metrics-only rollout between its checks for a run still stepping


def _lanes(batch: ScenarioBatch, params: Params, grid: bool):
    """Each run's scenario and parameters as (L,)-leading lanes: ``L = G * S`` (grid point
    major) or ``S``."""
    S = batch.start.shape[0]
    if not grid:
        return batch, jax.tree.map(lambda a: jnp.broadcast_to(a, (S,) + jnp.shape(a)), params)
    G = params.w2.shape[0]
    scenario = jax.tree.map(lambda a: jnp.broadcast_to(a[None], (G,) + a.shape).reshape((G * S,) + a.shape[1:]), batch)
    return scenario, jax.tree.map(lambda a: jnp.repeat(a, S, axis=0), params)


def _simulate_until_done(batch: ScenarioBatch, params: Params, *, max_steps: int, grid: bool, cull="auto"):
    """:func:`simulate_batch`'s metrics (one device, every slot, no trajectories), stepped in
    blocks of ``STAGE_BLOCK`` steps in a ``while_loop`` that ends once no run is still
    stepping, instead of a ``scan`` of ``max_steps`` steps: the same steps as ``simulate``,
    lane by lane (each lane holds its own parameters, as in the sweep kernels).

    Measured (float32, 4,096 scenes of 10 obstacles, 2 CPU devices): as fast as the scan
    while every run steps, and 2.2 times faster over 400 steps where 92% of the runs end
    within 120 (steps of finished lanes cost next to nothing here, unlike in the scan).
    Gathering the running lanes into batches of half the width, and a quarter, as they
    finish gained at most 5% on top, within the noise, for a compiled copy of the step per
    width, so it is not done."""
    S = batch.start.shape[0]
    scenario, lane_params = _lanes(batch, params, grid)
    T = STAGE_BLOCK
    headings = heading_constant(params.K, batch.start.dtype)
    budget = jax.vmap(lambda s, p: step_budget(s, p, max_steps))(scenario, lane_params)
    capacity = choice.step_capacity(batch.obstacle_mask.shape[-1], params, cull)  # the heading choice's per-step cull
    slots = culling.slot_major(scenario) if capacity is not None else None
    lane_step = jax.vmap(lambda st, t, sc, pa, bu, k: plan_step(st, t, sc, pa, headings, bu, heading=k)[0],
                         in_axes=(0, None, 0, 0, 0, 0))

    def step(state, t, scenario, lane_params, budget):
        k = culled_headings(state, t, budget, scenario, slots, lane_params, capacity)
        return lane_step(state, t, scenario, lane_params, budget, k)

    def going(carry):
        b, state = carry
        return (b * T < max_steps) & jnp.any((state.status == RUNNING) & (state.steps < budget))

    def block(carry):  # T steps; the last block's steps past max_steps are no steps (t >= budget)
        b, state = carry
        return b + 1, jax.lax.fori_loop(0, T, lambda j, st: step(st, b * T + j, scenario, lane_params, budget), state)

    _, final = jax.lax.while_loop(going, block, (jnp.zeros((), jnp.int32), jax.vmap(init_state)(scenario, lane_params)))
    return _by_run(final, scenario, (params.w2.shape[0], S) if grid else (S,))


def _simulate_choices_culled(batch: ScenarioBatch, params: Params, *, max_steps: int, grid: bool, capacity: int):
    """:func:`simulate_batch` with trajectories (one device, no block culling), as one batch of
    lanes (each with its own parameters) whose heading choice is culled per step
    (:func:`apfjax.choice.choose_headings`, ``capacity`` slots a lane): a ``scan`` of
    ``max_steps`` steps, the same steps and trajectories as ``simulate``, lane by lane."""
    S = batch.start.shape[0]
    scenario, lane_params = _lanes(batch, params, grid)
    headings = heading_constant(params.K, batch.start.dtype)
    budget = jax.vmap(lambda s, p: step_budget(s, p, max_steps))(scenario, lane_params)
    slots = culling.slot_major(scenario)
    lane_step = jax.vmap(lambda st, t, sc, pa, bu, k: plan_step(st, t, sc, pa, headings, bu, heading=k),
                         in_axes=(0, None, 0, 0, 0, 0))

    def body(state, t):
        return lane_step(state, t, scenario, lane_params, budget, culled_headings(state, t, budget, scenario, slots, lane_params,
                                                                                  capacity))

    final, traces = jax.lax.scan(body, jax.vmap(init_state)(scenario, lane_params), jnp.arange(max_steps, dtype=jnp.int32))
    per_step = jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), traces)  # (lanes, max_steps, ...)
    return _by_run(final, scenario, (params.w2.shape[0], S) if grid else (S,), per_step)


def _simulate_culled(batch: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool, grid: bool,
                     cull_layout: culling.CullLayout):
    """:func:`simulate_batch` (one device) as one batch of lanes stepped in blocks of
    ``CULL_BLOCK`` steps on their near obstacles (:func:`apfjax.culling.advance`): the
    same steps as ``simulate``, lane by lane."""
    S = batch.start.shape[0]
    G = params.w2.shape[0] if grid else None
    scenario, lane_params = _lanes(batch, params, grid)
    T = CULL_BLOCK
    headings = heading_constant(params.K, batch.start.dtype)
    budget = jax.vmap(lambda s, p: step_budget(s, p, max_steps))(scenario, lane_params)
    step = jax.vmap(lambda st, t, sc, pa, bu: plan_step(st, t, sc, pa, headings, bu), in_axes=(0, None, 0, 0, 0))

    def block(carry, b):
        state, hint = carry

        def run(sc, lanes):
            state, pa, bu = lanes

            def one(st, j):
                st, trace = step(st, b * T + j, sc, pa, bu)
                return st, (trace if trajectories else None)

            state, traces = jax.lax.scan(one, state, jnp.arange(T, dtype=jnp.int32))
            return state, jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), traces)  # lanes first

        running = (state.status == RUNNING) & (state.steps < budget)
        (state, traces), hint = culling.advance(run, lite, (state, lane_params, budget), state.p, lane_params, running,
                                              steps=T, layout=cull_layout, slots=slots, full=lambda: culling.lane_major(lite, slots),
                                              hint=hint)
        return (state, hint), traces

    # Once: the scenarios do not change. The blocks see the obstacles only as slots (with
    # the lane-major copy an operand of the loop, the culled program was measured a fifth
    # slower at 1,000 obstacles).
    slots = culling.slot_major(scenario)
    lite = culling.without_obstacles(scenario)
    state0 = jax.vmap(init_state)(scenario, lane_params)
    M, B = slots.mask.shape
    hint0 = (jnp.full((cull_layout.capacity + 2, B), M, jnp.int32), jnp.zeros((B,), bool))  # none yet: the first pass is whole
    blocks = -(-max_steps // T)
    if trajectories:
        (final, _), traces = jax.lax.scan(block, (state0, hint0), jnp.arange(blocks, dtype=jnp.int32))
    else:  # as _simulate_until_done: no block once every run has ended
        def going(carry):
            b, (state, _) = carry
            return (b < blocks) & jnp.any((state.status == RUNNING) & (state.steps < budget))

        _, (final, _) = jax.lax.while_loop(going, lambda c: (c[0] + 1, block(c[1], c[0])[0]), (jnp.zeros((), jnp.int32), (state0, hint0)))
    lead = (G, S) if grid else (S,)
    if not trajectories:
        return _by_run(final, scenario, lead)
    # (blocks, lanes, T, ...) -> (lanes, max_steps, ...)
    per_step = jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1).reshape((a.shape[1], -1) + a.shape[3:])[:, :max_steps], traces)
    return _by_run(final, scenario, lead, per_step)


def _by_run(final: PlanState, scenario: ScenarioBatch, lead: tuple, per_step: StepTrace | None = None):
    """(Metrics, StepTrace or None) with ``lead`` leading axes, (G, S) or (S,), from the
    lanes' final states and scenarios ((G * S,) leaves) and their steps' traces, per_step:
    (lanes, max_steps, ...) leaves (the positions after each step), or None."""
    shaped = lambda a: a.reshape(lead + a.shape[1:])  # noqa: E731
    metrics = jax.tree.map(shaped, jax.vmap(run_metrics)(final, scenario))
    if per_step is None:
        return metrics, None
    positions = jnp.concatenate([scenario.start[:, None, :], per_step.position], axis=1)
    return metrics, jax.tree.map(shaped, StepTrace(position=positions, w2cur=per_step.w2cur, heading=per_step.heading))


simulate_batch_jit = jax.jit(simulate_batch, static_argnames=("max_steps", "trajectories", "grid", "devices", "cull"))


def simulate_runs(batch: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool = True):
    """``simulate`` over ``n`` runs, each with its own scenario and parameter point:
    ``batch`` leaves lead with ``(n,)`` and so do ``params``' numeric leaves. Used to
    replay chosen runs of a sweep (for their trajectories) with one compiled program."""
    max_steps = _checked_max_steps(max_steps, "simulate_runs")
    run = lambda sc, pa: simulate(sc, pa, max_steps=max_steps, trajectories=trajectories)  # noqa: E731
    return jax.vmap(run, in_axes=(0, 0))(batch, params)


simulate_runs_jit = jax.jit(simulate_runs, static_argnames=("max_steps", "trajectories"))
