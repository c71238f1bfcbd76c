"""The host-side rollout: validated NumPy in, NumPy out, over scenarios and a parameter grid.

:func:`rollout` is the library's entry point (``apfjax.rollout``): it checks the
parameters and what the dtype can compute (:mod:`apfjax.limits`), picks the scan length,
runs the compiled :func:`apfjax.planner.simulate_batch` in the requested dtype and
returns a :class:`RolloutResult` of NumPy arrays.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import numpy as np

from apfjax import culling, limits
from apfjax.limits import largest_budget  # noqa: F401  (its old home)
from apfjax.metrics import METRIC_NAMES, STATUS_NAMES
from apfjax.params import NUMERIC_FIELDS, Params
from apfjax.planner import simulate_batch_jit
from apfjax.scenarios import Scenarios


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
    and one (..., S) field per metric of :class:`apfjax.metrics.Metrics`, in its order:
    status: int codes into ``STATUS_NAMES`` (``status_names`` gives strings);
    steps, stall_events: ints; path_length, path_ratio, min_clearance, final_distance,
    turning: floats.
    """

    names: tuple[str, ...]
    params: Params
    max_steps: int
    positions: np.ndarray | None
    w2cur: np.ndarray | None
    heading: np.ndarray | None

    STATUS_NAMES = STATUS_NAMES

    @property
    def status_names(self) -> np.ndarray:
        """(..., S) status strings."""
        return np.asarray(STATUS_NAMES, dtype=object)[self.status]

    def metrics(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in METRIC_NAMES}


def rollout(
    scenarios: Scenarios,
    params: Params | None = None,
    *,
    max_steps: int | None = None,
    dtype: str = "float32",
    trajectories: bool = True,
    cull: str | int = "auto",
) -> RolloutResult:
    """Roll out every scenario at every parameter point.

    scenarios: ``S`` scenarios; params: scalars, or ``(G,)`` grid axes.
    max_steps: the static scan length (default: the largest step budget, so that the
    budget decides). dtype: "float32" or "float64" (float64 is enabled for this call
    only). trajectories: keep positions / w2cur / headings (set ``False`` for metrics
    only, which needs far less memory). cull: exact obstacle culling (docs/method.md,
    "Culling"): ``"auto"`` (above 32 obstacle slots), ``0`` (never) or a near-slot capacity;
    float64 results are the same bits either way (float32: the same but for a rare near-tie
    that the differently compiled arithmetic rounds the other way); only the speed differs.

    With several JAX devices (one per CPU core: :func:`apfjax.use_all_cores` before JAX
    starts) the scenarios are split over all of them, each device running the same
    vectorised program on its share: the decisions (status, steps, stalls) are those of
    one device in float64 (tested); a distance may differ in its last unit, and in float32
    a near-tie between two headings can in principle go the other way.
    """
    params = (params or Params()).validate()
    if isinstance(cull, numbers.Integral) and not isinstance(cull, bool):
        cull = int(cull)
    culling.plan(1 << 20, 1, cull)  # ValueError for anything but "auto", 0 / None / False or a positive capacity
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    limits.check_numerics(scenarios, {f: getattr(params, f) for f in NUMERIC_FIELDS}, dtype, source="rollout")
    if max_steps is None:
        max_steps = largest_budget(scenarios, params)
    max_steps = int(max_steps)
    limits.check_max_steps(max_steps, "rollout")
    grid = params.grid_size is not None
    devices = tuple(jax.devices())
    S = len(scenarios)
    split = len(devices) > 1 and S > 1  # every device takes a share of the scenarios
    with jax.enable_x64(dtype == "float64"):
        batch = scenarios.batch(dtype)
        if split:
            pad = -S % len(devices)  # the last scenario again, its copies' results dropped
            batch = jax.tree.map(lambda a: np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[-1:], pad, axis=0)]), batch)
        metrics, recs = simulate_batch_jit(
            batch, params.as_arrays(dtype),
            max_steps=max_steps, trajectories=trajectories, grid=grid, devices=devices if split else None, cull=cull,
        )
        keep = (lambda a: np.asarray(a)[:, :S]) if grid else (lambda a: np.asarray(a)[:S])
        metrics = jax.tree.map(keep, metrics)
        recs = jax.tree.map(keep, recs) if recs is not None else None
    return RolloutResult(
        names=scenarios.names,
        params=params,
        max_steps=max_steps,
        positions=recs.position if recs is not None else None,
        w2cur=recs.w2cur if recs is not None else None,
        heading=recs.heading if recs is not None else None,
        **metrics._asdict(),
    )
