"""The host-side rollout: validated NumPy in, NumPy out, over scenarios and a parameter grid.

:func:`rollout` is the library's entry point (``apfjax.rollout``): it checks every
argument (the scenarios as a scenario file is checked, the parameters, the scan length),
sizes the work as the command line does (:mod:`apfjax.limits`: runs, steps, trajectory
and working memory, what the dtype can compute), all on the host before anything is
compiled or allocated, then runs the compiled :func:`apfjax.planner.simulate_batch` (or,
for metrics only, the work queue :func:`apfjax.kernels.simulate_queue`) in the requested
dtype and returns a :class:`RolloutResult` of NumPy arrays. Bad or too large input is one
:class:`~apfjax.errors.InputError`, ``rollout: ARGUMENT: what``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import numbers

import jax
import numpy as np

from apfjax import culling
from apfjax import limits as sizing
from apfjax.errors import InputError, short
from apfjax.limits import Limits, largest_budget
from apfjax.metrics import DERIVED_METRICS, METRIC_NAMES, STATUS_NAMES, run_time
from apfjax.params import NUMERIC_FIELDS, Params
from apfjax.planner import simulate_batch_jit
from apfjax.scenarios import Scenarios, validate_scenarios

QUEUE_RUNS = 256  # runs a device from which a metrics-only rollout goes through the work queue


def queue_lanes(runs: int) -> int | None:
    """Lanes a device for a metrics-only rollout of ``runs`` runs a device: a sixteenth of
    them (a power of two, 64 to 4,096), or None below :data:`QUEUE_RUNS` (every run in a
    lane of its own). The queue refills a finished run's lane with a waiting run, so a run
    that ends early stops costing work. Measured on 2 cores (AMD EPYC with AVX-512,
    float32, 4,096 scenes, 2,048 runs a device, benchmarks/contenders.py's scenes): over
    500 steps 3.3x the every-lane program at 10 obstacles and 1.75x at 100 in a 63 x 63
    arena; over 100 steps 1.06x at 10, 2.7x in dense clutter (100 in 20 x 20), but 0.73x
    at 100 in 63 x 63 and 0.59x at 1,000 in 100 x 100, where most runs use every step and
    the queue's short blocks pay their fixed work more often. 128 and 256 lanes a device
    were fastest (512 and 1,024 slower at every size measured)."""
    if runs < QUEUE_RUNS:
        return None
    return int(min(4096, max(64, 1 << ((runs // 16).bit_length() - 1))))


# A metrics-only rollout runs every run in a lane of its own, not the work queue, when at
# least this share of its runs cannot reach the goal within their step budget (each step
# moves lam): those end by a collision or at the budget, all together, so the queue has
# little to refill, and its many short blocks cost more than the every-lane program's few.
# Measured on 2 cores (AMD EPYC with AVX-512, float32, 4,096 scenes, benchmarks/
# contenders.py, results/contenders.json's "budgets"), the every-lane program against the
# queue, with the share: 1.73x at 100 obstacles in a 63 x 63 arena over 100 steps (0.84),
# 1.10x over 200 (0.37), 0.91x over 300 (0.04); 1.70x at 1,000 in 100 x 100 over 100 steps
# (0.93), 1.39x over 200 (0.68), 1.20x over 300 (0.39), 1.04x over 500 (0.03); 0.95x and
# 0.94x over 100 steps at 10 obstacles in 20 x 20 and in dense clutter (0.06).
UNREACHABLE_SHARE = 0.25


def unreachable(scenarios: Scenarios, params: Params, max_steps: int) -> np.ndarray:
    """(G, S) bool (G = 1 without a grid): the runs that cannot come within
    ``goal_ratio * lam`` of their goal in their step budget
    (:func:`apfjax.planner.step_budget`, the time limit's term included), as each step
    moves ``lam``: ``budget < |goal - start| / lam - goal_ratio``. On the host, in float64, from
    ``params``' scalars or ``(G,)`` axes."""
    dist = np.hypot(*(np.asarray(scenarios.goal, np.float64) - np.asarray(scenarios.start, np.float64)).T)  # (S,)
    field = lambda name: np.asarray(getattr(params, name), np.float64).reshape(-1, 1)  # noqa: E731  (G or 1, 1)
    lam, ratio, goal = field("lam"), field("budget_ratio"), field("goal_ratio")
    timed = sizing.time_steps(field("time_limit"), lam, field("speed"))  # (G or 1, 1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ideal = dist / lam  # (G, S)
        return np.minimum(np.minimum(np.ceil(ratio * ideal), timed), max_steps) < ideal - goal


def unreachable_share(scenarios: Scenarios, params: Params, max_steps: int) -> float:
    """The share of the runs that :func:`unreachable` finds (0 with none)."""
    runs = unreachable(scenarios, params, max_steps)
    return float(np.mean(runs)) if runs.size else 0.0


def metrics_lanes(scenarios: Scenarios, params: Params, max_steps: int, runs: int) -> int | None:
    """Lanes a device for a metrics-only rollout of ``runs`` runs a device: the work
    queue's (:func:`queue_lanes`), or None (every run in a lane of its own) below
    :data:`QUEUE_RUNS` runs or when :data:`UNREACHABLE_SHARE` of the runs cannot reach
    their goal within their budget (:func:`unreachable_share`)."""
    lanes = queue_lanes(runs)
    if lanes is not None and unreachable_share(scenarios, params, max_steps) >= UNREACHABLE_SHARE:
        return None  # every run ends by a collision or at its budget: nothing to refill
    return lanes


SOURCE = "rollout"  # the errors' source: rollout: ARGUMENT[: FIELD]: what is wrong
DTYPES = ("float32", "float64")


def _with_metric_fields(cls):
    """``cls`` as a frozen dataclass with one ``np.ndarray`` field per metric of
    :class:`apfjax.metrics.Metrics`, after the fields it declares, in the metrics' order."""
    for name in METRIC_NAMES:
        cls.__annotations__[name] = "np.ndarray"
    return dataclasses.dataclass(frozen=True)(cls)


@_with_metric_fields
class RolloutResult:
    """What :func:`rollout` returns, as NumPy arrays; ``...`` is ``(G,)`` with a grid, else ``()``.

    positions: (..., S, max_steps + 1, 2)   p_0 .. p_max_steps (frozen once finished)
    w2cur: (..., S, max_steps)               the w2cur each step used
    heading: (..., S, max_steps)             chosen heading index, -1 once finished
    time: (..., S) float64                   seconds, ``steps * dt`` with ``dt = lam / speed``
    and one (..., S) field per metric of :class:`apfjax.metrics.Metrics`, in its order:
    status: int codes into ``STATUS_NAMES`` (``status_names`` gives strings);
    steps, stall_events, cut_steps: ints; path_length, path_ratio, min_clearance,
    final_distance, turning, max_cut: floats.
    """

    names: tuple[str, ...]
    params: Params
    max_steps: int
    positions: np.ndarray | None
    w2cur: np.ndarray | None
    heading: np.ndarray | None
    time: np.ndarray

    STATUS_NAMES = STATUS_NAMES

    @property
    def status_names(self) -> np.ndarray:
        """(..., S) status strings."""
        return np.asarray(STATUS_NAMES, dtype=object)[self.status]

    def metrics(self) -> dict[str, np.ndarray]:
        """Every per-run metric: the kernel's (``METRIC_NAMES``), then those derived on the
        host (``apfjax.metrics.DERIVED_METRICS``: ``time``)."""
        return {name: getattr(self, name) for name in (*METRIC_NAMES, *DERIVED_METRICS)}


def rollout(
    scenarios: Scenarios,
    params: Params | None = None,
    *,
    max_steps: int | None = None,
    dtype: str = "float32",
    trajectories: bool = True,
    cull: str | int = "auto",
    limits: Limits = sizing.DEFAULT,
) -> RolloutResult:
    """Roll out every scenario at every parameter point.

    Args:
        scenarios: ``S`` scenarios (:class:`~apfjax.scenarios.Scenarios`: from
            ``Scenarios.from_records``, ``load_scenarios`` or a generator).
        params: scalars, or ``(G,)`` grid axes (default ``Params()``).
        max_steps: the static scan length, an integer >= 1 (default: the largest step
            budget, so that the budget decides).
        dtype: "float32" or "float64" (float64 is enabled for this call only).
        trajectories: keep positions / w2cur / headings (``False``: metrics only, which
            needs far less memory and, from :data:`QUEUE_RUNS` runs a device, runs as a
            work queue that gives a finished run's lane to a waiting run:
            :func:`queue_lanes`; the same metrics, bit for bit in float64 on one device;
            not when :data:`UNREACHABLE_SHARE` of the runs cannot reach their goal within
            their budget: :func:`metrics_lanes`).
        cull: exact obstacle culling (docs/method.md, "Culling"): ``"auto"`` (above 20
            obstacle slots, keeping as many near slots a lane as 95% of the runs have at
            their start: :func:`apfjax.culling.measured_cull`), ``0`` (never) or a near-slot capacity; float64 results are
            the same bits either way (float32: the same but for a rare near-tie that the
            differently compiled arithmetic rounds the other way); only the speed differs.
        limits: what the call may cost (:class:`apfjax.limits.Limits`, as ``apfjax
            sweep`` and ``apfjax plan``; ``Limits.lifted()`` is their ``--allow-large``).

    Compiled programs are kept in the persistent compile cache the command line uses
    (:func:`use_compile_cache`), so a later process loads them instead of compiling.

    Raises :class:`~apfjax.errors.InputError` (``rollout: ARGUMENT: what``) before anything
    is compiled or allocated for an argument a scenario file or the command line would
    refuse (a non-finite coordinate, a negative radius, a start touching an obstacle,
    ``max_steps=2.7``) and for work above ``limits``: grid points, runs, scenario-steps,
    the trajectories' memory, the working memory of running everything at once.

    With several JAX devices (one per CPU core: :func:`apfjax.use_all_cores` before JAX
    starts) the scenarios are split over all of them, each device running the same
    vectorised program on its share: the decisions (status, steps, stalls) are those of
    one device in float64 (tested); a distance or ``path_ratio`` may differ in its last
    unit, and in float32 a near-tie between two headings can in principle go the other way.
    """
    scenarios, params, max_steps, dtype, cull = _checked(scenarios, params, max_steps, dtype, trajectories, cull, limits)
    use_compile_cache()
    grid = params.grid_size is not None
    devices = tuple(jax.devices())
    S = len(scenarios)
    split = len(devices) > 1 and S > 1  # every device takes a share of the scenarios
    G = params.grid_size if grid else 1
    lanes = None if trajectories else metrics_lanes(scenarios, params, max_steps, -(-G * S // len(devices)))
    with jax.enable_x64(dtype == "float64"):
        batch = scenarios.batch(dtype)
        if lanes is not None:
            return _result(scenarios, params, max_steps, None, _queued(batch, params.as_arrays(dtype), grid, max_steps, cull, devices, lanes))
        if split:
            pad = -S % len(devices)  # the last scenario again, its copies' results dropped
            batch = jax.tree.map(lambda a: np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[-1:], pad, axis=0)]), batch)
        arrays = params.as_arrays(dtype)
        if isinstance(cull, str):  # "auto": a capacity that fits these scenes' near slots
            cull = culling.measured_cull(batch, arrays, grid=grid)
        metrics, traces = simulate_batch_jit(
            batch, arrays,
            max_steps=max_steps, trajectories=bool(trajectories), grid=grid, devices=devices if split else None, cull=cull,
        )
        keep = (lambda a: np.asarray(a)[:, :S]) if grid else (lambda a: np.asarray(a)[:S])
        metrics = jax.tree.map(keep, metrics)
        traces = jax.tree.map(keep, traces) if traces is not None else None
    return _result(scenarios, params, max_steps, traces, metrics)


def _queued(batch, arrays: Params, grid: bool, max_steps: int, cull, devices: tuple, lanes: int):
    """Metrics of every run through the work queue (:func:`queue_program`): (G, S) leaves
    with a grid, else (S,)."""
    program, args, static = queue_program(batch, arrays, grid=grid, max_steps=max_steps, cull=cull, devices=devices, lanes=lanes)
    metrics = program(*args, **static)
    return jax.tree.map(lambda a: np.asarray(a) if grid else np.asarray(a)[0], metrics)


def queue_program(batch, arrays: Params, *, grid: bool, max_steps: int, cull, devices: tuple, lanes: int):
    """The work queue a metrics-only :func:`rollout` runs (:func:`apfjax.kernels.simulate_queue`,
    split over ``devices``): (the jitted program, its arguments, its static arguments).
    Without a grid ``arrays``' scalars become one grid point; ``cull="auto"`` is measured
    on the scenes (:func:`apfjax.culling.measured_cull`)."""
    from apfjax import kernels

    points = arrays if grid else jax.tree.map(lambda a: np.asarray(a)[None], arrays)  # one grid point
    if isinstance(cull, str):
        cull = culling.measured_cull(batch, points, grid=True)
    args = (batch, points, np.int32(points.w2.shape[0] * batch.start.shape[0]))
    static = {"max_steps": max_steps, "lanes": lanes, "cull": cull}
    if len(devices) > 1:
        return kernels.simulate_queue_sharded_jit, args, {**static, "devices": devices}
    return kernels.simulate_queue_jit, args, static


def _result(scenarios: Scenarios, params: Params, max_steps: int, traces, metrics) -> RolloutResult:
    G = params.grid_size

    def axis(name):  # (G, 1) with a grid (a scalar broadcast), else ()
        value = np.asarray(getattr(params, name), np.float64)
        return value if G is None else np.broadcast_to(value, (G,))[:, None]

    return RolloutResult(
        names=scenarios.names,
        params=params,
        max_steps=max_steps,
        positions=traces.position if traces is not None else None,
        w2cur=traces.w2cur if traces is not None else None,
        heading=traces.heading if traces is not None else None,
        time=run_time(metrics.steps, axis("lam"), axis("speed")),
        **metrics._asdict(),
    )


@contextlib.contextmanager
def _as_argument(field):
    """Re-raise an InputError as ``rollout: FIELD``; ``field``: the new field, or a function
    of the old one."""
    try:
        yield
    except InputError as exc:
        new = field(exc.field) if callable(field) else field
        raise InputError(exc.detail, source=SOURCE, field=new) from None


def _integer(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


_cache_decided = False


def use_compile_cache() -> None:
    """Switch on, once per process, the persistent compile cache that ``apfjax sweep`` and
    ``apfjax plan`` use (:mod:`apfjax.compile_cache`), so that :func:`rollout` loads the
    programs an earlier process compiled. Left off when ``APFJAX_COMPILE_CACHE=off``, when
    it is already on, and when JAX's own persistent cache is configured in this process
    (``jax_compilation_cache_dir``): apfjax never changes a cache the user chose. A folder
    it cannot use is a warning, and the rollout compiles as without a cache."""
    global _cache_decided
    if _cache_decided:
        return
    _cache_decided = True
    from apfjax import compile_cache

    if compile_cache.enabled_dir() is not None or jax.config.jax_compilation_cache_dir:
        return
    if compile_cache.enable_compilation_cache() is not None:
        compile_cache.listen()  # its hits and writes counted, as the sweep's


def _checked(scenarios, params, max_steps, dtype, trajectories, cull, limits: Limits):
    """Every argument of :func:`rollout` checked and the work sized (host, NumPy, no
    allocation that grows with the work): (scenarios, params, max_steps, dtype, cull)."""
    scenarios = validate_scenarios(scenarios, SOURCE, "scenarios")
    if params is None:
        params = Params()
    elif not isinstance(params, Params):
        hint = "; pass apfjax.Params(**values)" if isinstance(params, dict) else ""
        raise InputError(f"must be apfjax.Params, got {type(params).__name__}{hint}", source=SOURCE, field="params")
    with _as_argument(lambda f: f"params.{f}" if f else "params"):
        params = params.validate()
    if isinstance(dtype, str) or dtype is None or isinstance(dtype, bool):
        name = dtype
    else:  # np.float32, np.dtype("float64"), jnp.float32
        try:
            name = np.dtype(dtype).name
        except TypeError:
            name = None
    if name not in DTYPES:
        raise InputError(f"must be 'float32' or 'float64', got {short(dtype)}", source=SOURCE, field="dtype")
    dtype = name
    if not isinstance(trajectories, (bool, np.bool_)):
        raise InputError(f"must be True or False, got {short(trajectories)}", source=SOURCE, field="trajectories")
    if _integer(cull) and cull >= 0:
        cull = int(cull)
    elif not (cull is None or cull is False or (isinstance(cull, str) and cull == "auto")):
        raise InputError(f"must be 'auto', 0 (never) or a positive near-slot capacity, got {short(cull)}", source=SOURCE,
                         field="cull")
    if max_steps is not None:
        if not _integer(max_steps) or max_steps < 1:
            raise InputError(f"must be an integer >= 1 (or None: the largest step budget), got {short(max_steps)}",
                             source=SOURCE, field="max_steps")
        max_steps = int(max_steps)
        sizing.check_max_steps(max_steps, SOURCE)
    if not isinstance(limits, Limits):
        raise InputError(f"must be apfjax.limits.Limits, got {type(limits).__name__}", source=SOURCE, field="limits")

    G, S, M = params.grid_size, len(scenarios), scenarios.capacity
    runs = (G or 1) * S
    blame = "params" if G is not None and G >= S else "scenarios"  # the larger factor of the runs
    if G is not None:
        sizing.check_grid(G, limits, SOURCE, field="params")
    sizing.check_headings([params.K], limits, SOURCE, "params.K")
    with _as_argument("scenarios"):
        sizing.check_scenarios(S, M, limits, SOURCE)
    with _as_argument(lambda f: f"params.{f}" if f in NUMERIC_FIELDS else f"scenarios: {f}"):
        sizing.check_numerics(scenarios, {f: getattr(params, f) for f in NUMERIC_FIELDS}, dtype, SOURCE)
    if max_steps is None:
        max_steps = largest_budget(scenarios, params)
        sizing.check_max_steps(max_steps, SOURCE, "max_steps", " (the default: the largest step budget, "
                               "min(ceil(budget_ratio * |goal - start| / lam), floor(time_limit / dt)); give max_steps or raise lam)")
    with _as_argument(lambda f: blame if f == "runs" else f):
        sizing.check_work(runs, max_steps, limits, SOURCE, what="the rollout")
    what = f"{G:,} grid points x {S:,} scenarios" if G is not None else f"{S:,} scenarios"
    itemsize = np.dtype(dtype).itemsize
    if trajectories:
        sizing.check_trajectories(runs, max_steps, limits, SOURCE, "trajectories",
                                  f"pass trajectories=False (metrics only) or fewer runs per call ({what})",
                                  bytes_per_step=3 * itemsize + 4)  # position (2), w2cur, heading (int32)
    metric_bytes = 8 * (len(METRIC_NAMES) + len(DERIVED_METRICS))
    sizing.check_working_memory(runs, sizing.rollout_bytes_per_run(params.K, M, dtype) + metric_bytes, limits,
                                SOURCE, blame, f"rolling out {what} at once",
                                "split them over several calls, or run them as a sweep (apfjax.sweep works in chunks)")
    return scenarios, params, max_steps, dtype, cull
