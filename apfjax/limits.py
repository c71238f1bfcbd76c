"""How large a sweep or a plan may be, and what the working dtype can compute faithfully.

Every sweep and plan is sized before any work starts (runs, steps, memory), so that a
typo such as a grid of 10⁹ points or ``--lam 1e-6`` is refused in a second with one line
instead of hanging or exhausting memory. The *soft* limits (:class:`Limits`) are what a
2-core workstation finishes in hours; ``--allow-large`` (``Limits.lifted()``) lifts them
for a user who means it. The *hard* limits are fixed by the representation (``int32``
step counters, one compiled heading scan) and always hold.

The dtype checks refuse values that float32 (or float64) would silently compute wrong:
parameters that overflow the potential, coordinates so large that a step of ``lam`` is
lost in rounding, a start and goal closer than the dtype resolves.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Mapping

import numpy as np

from apfjax.errors import InputError, short

MAX_STEPS = 1_000_000  # hard: the scan length of a sweep or a plan
MAX_HEADINGS = 100_000  # hard: K (the heading scan is unrolled at compile time)
MAX_SCENARIOS_GENERATED = 1_000_000  # hard: a generator's count
MAX_OBSTACLES_GENERATED = 4096  # hard: obstacles a generator puts in one scene
MAX_FILE_BYTES = 256 * 2**20  # hard: a scenario or sweep file

# |value| bounds of every non-zero numeric parameter in each dtype: beyond them a term
# of the potential overflows or underflows (w2 = 1e300 is inf in float32).
PARAM_MAGNITUDE = {"float32": (1e-15, 1e15), "float64": (1e-100, 1e100)}
# A step must be resolved to this fraction of lam at the scene's coordinates.
STEP_RESOLUTION = 1e-3
# Numeric parameters that may be +inf, meaning no limit (apfjax.params.MAY_BE_INFINITE): any dtype holds it.
UNLIMITED = ("time_limit",)
BYTES_PER_RECORDED_STEP = 16  # position (2 values), w2cur and heading of one step, 4 bytes each


@dataclasses.dataclass(frozen=True)
class Limits:
    """Soft limits (None: no limit). The defaults keep a sweep to hours on 2 cores and
    its memory to a few GB; ``Limits.lifted()`` removes them all."""

    grid_points: int | None = 100_000
    scenarios: int | None = 1_000_000
    runs: int | None = 50_000_000  # grid points x scenarios
    scenario_steps: int | None = 50_000_000_000  # runs x max_steps (about 7 h at 2 M steps/s)
    obstacles: int | None = 4096  # obstacle slots per scenario
    obstacle_slots: int | None = 50_000_000  # scenarios x slots (host memory)
    headings: int | None = 1440  # K (compile time grows with K: 31 s at 1440)
    chunks: int | None = 4096  # chunks of a sweep (each is a manifest record)
    trajectory_mb: float | None = 2048.0  # trajectories kept in memory (plan, recording)
    working_mb: float | None = 4096.0  # working memory of a call that runs everything at once (rollout; a sweep chunks)

    @classmethod
    def lifted(cls) -> "Limits":
        return cls(**{f.name: None for f in dataclasses.fields(cls)})


DEFAULT = Limits()
LIFT = "limits=Limits.lifted() lifts this limit"


def is_number(value) -> bool:
    """A real number, not a bool (numpy's numbers included, numpy's bools not)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def finite_float(value) -> float | None:
    """``value`` as a float if it is a real number (not a bool) with a finite float
    value, else None (a 400-digit integer is not finite as a float)."""
    if not is_number(value):
        return None
    try:
        out = float(value)
    except (OverflowError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _over(value, limit) -> bool:
    return limit is not None and value > limit


def check_headings(K_values, limits: Limits, source: str, field: str = "K") -> None:
    worst = max(int(k) for k in K_values)
    if _over(worst, limits.headings):
        raise InputError(f"K = {worst:,} headings is above the limit {limits.headings:,} (compile time and memory grow "
                         f"with K; {LIFT})", source=source, field=field)


def check_grid(grid_points: int, limits: Limits, source: str, field: str = "grid") -> None:
    if _over(grid_points, limits.grid_points):
        raise InputError(f"the grid has {grid_points:,} points, above the limit {limits.grid_points:,} ({LIFT})",
                         source=source, field=field)


def check_scenario_count(count: int, limits: Limits, source: str, field: str = "scenarios") -> None:
    if _over(count, limits.scenarios):
        raise InputError(f"{count:,} scenarios is above the limit {limits.scenarios:,} ({LIFT})", source=source, field=field)


def check_scenarios(n_scenarios: int, capacity: int, limits: Limits, source: str) -> None:
    check_scenario_count(n_scenarios, limits, source)
    if _over(capacity, limits.obstacles):
        raise InputError(f"a scenario has {capacity:,} obstacles, above the limit {limits.obstacles:,} ({LIFT})",
                         source=source, field="obstacles")
    if _over(n_scenarios * capacity, limits.obstacle_slots):
        raise InputError(f"{n_scenarios:,} scenarios x {capacity:,} obstacle slots is above the limit "
                         f"{limits.obstacle_slots:,} ({LIFT})", source=source, field="obstacles")


def check_work(runs: int, max_steps: int, limits: Limits, source: str, what: str = "the sweep") -> None:
    """Runs and scenario-steps (``runs x max_steps``, the most the scan can take)."""
    if _over(runs, limits.runs):
        raise InputError(f"{what} has {runs:,} runs, above the limit {limits.runs:,} ({LIFT})", source=source, field="runs")
    if _over(runs * max_steps, limits.scenario_steps):
        raise InputError(f"{what} may take {runs:,} runs x {max_steps:,} steps = {runs * max_steps:.3g} scenario-steps, "
                         f"above the limit {limits.scenario_steps:.3g} (about {limits.scenario_steps / 2e6 / 3600:.0f} h "
                         f"here; {LIFT})", source=source, field="max_steps")


def check_trajectories(runs: int, max_steps: int, limits: Limits, source: str, field: str, fix: str,
                       bytes_per_step: int = BYTES_PER_RECORDED_STEP) -> None:
    """Memory of ``runs`` trajectories of ``max_steps`` steps held at once."""
    mb = runs * (max_steps + 1) * bytes_per_step / 2**20
    if _over(mb, limits.trajectory_mb):
        raise InputError(f"keeping {runs:,} trajectories of {max_steps:,} steps needs {mb:,.0f} MB, above the limit "
                         f"{limits.trajectory_mb:,.0f} MB; {fix} ({LIFT})", source=source, field=field)


def rollout_bytes_per_run(K: int, capacity: int, dtype: str) -> int:
    """Working memory of one run of :func:`apfjax.rollout`, which runs every run at once
    (a sweep works in chunks of ``memory_mb``, :mod:`apfjax.sweep.chunks`).

    Measured peak resident memory per run, float32, 100 steps, metrics only (2 cores):
    948 B at K = 120 and 2 obstacle slots, 1,911 at K = 360, 3,149 at 40 slots (culled),
    13,532 at 200 slots; float64 1,416 and 14,008. This is about 4 B per heading and 60 B
    per slot: the estimate doubles the first and takes 72 B per slot, plus 1 KB (the
    carry, the scan's buffers), and scales with the dtype's width.
    """
    return (2 * K + 18 * capacity + 256) * np.dtype(dtype).itemsize


def check_working_memory(runs: int, bytes_per_run: int, limits: Limits, source: str, field: str, what: str,
                         fix: str) -> None:
    """Memory of ``runs`` runs of ``bytes_per_run`` each, computed at once."""
    mb = runs * bytes_per_run / 2**20
    if _over(mb, limits.working_mb):
        raise InputError(f"{what} needs about {mb:,.0f} MB of working memory, above the limit {limits.working_mb:,.0f} MB; "
                         f"{fix} ({LIFT})", source=source, field=field)


def check_max_steps(max_steps: int, source: str, field: str = "max_steps", why: str = "") -> None:
    if not 1 <= max_steps <= MAX_STEPS:
        raise InputError(f"{max_steps:,} steps{why} is outside [1, {MAX_STEPS:,}]", source=source, field=field)


def check_parameters(values: Mapping[str, np.ndarray], dtype: str, source: str) -> None:
    """Every numeric parameter value must be computed faithfully in ``dtype``.

    values: parameter name -> array of every value it takes (a grid axis or a scalar).
    """
    lo, hi = PARAM_MAGNITUDE[dtype]
    for name, arr in values.items():
        a = np.abs(np.asarray(arr, dtype=np.float64)).ravel()
        if name in UNLIMITED:
            a = a[np.isfinite(a)]  # inf: no limit, in any dtype
        bad = a[(a > hi) | ((a > 0) & (a < lo))]
        if bad.size:
            raise InputError(f"{float(bad[0]):g} is beyond what {dtype} computes faithfully here (non-zero values "
                             f"need {lo:g} <= |value| <= {hi:g})" + ("; use dtype='float64' for a wider range" if dtype == "float32" else ""),
                             source=source, field=name)


def check_scene_numerics(scenarios, lam_min: float, dtype: str, source: str) -> None:
    """Coordinates resolved finely enough for steps of ``lam_min`` in ``dtype``, and start
    and goal further apart than rounding at their coordinates.

    scenarios: :class:`~apfjax.scenarios.Scenarios` (float64, host).
    """
    eps = float(np.finfo(dtype).eps)
    big = np.abs(np.concatenate([scenarios.start, scenarios.goal], axis=1)).max(axis=1)
    obstacle = np.where(scenarios.obstacle_mask[..., None], np.abs(scenarios.obstacle_xy), 0.0)
    if obstacle.size:
        big = np.maximum(big, obstacle.reshape(len(scenarios), -1).max(axis=1))
    ulp = eps * np.maximum(big, 1.0)
    coarse = np.flatnonzero(ulp > STEP_RESOLUTION * lam_min)
    if coarse.size:
        i = int(coarse[0])
        need = STEP_RESOLUTION * lam_min / eps
        raise InputError(f"coordinates up to {big[i]:.3g} are resolved to {ulp[i]:.2g} in {dtype}, too coarse for steps of "
                         f"lam = {lam_min:g} (keep coordinates within {need:.3g} of the origin"
                         + (", or use dtype='float64')" if dtype == "float32" else ")"),
                         source=source, field=f"scenario {_name(scenarios, i)} (#{i})")
    dist = np.hypot(*(scenarios.goal - scenarios.start).T)
    close = np.flatnonzero(dist < 1e3 * ulp)
    if close.size:
        i = int(close[0])
        raise InputError(f"start and goal are {dist[i]:.3g} apart, closer than {dtype} resolves at these coordinates "
                         f"(needs >= {1e3 * ulp[i]:.2g})", source=source, field=f"scenario {_name(scenarios, i)} (#{i})")


def _name(scenarios, i: int) -> str:
    return short(scenarios.names[i], 40)


def check_numerics(scenarios, params_values: Mapping[str, np.ndarray], dtype: str, source: str) -> None:
    """:func:`check_parameters` and :func:`check_scene_numerics` for one sweep or plan."""
    check_parameters(params_values, dtype, source)
    lam = np.asarray(params_values["lam"], dtype=np.float64)
    check_scene_numerics(scenarios, float(lam.min()), dtype, source)


def time_steps(time_limit, lam, speed) -> np.ndarray:
    """float64 ``max(floor(time_limit / dt), 1)`` with ``dt = lam / speed``: the steps a
    time limit allows (``inf`` for ``time_limit = inf``), arrays broadcast. The host's form
    of the time term of :func:`apfjax.planner.step_budget` (the same two correctly rounded
    divisions, so the same value in float64)."""
    time_limit, lam, speed = (np.asarray(v, np.float64) for v in (time_limit, lam, speed))
    with np.errstate(over="ignore", divide="ignore"):
        return np.maximum(np.floor(time_limit / (lam / speed)), 1.0)


def step_budgets(dist, params, max_steps=None) -> np.ndarray:
    """float64 step budgets ``min(max_steps, ceil(budget_ratio * dist / lam),
    max(floor(time_limit / dt), 1))``, ``dt = lam / speed``, as
    :func:`apfjax.planner.step_budget` computes them in float64: ``dist`` and ``params``'
    scalars or arrays broadcast (``(G, 1)`` parameters and ``(S,)`` distances give
    ``(G, S)``); without ``max_steps`` unbounded (possibly ``inf`` where it overflows)."""
    field = lambda name: np.asarray(getattr(params, name), np.float64)  # noqa: E731
    lam = field("lam")
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        budget = np.minimum(np.ceil(field("budget_ratio") * np.asarray(dist, np.float64) / lam),
                            time_steps(field("time_limit"), lam, field("speed")))
    return budget if max_steps is None else np.minimum(budget, max_steps)


def largest_budget(scenarios, params) -> int:
    """The largest step budget over scenarios and grid points (float64, host; see
    :func:`step_budgets`); at most 2**62 (a budget that overflows is larger than any scan
    length allowed)."""
    # ceil(ratio * dist / lam) never decreases with dist (ratio, lam > 0 and rounding is
    # monotone) and the time term does not depend on it, so the farthest pair decides:
    # O(G + S), not a (G, S) table (10^5 x 10^4 is 8 GB).
    dist = float(np.max(np.hypot(*(scenarios.goal - scenarios.start).T)))
    worst = float(np.max(step_budgets(dist, params)))
    return int(worst) if worst < 2**62 else 2**62
