"""The per-run metrics of docs/method.md: the one definition of their names, order and kinds.

:class:`Metrics` is the only place a metric is named and typed. Everything else derives
from it: ``METRIC_NAMES`` is its fields; ``METRIC_KINDS`` is read from its annotations;
the work-queue kernel takes its output buffers from ``jax.eval_shape`` of the metrics the
step computes; ``RolloutResult`` gets one field per metric; the Parquet column types
(``apfjax.sweep.chunks.METRIC_TYPES``) map each kind to a column type. A new metric is a
new field here (with its kind) and its value in :func:`apfjax.planner.run_metrics`.
A metric that follows from those and the parameters (``time``) is not computed in the
kernels: :data:`DERIVED_METRICS`, computed on the host in float64.

Kinds: ``Code`` an int32 index into ``STATUS_NAMES`` (a string column in the tables),
``Count`` int32, ``Real`` the working dtype (float32 or float64; float64 in the tables).
"""

from __future__ import annotations

import typing
from typing import Annotated, Any, NamedTuple

STATUS_NAMES = ("reached", "collided", "timeout")
REACHED, COLLIDED, TIMEOUT = 0, 1, 2

# The leaves are jax.Array (or NumPy arrays); annotated with Any so that this module, which
# the command line reads for the names, imports no JAX.
Code = Annotated[Any, "code"]  # int32 index into STATUS_NAMES
Count = Annotated[Any, "count"]  # int32
Real = Annotated[Any, "real"]  # the working dtype


class Metrics(NamedTuple):
    """The per-run metrics of docs/method.md; every leaf has the shape ``(...)`` of the batch."""

    status: Code  # (...) how the run ended: REACHED, COLLIDED or TIMEOUT
    steps: Count  # (...) steps taken
    path_length: Real  # (...) sum of the step lengths
    path_ratio: Real  # (...) path_length / |goal - start|
    min_clearance: Real  # (...) min over visited positions of |p - o_i| - r_i - R; +inf without obstacles
    stall_events: Count  # (...) steps that undid the previous one
    final_distance: Real  # (...) |p - goal| at the end
    turning: Real  # (...) radians, sum of the heading changes
    max_cut: Real  # (...) max over steps and obstacles of (R + r_i - dist(o_i, step segment))+; 0 for a clean path
    cut_steps: Count  # (...) steps whose segment comes closer than R + r_i to an obstacle centre


METRIC_NAMES: tuple[str, ...] = Metrics._fields

# Per-run metrics the host derives from the kernel's, in float64, wherever metrics become
# results (:class:`apfjax.RolloutResult`, ``results.parquet``, ``apfjax plan``): they cost
# the kernels nothing and are the same whatever the working dtype. Each is a ``real``.
#   time: seconds, ``steps * dt`` with ``dt = lam / speed`` (:func:`run_time`).
DERIVED_METRICS: tuple[str, ...] = ("time",)


def run_time(steps, lam, speed):
    """float64 ``steps * (lam / speed)``: the seconds runs of ``steps`` steps of length
    ``lam`` take at ``speed`` (arrays broadcast), each step ``dt = lam / speed``."""
    import numpy as np

    return np.asarray(steps, np.float64) * (np.asarray(lam, np.float64) / np.asarray(speed, np.float64))


KINDS = ("code", "count", "real")


def _kinds() -> dict[str, str]:
    hints = typing.get_type_hints(Metrics, include_extras=True)
    kinds = {name: getattr(hints[name], "__metadata__", (None,))[0] for name in METRIC_NAMES}
    for name, kind in kinds.items():
        if kind not in KINDS:
            raise TypeError(f"Metrics.{name} must be annotated Code, Count or Real, not {hints[name]!r}")
    return kinds


METRIC_KINDS: dict[str, str] = _kinds()  # name -> "code" | "count" | "real", in field order


def metric_dtypes(real) -> Metrics:
    """The dtype of each metric when the planner computes in ``real`` (float32 or float64)."""
    import jax.numpy as jnp

    by_kind = {"code": jnp.dtype(jnp.int32), "count": jnp.dtype(jnp.int32), "real": jnp.dtype(real)}
    return Metrics(*(by_kind[METRIC_KINDS[name]] for name in METRIC_NAMES))


def check_dtypes(values: Metrics, real) -> Metrics:
    """``values`` (arrays or ``jax.ShapeDtypeStruct``) unchanged when every metric has the
    dtype of its kind (:func:`metric_dtypes`); a ``TypeError`` naming the metric if not."""
    import jax.numpy as jnp

    for name, want, got in zip(METRIC_NAMES, metric_dtypes(real), values):
        if jnp.dtype(got.dtype) != want:
            raise TypeError(f"metric {name!r} ({METRIC_KINDS[name]}) is computed as {jnp.dtype(got.dtype)}, expected {want}")
    return values
