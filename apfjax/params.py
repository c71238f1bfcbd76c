"""Planner parameters (docs/method.md): a pytree whose numbers are leaves and whose
program-changing choices (``K``, ``restore``, ``variant``, ``collision_check``) are static.

Every numeric field may be a scalar or a 1-D array over a leading grid axis; all
grid-shaped fields must share that length ``G``. A new numeric value never
recompiles; a new ``K``, ``restore``, ``variant`` or ``collision_check`` compiles once.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

import numpy as np

from apfjax.errors import InputError, short
from apfjax.limits import MAX_HEADINGS, UNLIMITED, is_number

NUMERIC_FIELDS = (
    "w_a",
    "w2",
    "sigma",
    "lam",
    "kappa",
    "stall_ratio",
    "goal_ratio",
    "w2_floor_ratio",
    "budget_ratio",
    "speed",
    "time_limit",
    "eta",
    "rho0",
)
STATIC_FIELDS = ("K", "restore", "variant", "collision_check")
VARIANTS = ("adaptive", "traditional")
# "positions": a step collides when its end position overlaps an obstacle (the paper's rule);
# "swept": when the segment from its start to its end comes closer than R + r_i.
COLLISION_CHECKS = ("positions", "swept")
# Parameters a variant never reads (the method's definition, docs/method.md): a sweep does
# not sweep them for that variant, its tables leave them empty and its heatmap titles leave
# them out. stall_ratio is read by both: the traditional variant only counts stalls with it,
# but that count (stall_events) is one of its results.
UNUSED_BY_VARIANT = {
    "traditional": ("w2", "sigma", "kappa", "restore", "w2_floor_ratio"),
    "adaptive": ("eta", "rho0"),
}


def reads(variant: str, name: str) -> bool:
    """Whether ``variant`` reads parameter ``name``."""
    return name not in UNUSED_BY_VARIANT[variant]
RESTORES = ("reset", "gradual")
# Numeric fields that may be +inf, meaning no limit (every other must be finite); NaN never.
MAY_BE_INFINITE = UNLIMITED

# (lower, lower_inclusive, upper, upper_inclusive) for each numeric field.
_RANGES: dict[str, tuple[float, bool, float, bool]] = {
    "w_a": (0.0, True, math.inf, False),
    "w2": (0.0, True, math.inf, False),
    "sigma": (0.0, False, math.inf, False),
    "lam": (0.0, False, math.inf, False),
    "kappa": (0.0, False, 1.0, True),
    "stall_ratio": (0.0, True, math.inf, False),
    "goal_ratio": (0.0, True, math.inf, False),
    "w2_floor_ratio": (0.0, True, 1.0, True),
    "budget_ratio": (0.0, False, math.inf, False),
    "speed": (0.0, False, math.inf, False),
    "time_limit": (0.0, False, math.inf, True),  # inf (the default): no time limit
    "eta": (0.0, True, math.inf, False),
    "rho0": (0.0, False, math.inf, False),
}


def _range_text(name: str) -> str:
    lo, lo_in, hi, hi_in = _RANGES[name]
    left = "[" if lo_in else "("
    right = "]" if hi_in else ")"
    return f"{left}{lo:g}, {hi:g}{right}"


def check_heading_count(K, source: str = "Params", field: str = "K") -> None:
    """``K`` must be an integer (not a bool) in ``[3, MAX_HEADINGS]``; raises :class:`InputError`."""
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or not 3 <= K <= MAX_HEADINGS:
        raise InputError(f"must be an integer in [3, {MAX_HEADINGS:,}], got {short(K)}", source=source, field=field)


def _reals(value) -> np.ndarray | None:
    """``value`` as a float64 array if it is a real number or an array (or list) of real
    numbers, else None. A bool, a string or a complex number is not a number here, as in a
    sweep file, although NumPy would convert it (True to 1.0, "1.5" to 1.5, 1+1j to 1.0)."""
    if is_number(value):
        return np.asarray(value, dtype=np.float64)
    dtype = getattr(value, "dtype", None)
    if isinstance(dtype, np.dtype) and dtype.kind in "iuf":  # NumPy and JAX arrays: the dtype decides
        return np.asarray(value, dtype=np.float64)
    if not (isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and dtype.kind == "O")):
        return None
    items = np.asarray(value, dtype=object)
    if not all(is_number(v) for v in items.ravel()):
        return None
    return np.asarray(items, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class Params:
    """Parameters of the adaptive / traditional APF planner.

    Numeric fields: a scalar, or shape ``(G,)`` for ``G`` grid points rolled out at once.

    w_a: attractive weight.            w2: obstacle scale (adaptive variant).
    sigma: Gaussian width.             lam: step length.
    kappa: w2 adaptation factor (1 switches adaptation off).
    stall_ratio: a step is a stall when it moves less than ``stall_ratio * lam`` from
        the position one step earlier.
    goal_ratio: reached when within ``goal_ratio * lam`` of the goal.
    w2_floor_ratio: w2cur never drops below ``w2_floor_ratio * w2``.
    budget_ratio: step budget ``ceil(budget_ratio * |goal - start| / lam)``.
    speed: units per second; a step takes ``dt = lam / speed`` seconds.
    time_limit: seconds (default inf: none); the step budget is at most
        ``floor(time_limit / dt)``, and at least 1.
    eta, rho0: Khatib potential gain and influence distance (traditional variant).
    K: number of headings (static).  restore: "reset" | "gradual" (static).
    variant: "adaptive" | "traditional" (static).
    collision_check: "positions" (a step collides when its end position overlaps an
        obstacle) | "swept" (when the segment it moves along comes closer than R + r_i)
        (static; read by both variants).
    """

    w_a: Any = 1.0
    w2: Any = 300.0
    sigma: Any = 0.75
    lam: Any = 0.2
    kappa: Any = 0.5
    stall_ratio: Any = 1.5
    goal_ratio: Any = 1.0
    w2_floor_ratio: Any = 1e-3
    budget_ratio: Any = 10.0
    speed: Any = 1.0
    time_limit: Any = math.inf
    eta: Any = 10.0
    rho0: Any = 2.0
    K: int = dataclasses.field(default=120, metadata=dict(static=True))
    restore: str = dataclasses.field(default="reset", metadata=dict(static=True))
    variant: str = dataclasses.field(default="adaptive", metadata=dict(static=True))
    collision_check: str = dataclasses.field(default="positions", metadata=dict(static=True))

    def replace(self, **changes: Any) -> "Params":
        return dataclasses.replace(self, **changes)

    @property
    def grid_size(self) -> int | None:
        """``G`` if any numeric field has a grid axis, else ``None``."""
        sizes = {np.shape(getattr(self, f))[0] for f in NUMERIC_FIELDS if np.ndim(getattr(self, f)) == 1}
        if not sizes:
            return None
        if len(sizes) > 1:
            raise InputError(f"grid-shaped fields have different lengths {sorted(sizes)}", source="Params")
        return sizes.pop()

    def validate(self, source: str = "Params") -> "Params":
        """Check every value against its range (docs/method.md); raises :class:`InputError`."""
        check_heading_count(self.K, source)
        # A string is required, not just a value equal to one: an array(['reset']) compares
        # equal, yet as a static field it is unhashable and cannot key a compiled program.
        if not isinstance(self.restore, str) or self.restore not in RESTORES:
            raise InputError(f"must be one of {RESTORES}, got {short(self.restore)}", source=source, field="restore")
        if not isinstance(self.variant, str) or self.variant not in VARIANTS:
            raise InputError(f"must be one of {VARIANTS}, got {short(self.variant)}", source=source, field="variant")
        if not isinstance(self.collision_check, str) or self.collision_check not in COLLISION_CHECKS:
            raise InputError(f"must be one of {COLLISION_CHECKS}, got {short(self.collision_check)}", source=source,
                             field="collision_check")
        for name in NUMERIC_FIELDS:
            value = getattr(self, name)
            try:
                arr = _reals(value)
            except (TypeError, ValueError):  # a tracer, a ragged list: not numbers on the host
                arr = None
            except OverflowError:
                raise InputError(f"must be finite, got {short(value)}", source=source, field=name) from None
            if arr is None:
                raise InputError(f"must be a number, got {short(value)}", source=source, field=name)
            if arr.ndim > 1:
                raise InputError(f"must be a scalar or a 1-D grid axis, got shape {arr.shape}", source=source, field=name)
            if arr.ndim == 1 and arr.size == 0:
                raise InputError("grid axis is empty", source=source, field=name)
            if name in MAY_BE_INFINITE:
                if np.any(np.isnan(arr)):
                    raise InputError(f"must be a number, not NaN, got {short(value)}", source=source, field=name)
            elif not np.all(np.isfinite(arr)):
                raise InputError(f"must be finite, got {short(value)}", source=source, field=name)
            lo, lo_in, hi, hi_in = _RANGES[name]
            ok = (arr >= lo if lo_in else arr > lo) & (arr <= hi if hi_in else arr < hi)
            if not np.all(ok):
                bad = arr[~ok].ravel()[0] if arr.ndim else arr
                raise InputError(f"must be in {_range_text(name)}, got {float(bad):g}", source=source, field=name)
        _ = self.grid_size  # raises on mismatched grid lengths
        return self

    def as_arrays(self, dtype) -> "Params":
        """The same parameters with every numeric field an array of ``dtype``, all of
        shape ``(G,)`` when there is a grid axis, else ``()``."""
        import jax

        register_pytree()
        g = self.grid_size
        shape = () if g is None else (g,)
        def cast(value):
            if isinstance(value, jax.Array):  # already on a device (or traced): cast there
                return jax.numpy.broadcast_to(jax.numpy.asarray(value, dtype=dtype), shape)
            return jax.device_put(np.broadcast_to(np.asarray(value, dtype=dtype), shape))  # on the host: nothing to compile

        values = {name: cast(getattr(self, name)) for name in NUMERIC_FIELDS}
        return dataclasses.replace(self, **values)

    @classmethod
    def stack(cls, points) -> "Params":
        """Grid points (dicts of every parameter, as a sweep's ``grid_point`` gives them)
        as one Params whose numeric fields are ``(G,)`` float64 arrays. The points must
        share ``K``, ``restore``, ``variant`` and ``collision_check`` (one compiled program)."""
        points = list(points)
        statics = {f: points[0][f] for f in STATIC_FIELDS}
        if any(p[f] != statics[f] for p in points for f in STATIC_FIELDS):
            raise ValueError(f"grid points of one Params must share {', '.join(STATIC_FIELDS)}")
        numeric = {f: np.array([p[f] for p in points], dtype=np.float64) for f in NUMERIC_FIELDS}
        return cls(**numeric, **statics)

    def point(self, index: int) -> "Params":
        """The scalar parameters of grid point ``index``."""
        values = {
            name: (float(np.asarray(getattr(self, name))[index]) if np.ndim(getattr(self, name)) == 1 else getattr(self, name))
            for name in NUMERIC_FIELDS
        }
        return dataclasses.replace(self, **values)


_registered = False


def register_pytree() -> None:
    """Make :class:`Params` a JAX pytree (numeric fields the leaves, K / restore / variant /
    collision_check static), once. Called by every apfjax module that hands Params to JAX, and here at
    import when JAX is already loaded; this module does not import JAX itself, so that
    reading and checking parameters costs no JAX start-up."""
    global _registered
    if not _registered:
        import jax

        jax.tree_util.register_dataclass(Params, data_fields=list(NUMERIC_FIELDS), meta_fields=list(STATIC_FIELDS))
        _registered = True


if "jax" in sys.modules:
    register_pytree()
