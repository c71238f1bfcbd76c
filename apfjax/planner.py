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

from apfjax import potentials
from apfjax.params import Params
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


def init_state(scenario: ScenarioBatch, params: Params) -> PlanState:
    """The state before the first step of one run (one scenario, one parameter point)."""
    dtype = scenario.start.dtype
    clear = _min_clearance_at(scenario.start, scenario)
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
    cands = potentials.candidates(p, headings, params.lam)
    u_a = potentials.attractive(cands, scenario.goal, params.w_a)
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

    Written as a min followed by a min over matching indices: XLA:CPU compiles
    ``jnp.argmin`` to a variadic (value, index) reduction that is several times slower
    than these two plain reductions, and it would dominate the step.
    """
    K = u.shape[0]
    best = jnp.min(u)
    k = jnp.min(jnp.where(u == best, jnp.arange(K, dtype=jnp.int32), K))
    return jnp.minimum(k, K - 1)


def plan_step(state: PlanState, t, scenario: ScenarioBatch, params: Params, headings, budget):
    """One step of one run: ``(state, t) -> (state', record)``; absorbing once finished.

    t: () int32 step index, budget: () int32 step budget, headings: (K, 2).
    """
    K = headings.shape[0]
    active = (state.status == RUNNING) & (t < budget)

    u = total_potential(state.p, state.w2cur, scenario, params, headings)
    k = first_argmin(u)
    p_next = state.p + params.lam * headings[k]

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
    clear = jnp.min(jnp.where(scenario.obstacle_mask, dist - scenario.obstacle_radius - scenario.robot_radius, jnp.inf), initial=jnp.inf)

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


def simulate(scenario: ScenarioBatch, params: Params, headings, *, max_steps: int, trajectories: bool = True):
    """Roll out one scenario at one parameter point for ``max_steps`` steps.

    scenario: one scenario (no batch axis), params: scalar leaves, headings: (K, 2).
    Returns ``(Metrics, records)`` where ``records`` (or ``None`` when
    ``trajectories=False``) holds positions ``(max_steps + 1, 2)``, w2cur
    ``(max_steps,)`` and headings ``(max_steps,)``.
    """
    budget = step_budget(scenario, params, max_steps)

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


def _min_clearance_at(p, scenario: ScenarioBatch):
    dist = potentials.obstacle_distances(p, scenario.obstacle_xy)
    clear = jnp.where(scenario.obstacle_mask, dist - scenario.obstacle_radius - scenario.robot_radius, jnp.inf)
    return jnp.min(clear, initial=jnp.inf)


def simulate_batch(batch: ScenarioBatch, params: Params, headings, *, max_steps: int, trajectories: bool = True, grid: bool = False):
    """``simulate`` over ``S`` scenarios and, when ``grid``, ``G`` parameter points.

    Outputs lead with ``(G, S)`` (grid) or ``(S,)``.
    """
    run = lambda sc, pa: simulate(sc, pa, headings, max_steps=max_steps, trajectories=trajectories)  # noqa: E731
    over_scenarios = jax.vmap(run, in_axes=(0, None))
    if grid:
        return jax.vmap(over_scenarios, in_axes=(None, 0))(batch, params)
    return over_scenarios(batch, params)


simulate_batch_jit = jax.jit(simulate_batch, static_argnames=("max_steps", "trajectories", "grid"))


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
    if max_steps is None:
        max_steps = largest_budget(scenarios, params)
    max_steps = int(max_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    grid = params.grid_size is not None
    with jax.enable_x64(dtype == "float64"):
        headings = jnp.asarray(potentials.heading_table(params.K), dtype=dtype)
        metrics, recs = simulate_batch_jit(
            scenarios.batch(dtype), params.as_arrays(dtype), headings,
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
