"""The sweep's compute: the work-queue kernel that gives a chunk's metrics, and the replay
of chosen runs with their trajectories (for the recording).

:func:`simulate_queue` (and :func:`simulate_queue_sharded`, its split over devices) steps
``lanes`` runs together with :func:`apfjax.planner.plan_step` and refills a finished
run's lane with the next pending run. :func:`replay` rolls chosen runs out again with
:func:`apfjax.planner.simulate_runs` to keep their trajectories. No I/O: the sweep
writes the tables (:mod:`apfjax.sweep.chunks`) and the recording logs the replays
(:mod:`apfjax.recording`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from apfjax.metrics import Metrics, check_dtypes
from apfjax.params import STATIC_FIELDS, Params
from apfjax.planner import RUNNING, PlanState, heading_constant, init_state, plan_step, run_metrics, simulate_runs_jit, step_budget
from apfjax.scenarios import ScenarioBatch, Scenarios

REPLAY_BATCH = 1024  # runs per replay call (padded, so one compile per program)


class _Queue(NamedTuple):
    """Carry of :func:`simulate_queue`: ``B`` lanes working through ``N`` runs."""

    run: jax.Array  # (B,) int32 run held by each lane; N when idle
    state: PlanState  # (B,) leaves
    scenario: ScenarioBatch  # (B,) leaves: each lane's scenario
    params: Params  # (B,) numeric leaves: each lane's parameter point
    budget: jax.Array  # (B,) int32
    next_run: jax.Array  # () int32 first run not yet started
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
    while runs are pending. Each run follows exactly the steps of :func:`apfjax.planner.simulate`.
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
    # The output buffers take each metric's dtype from what the step computes (checked
    # against its kind in apfjax.metrics), never from a list kept in step with Metrics.
    lane_metrics = check_dtypes(jax.eval_shape(jax.vmap(run_metrics), st0, sc0), batch.start.dtype)
    out0 = jax.tree.map(lambda m: jnp.zeros((N,), m.dtype), lane_metrics)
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
        metrics = jax.vmap(run_metrics)(state, q.scenario)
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
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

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


def replay(scenarios: Scenarios, points: list[dict], scenario_index: np.ndarray, grid_index: np.ndarray,
           *, max_steps: int, dtype: str = "float32"):
    """Roll out the chosen runs again, keeping their trajectories.

    Runs are grouped by program (``K``, ``restore``, ``variant``) and replayed in padded
    batches of REPLAY_BATCH. Returns (positions (R, max_steps + 1, 2), w2cur (R,
    max_steps), status (R,), steps (R,)) in the order given.
    """
    R = len(scenario_index)
    positions = np.zeros((R, max_steps + 1, 2), dtype=dtype)
    w2cur = np.zeros((R, max_steps), dtype=dtype)
    status = np.zeros(R, dtype=np.int32)
    steps = np.zeros(R, dtype=np.int32)
    programs = {}
    for r, g in enumerate(grid_index):
        p = points[g]
        programs.setdefault(tuple(p[f] for f in STATIC_FIELDS), []).append(r)
    for rows in programs.values():
        rows = np.asarray(rows)
        size = min(REPLAY_BATCH, 1 << (len(rows) - 1).bit_length())  # one padded shape per program
        for b0 in range(0, len(rows), size):
            part = rows[b0 : b0 + size]
            pad = np.concatenate([part, np.full(size - len(part), part[-1])])
            params = Params.stack(points[grid_index[r]] for r in pad)
            with jax.enable_x64(dtype == "float64"):
                metrics, recs = simulate_runs_jit(
                    scenarios.subset(scenario_index[pad]).batch(dtype), params.as_arrays(dtype), max_steps=max_steps,
                )
                n = len(part)
                positions[part] = np.asarray(recs.position)[:n]
                w2cur[part] = np.asarray(recs.w2cur)[:n]
                status[part] = np.asarray(metrics.status)[:n]
                steps[part] = np.asarray(metrics.steps)[:n]
    return positions, w2cur, status, steps
