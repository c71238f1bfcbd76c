"""The planner: one step as a pure function, a rollout as a ``lax.scan`` of it, and the
batched, ``jit``-compiled rollout over scenarios and parameter grid points.

Per scenario and parameter point (SPEC section 1): pick the heading of least total
potential (ties to the lowest index), step, test collision then arrival, count a stall
when the step undoes the previous one, adapt ``w2cur``. A finished run is frozen.
Nothing raises inside ``jit``; statuses come back as integer codes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from apfjax import limits, potentials
from apfjax.params import NUMERIC_FIELDS, Params
from apfjax.scenarios import ScenarioBatch, Scenarios

STATUS_NAMES = ("reached", "collided", "timeout")
REACHED, COLLIDED, TIMEOUT = 0, 1, 2
RUNNING = -1  # internal: still stepping
METRIC_NAMES = (
    "status",
    "steps",
    "path_length",
    "path_ratio",
    "min_clearance",
    "stall_events",
    "final_distance",
    "turning",
)


class PlanState(NamedTuple):
    """The scan carry of one run."""

    p: Any  # (2,) position
    p_prev: Any  # (2,) position one step earlier (== p before the first step)
    w2cur: Any  # () obstacle scale for the next step
    status: Any  # () int32, RUNNING or a final code
    steps: Any  # () int32 steps taken
    stall_events: Any  # () int32
    path_length: Any  # ()
    turning: Any  # () radians
    last_heading: Any  # () int32, -1 before the first step
    min_clearance: Any  # () over visited positions; +inf without obstacles


class StepRecord(NamedTuple):
    """What one step leaves in the trajectory."""

    position: Any  # (2,) position after the step (repeats once finished)
    w2cur: Any  # () the w2cur this step used (unchanged once finished)
    heading: Any  # () int32 chosen heading index, -1 when no step was taken


class Metrics(NamedTuple):
    """The per-run metrics of SPEC section 1; shapes ``(...)`` of the batch."""

    status: Any  # int32 code into STATUS_NAMES
    steps: Any  # int32
    path_length: Any
    path_ratio: Any
    min_clearance: Any
    stall_events: Any  # int32
    final_distance: Any
    turning: Any


def step_budget(scenario: ScenarioBatch, params: Params, max_steps: int):
    """() int32 ``min(max_steps, ceil(budget_ratio * |goal - start| / lam))``."""
    dist = _norm(scenario.goal - scenario.start)
    raw = jnp.ceil(params.budget_ratio * dist / params.lam)
    return jnp.minimum(raw, max_steps).astype(jnp.int32)


def heading_constant(K: int, dtype):
    """(K, 2) the heading table of :func:`potentials.heading_table`, made inside the
    traced program so that it is a compile-time constant: XLA then folds the headings
    into the compiled potential, which runs about 1.7 times faster than with the table
    passed in as a runtime argument."""
    return jnp.asarray(potentials.heading_table(K), dtype=dtype)


def init_state(scenario: ScenarioBatch, params: Params) -> PlanState:
    """The state before the first step of one run (one scenario, one parameter point)."""
    dtype = scenario.start.dtype
    clear = _min_clearance(potentials.obstacle_distances(scenario.start, scenario.obstacle_xy), scenario)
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
    )


def total_potential(p, w2cur, scenario: ScenarioBatch, params: Params, headings):
    """(K,) attractive + obstacle potential at the candidates ``p + lam * u_k``.

    p: (2,), w2cur: (), headings: (K, 2); ``params.variant`` picks the obstacle term.
    """
    u_a = potentials.attractive(p, scenario.goal, headings, params.lam, params.w_a)
    if params.variant == "adaptive":
        x = potentials.adaptive_exponent(
            p, headings, params.lam, params.sigma, scenario.robot_radius,
            scenario.obstacle_xy, scenario.obstacle_radius, scenario.obstacle_influence, scenario.obstacle_mask,
        )
        return u_a + potentials.adaptive_obstacle(x, w2cur)
    return u_a + potentials.traditional_obstacle(
        p, headings, params.lam, scenario.robot_radius,
        scenario.obstacle_xy, scenario.obstacle_radius, scenario.obstacle_influence, scenario.obstacle_mask,
        params.eta, params.rho0,
    )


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


def plan_step(state: PlanState, t, scenario: ScenarioBatch, params: Params, headings, budget):
    """One step of one run: ``(state, t) -> (state', record)``; absorbing once finished.

    t: () int32 step index, budget: () int32 step budget, headings: (K, 2).
    """
    K = headings.shape[0]
    active = (state.status == RUNNING) & (t < budget)

    u = total_potential(state.p, state.w2cur, scenario, params, headings)
    # One gather from a (K, 3) table of (u_x, u_y, k) takes everything the rest of the
    # step needs from the chosen heading: with k's only consumer a gather, XLA computes
    # the heading scan once instead of fusing a copy of it into every use of k.
    table = jnp.concatenate([headings, jnp.arange(K, dtype=headings.dtype)[:, None]], axis=1)
    chosen = table[first_argmin(u)]
    k = chosen[2].astype(jnp.int32)
    p_next = state.p + params.lam * chosen[:2]

    dist = potentials.obstacle_distances(p_next, scenario.obstacle_xy)
    collided = jnp.any(scenario.obstacle_mask & (dist < scenario.robot_radius + scenario.obstacle_radius))
    reached = _norm(p_next - scenario.goal) <= params.goal_ratio * params.lam
    status = jnp.where(collided, COLLIDED, jnp.where(reached, REACHED, RUNNING)).astype(jnp.int32)

    stall = (state.steps > 0) & (_norm(p_next - state.p_prev) < params.stall_ratio * params.lam)
    if params.variant == "adaptive":
        lowered = jnp.maximum(params.kappa * state.w2cur, params.w2_floor_ratio * params.w2)
        if params.restore == "reset":
            restored = jnp.asarray(params.w2, state.w2cur.dtype)
        else:
            restored = jnp.minimum(state.w2cur / params.kappa, params.w2)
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
    )
    record = StepRecord(position=jnp.where(active, p_next, state.p), w2cur=state.w2cur, heading=jnp.where(active, k, -1))
    state = jax.tree.map(lambda n, o: jnp.where(active, n, o), new, state)
    return state, record


def simulate(scenario: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool = True):
    """Roll out one scenario at one parameter point for ``max_steps`` steps.

    scenario: one scenario (no batch axis), params: scalar leaves.
    Returns ``(Metrics, records)`` where ``records`` (or ``None`` when
    ``trajectories=False``) holds positions ``(max_steps + 1, 2)``, w2cur
    ``(max_steps,)`` and headings ``(max_steps,)``.
    """
    budget = step_budget(scenario, params, max_steps)
    headings = heading_constant(params.K, scenario.start.dtype)

    def body(state, t):
        state, rec = plan_step(state, t, scenario, params, headings, budget)
        return state, (rec if trajectories else None)

    state0 = init_state(scenario, params)
    final, recs = jax.lax.scan(body, state0, jnp.arange(max_steps, dtype=jnp.int32))
    metrics = _metrics(final, scenario)
    if not trajectories:
        return metrics, None
    positions = jnp.concatenate([scenario.start[None, :], recs.position], axis=0)
    return metrics, StepRecord(position=positions, w2cur=recs.w2cur, heading=recs.heading)


def _metrics(state: PlanState, scenario: ScenarioBatch) -> Metrics:
    straight = _norm(scenario.goal - scenario.start)
    return Metrics(
        status=jnp.where(state.status == RUNNING, TIMEOUT, state.status).astype(jnp.int32),
        steps=state.steps,
        path_length=state.path_length,
        path_ratio=state.path_length / straight,
        min_clearance=state.min_clearance,
        stall_events=state.stall_events,
        final_distance=_norm(state.p - scenario.goal),
        turning=state.turning,
    )


def _norm(v):
    return jnp.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _min_clearance(dist, scenario: ScenarioBatch):
    """() min over present obstacles of ``dist - r_i - R``; +inf without obstacles. dist: (M,)."""
    clear = jnp.where(scenario.obstacle_mask, dist - scenario.obstacle_radius - scenario.robot_radius, jnp.inf)
    return jnp.min(clear, initial=jnp.inf)


def simulate_batch(batch: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool = True, grid: bool = False):
    """``simulate`` over ``S`` scenarios and, when ``grid``, ``G`` parameter points.

    Outputs lead with ``(G, S)`` (grid) or ``(S,)``.
    """
    run = lambda sc, pa: simulate(sc, pa, max_steps=max_steps, trajectories=trajectories)  # noqa: E731
    over_scenarios = jax.vmap(run, in_axes=(0, None))
    if grid:
        return jax.vmap(over_scenarios, in_axes=(None, 0))(batch, params)
    return over_scenarios(batch, params)


simulate_batch_jit = jax.jit(simulate_batch, static_argnames=("max_steps", "trajectories", "grid"))


def simulate_runs(batch: ScenarioBatch, params: Params, *, max_steps: int, trajectories: bool = True):
    """``simulate`` over ``R`` runs, each with its own scenario and parameter point:
    ``batch`` leaves lead with ``(R,)`` and so do ``params``' numeric leaves. Used to
    replay chosen runs of a sweep (for their trajectories) with one compiled program."""
    run = lambda sc, pa: simulate(sc, pa, max_steps=max_steps, trajectories=trajectories)  # noqa: E731
    return jax.vmap(run, in_axes=(0, 0))(batch, params)


simulate_runs_jit = jax.jit(simulate_runs, static_argnames=("max_steps", "trajectories"))


@dataclasses.dataclass(frozen=True)
class RolloutResult:
    """What :func:`rollout` returns, as NumPy arrays; ``...`` is ``(G,)`` with a grid, else ``()``.

    positions: (..., S, max_steps + 1, 2)   p_0 .. p_max_steps (frozen once finished)
    w2cur: (..., S, max_steps)               the w2cur each step used
    heading: (..., S, max_steps)             chosen heading index, -1 once finished
    status: (..., S) int codes into ``STATUS_NAMES``; ``status_names`` gives strings
    steps, stall_events: (..., S) ints; path_length, path_ratio, min_clearance,
    final_distance, turning: (..., S) floats.
    """

    names: tuple[str, ...]
    params: Params
    max_steps: int
    positions: np.ndarray | None
    w2cur: np.ndarray | None
    heading: np.ndarray | None
    status: np.ndarray
    steps: np.ndarray
    path_length: np.ndarray
    path_ratio: np.ndarray
    min_clearance: np.ndarray
    stall_events: np.ndarray
    final_distance: np.ndarray
    turning: np.ndarray

    STATUS_NAMES = STATUS_NAMES

    @property
    def status_names(self) -> np.ndarray:
        """(..., S) status strings."""
        return np.asarray(STATUS_NAMES, dtype=object)[self.status]

    def metrics(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in METRIC_NAMES}


def largest_budget(scenarios: Scenarios, params: Params) -> int:
    """The largest step budget over scenarios and grid points (float64, host)."""
    dist = np.hypot(*(scenarios.goal - scenarios.start).T)
    lam = np.atleast_1d(np.asarray(params.lam, np.float64))
    ratio = np.atleast_1d(np.asarray(params.budget_ratio, np.float64))
    return int(np.max(np.ceil(ratio[:, None] * dist[None, :] / lam[:, None])))


def rollout(
    scenarios: Scenarios,
    params: Params | None = None,
    *,
    max_steps: int | None = None,
    dtype: str = "float32",
    trajectories: bool = True,
) -> RolloutResult:
    """Roll out every scenario at every parameter point.

    scenarios: ``S`` scenarios; params: scalars, or ``(G,)`` grid axes.
    max_steps: the static scan length (default: the largest step budget, so that the
    budget decides). dtype: "float32" or "float64" (float64 is enabled for this call
    only). trajectories: keep positions / w2cur / headings (set ``False`` for metrics
    only, which needs far less memory).
    """
    params = (params or Params()).validate()
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    limits.check_numerics(scenarios, {f: getattr(params, f) for f in NUMERIC_FIELDS}, dtype, source="rollout")
    if max_steps is None:
        max_steps = largest_budget(scenarios, params)
    max_steps = int(max_steps)
    limits.check_max_steps(max_steps, "rollout")
    grid = params.grid_size is not None
    with jax.enable_x64(dtype == "float64"):
        metrics, recs = simulate_batch_jit(
            scenarios.batch(dtype), params.as_arrays(dtype),
            max_steps=max_steps, trajectories=trajectories, grid=grid,
        )
        metrics = jax.tree.map(np.asarray, metrics)
        recs = jax.tree.map(np.asarray, recs) if recs is not None else None
    return RolloutResult(
        names=scenarios.names,
        params=params,
        max_steps=max_steps,
        positions=recs.position if recs is not None else None,
        w2cur=recs.w2cur if recs is not None else None,
        heading=recs.heading if recs is not None else None,
        **metrics._asdict(),
    )


class _Queue(NamedTuple):
    """Carry of :func:`simulate_queue`: ``B`` lanes working through ``N`` runs."""

    run: Any  # (B,) int32 run held by each lane; N when idle
    state: PlanState  # (B,) leaves
    scenario: ScenarioBatch  # (B,) leaves: each lane's scenario
    params: Params  # (B,) numeric leaves: each lane's parameter point
    budget: Any  # (B,) int32
    next_run: Any  # () int32 first run not yet started
    out: Metrics  # (N,) leaves


def _take(tree, index):
    return jax.tree.map(lambda a: a[index], tree)


def _select(mask, new, old):
    return jax.tree.map(lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o), new, old)


def simulate_queue(batch: ScenarioBatch, params: Params, n_runs=None, first_run=0, *, max_steps: int, lanes: int,
                   refill_every: int = 8):
    """Metrics of every (grid point, scenario) run, computed by ``lanes`` lanes that each
    take the next pending run as soon as theirs finishes (a work queue).

    batch: ``S`` scenarios; params: numeric leaves of shape ``(G,)``; run ``r`` is grid
    point ``r // S`` with scenario ``r % S``. Only runs ``first_run <= r < n_runs`` are
    computed (the rest is padding, or another device's share; their metrics are zeros);
    default all ``G * S``.
    Returns Metrics with leaves ``(G, S)``. Unlike a fixed-length scan over the whole batch, finished
    runs cost nothing: the loop ends when the last run does, and a lane never idles
    while runs are pending. Each run follows exactly the steps of :func:`simulate`.
    """
    S = batch.start.shape[0]
    G = params.w2.shape[0]
    N = G * S
    B = min(lanes, N)

    def load(run):
        """(B,) runs -> their scenarios, parameters, initial states and budgets."""
        safe = jnp.minimum(run, N - 1)
        sc = _take(batch, safe % S)
        pa = _take(params, safe // S)
        state = jax.vmap(init_state)(sc, pa)
        budget = jax.vmap(lambda s, p: step_budget(s, p, max_steps))(sc, pa)
        return sc, pa, state, budget

    n_runs = jnp.asarray(N if n_runs is None else n_runs, jnp.int32)
    first_run = jnp.asarray(first_run, jnp.int32)
    run0 = first_run + jnp.arange(B, dtype=jnp.int32)
    run0 = jnp.where(run0 < n_runs, run0, N)
    sc0, pa0, st0, bu0 = load(run0)
    metric_dtypes = Metrics(*(jnp.int32, jnp.int32) + (batch.start.dtype,) * 3 + (jnp.int32,) + (batch.start.dtype,) * 2)
    out0 = Metrics(*(jnp.zeros((N,), d) for d in metric_dtypes))
    carry = _Queue(run0, st0, sc0, pa0, bu0, first_run + B, out0)

    headings = heading_constant(params.K, batch.start.dtype)
    step = jax.vmap(lambda st, sc, pa, bu: plan_step(st, st.steps, sc, pa, headings, bu)[0])

    def cond(q: _Queue):
        return jnp.any(q.run < N)

    def body(q: _Queue):
        # Several steps between refills: a finished run idles at most refill_every - 1
        # steps, and the gathers and scatters of a refill are paid once per block.
        state = jax.lax.fori_loop(0, refill_every, lambda _, st: step(st, q.scenario, q.params, q.budget), q.state)
        holding = q.run < N
        finished = holding & ((state.status != RUNNING) | (state.steps >= q.budget))
        metrics = jax.vmap(_metrics)(state, q.scenario)
        out = jax.tree.map(lambda o, m: o.at[jnp.where(finished, q.run, N)].set(m, mode="drop"), q.out, metrics)
        rank = (jnp.cumsum(finished.astype(jnp.int32)) - 1).astype(jnp.int32)
        candidate = q.next_run + rank
        new_run = jnp.where(finished, jnp.where(candidate < n_runs, candidate, N), q.run)
        refill = finished & (new_run < N)
        sc_new, pa_new, st_new, bu_new = load(new_run)
        return _Queue(
            run=new_run,
            state=_select(refill, st_new, state),
            scenario=_select(refill, sc_new, q.scenario),
            params=_select(refill, pa_new, q.params),
            budget=jnp.where(refill, bu_new, q.budget),
            next_run=(q.next_run + jnp.sum(finished.astype(jnp.int32))).astype(jnp.int32),
            out=out,
        )

    final = jax.lax.while_loop(cond, body, carry)
    return jax.tree.map(lambda a: a.reshape(G, S), final.out)


simulate_queue_jit = jax.jit(simulate_queue, static_argnames=("max_steps", "lanes", "refill_every"))


def simulate_queue_sharded(batch: ScenarioBatch, params: Params, n_runs, *, max_steps: int, lanes: int,
                           devices, refill_every: int = 8):
    """:func:`simulate_queue` with the runs split over ``devices`` (for example the host
    CPU devices that ``jax_num_cpu_devices`` makes, one per core): each device works
    through a contiguous share with its own lanes, so every core stays busy, small
    operations included. Returns Metrics (G, S) like ``simulate_queue``."""
    from jax.sharding import Mesh, PartitionSpec as P

    mesh = Mesh(np.array(devices), ("d",))
    D = len(devices)

    def share(batch, params, n_runs):
        d = jax.lax.axis_index("d")
        per = (n_runs + D - 1) // D
        lo = jnp.minimum(d * per, n_runs)
        hi = jnp.minimum(lo + per, n_runs)
        m = simulate_queue(batch, params, hi, lo, max_steps=max_steps, lanes=lanes, refill_every=refill_every)
        return jax.tree.map(lambda a: a[None], m)

    parts = jax.shard_map(share, mesh=mesh, in_specs=(P(), P(), P()), out_specs=P("d"), check_vma=False)(
        batch, params, n_runs
    )
    per = (n_runs + D - 1) // D
    owner = jnp.minimum(jnp.arange(parts.status.shape[1] * parts.status.shape[2]) // jnp.maximum(per, 1), D - 1)
    owner = owner.reshape(parts.status.shape[1:])
    return jax.tree.map(lambda a: jnp.take_along_axis(a, owner[None], axis=0)[0], parts)


simulate_queue_sharded_jit = jax.jit(simulate_queue_sharded, static_argnames=("max_steps", "lanes", "devices", "refill_every"))
