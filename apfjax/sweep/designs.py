"""Sampling designs of a sweep file's ``[design]`` table: the points a sweep runs in place
of a full grid of its numeric parameters.

```toml
[design]
kind = "sobol"        # grid (the default: [grid] axes only), sobol, morris, lhs or halton
n = 256               # base samples (sobol: a power of two)
seed = 1
sigma = {low = 0.3, high = 3.0, scale = "log"}
w2 = {low = 30, high = 3000, scale = "log"}
lam = {low = 0.1, high = 0.3}          # scale = "linear" by default
```

Every design parameter is continuous, sampled in the unit cube and mapped to its range
(linearly, or linearly in its logarithm for ``scale = "log"``). A variant samples only
the parameters it reads, so each variant has its own points (:meth:`Design.points`):

* ``sobol``: Saltelli's scheme for first-order and total Sobol' indices (SALib,
  ``calc_second_order=False``): ``n (D + 2)`` points for ``D`` parameters.
* ``morris``: ``n`` Morris trajectories of ``D + 1`` points on a ``levels``-level grid
  (SALib): ``n (D + 1)`` points, for elementary effects.
* ``lhs``, ``halton``: ``n`` space-filling points (``scipy.stats.qmc``: a Latin hypercube,
  a scrambled Halton sequence), for maps.

Pure functions of the design: the same file gives the same points, in the same order.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math

import numpy as np

KINDS = ("grid", "sobol", "morris", "lhs", "halton")
ANALYSED = ("sobol", "morris")  # the kinds ``apfjax sensitivity`` analyses
MAX_POINTS = 1_000_000  # design points of one variant
MORRIS_LEVELS = 4


@dataclasses.dataclass(frozen=True)
class Range:
    """One design parameter: sampled over [low, high], linearly or in its logarithm."""

    name: str
    low: float
    high: float
    scale: str = "linear"

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """(P,) values in [0, 1] -> (P,) parameter values in [low, high]."""
        if self.scale == "log":
            lo, hi = math.log(self.low), math.log(self.high)
            return np.clip(np.exp(lo + u * (hi - lo)), self.low, self.high)
        return self.low + u * (self.high - self.low)

    def to_unit(self, values: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`from_unit`."""
        values = np.asarray(values, np.float64)
        if self.scale == "log":
            lo, hi = math.log(self.low), math.log(self.high)
            return (np.log(values) - lo) / (hi - lo)
        return (values - self.low) / (self.high - self.low)

    def as_toml(self) -> dict:
        return {"low": self.low, "high": self.high, "scale": self.scale}


@dataclasses.dataclass(frozen=True)
class Design:
    """A validated ``[design]`` table (``kind`` other than "grid")."""

    kind: str
    n: int
    seed: int
    ranges: tuple[Range, ...]
    levels: int = MORRIS_LEVELS  # morris only

    def reading(self, reads) -> tuple[Range, ...]:
        """The ranges of the parameters that ``reads(name)`` says a variant reads."""
        return tuple(r for r in self.ranges if reads(r.name))

    def count(self, d: int) -> int:
        """How many points the design has over ``d`` parameters."""
        return {"sobol": self.n * (d + 2), "morris": self.n * (d + 1)}.get(self.kind, self.n)

    def unit_points(self, d: int) -> np.ndarray:
        """(P, d) points in the unit cube, in sampling order."""
        return _unit_points(self.kind, self.n, self.seed, self.levels, d).copy()

    def points(self, ranges: tuple[Range, ...]) -> np.ndarray:
        """(P, len(ranges)) parameter values of the design over ``ranges`` (from :meth:`reading`)."""
        unit = self.unit_points(len(ranges))
        return np.stack([r.from_unit(unit[:, j]) for j, r in enumerate(ranges)], axis=1) if ranges else unit

    def fingerprint(self, ranges: tuple[Range, ...]) -> str:
        """sha256 of the points' float64 bytes (so that a resumed sweep finds a library
        that samples otherwise, instead of mixing two samples)."""
        return hashlib.sha256(np.ascontiguousarray(self.points(ranges), np.float64).tobytes()).hexdigest()

    def as_toml(self) -> dict:
        out = {"kind": self.kind, "n": self.n, "seed": self.seed}
        if self.kind == "morris":
            out["levels"] = self.levels
        return {**out, **{r.name: r.as_toml() for r in self.ranges}}


def problem(names: list[str]) -> dict:
    """SALib's problem over the unit cube (the design's sampling space) for ``names``."""
    return {"num_vars": len(names), "names": list(names), "bounds": [[0.0, 1.0]] * len(names)}


@functools.lru_cache(maxsize=16)
def _unit_points(kind: str, n: int, seed: int, levels: int, d: int) -> np.ndarray:
    if d == 0:
        return np.zeros((1, 0))
    if kind == "sobol":
        from SALib.sample import sobol

        return np.asarray(sobol.sample(problem([f"x{j}" for j in range(d)]), n, calc_second_order=False, scramble=True,
                                       seed=seed), np.float64)
    if kind == "morris":
        from SALib.sample import morris

        return np.asarray(morris.sample(problem([f"x{j}" for j in range(d)]), n, num_levels=levels, seed=seed), np.float64)
    from scipy.stats import qmc

    if kind == "lhs":
        return qmc.LatinHypercube(d=d, rng=np.random.default_rng(seed)).random(n)
    if kind == "halton":
        return qmc.Halton(d=d, scramble=True, rng=np.random.default_rng(seed)).random(n)
    raise ValueError(kind)


def parse_design(raw, numeric: tuple[str, ...], fail) -> Design | None:
    """The ``[design]`` table, or None for ``kind = "grid"`` (or no table). ``numeric``: the
    numeric parameter names; ``fail(key, why)``: the InputError for a field."""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise fail("design", "must be a table")
    kind = raw.get("kind", "grid")
    if kind not in KINDS:
        raise fail("design.kind", f"must be one of {', '.join(KINDS)}, got {_short(kind)}")
    rest = {k: v for k, v in raw.items() if k not in ("kind", "n", "seed", "levels")}
    if kind == "grid":
        extra = sorted(set(raw) - {"kind"})
        if extra:
            raise fail(f"design.{extra[0]}", "a grid design takes no other key (its axes are in [grid])")
        return None
    if "n" not in raw:
        raise fail("design.n", "missing key (the number of base samples)")
    n = raw["n"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise fail("design.n", f"must be an integer >= 1, got {_short(n)}")
    if kind == "sobol" and n & (n - 1):
        raise fail("design.n", f"a Sobol' design needs a power of two (its balance properties), got {n}: "
                               f"use {1 << (n - 1).bit_length()} or {1 << (n.bit_length() - 1)}")
    if n < 2:  # one Saltelli block or one Morris trajectory leaves the indices' variance undefined
        raise fail("design.n", f"a {kind} design needs n >= 2, got {n}")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise fail("design.seed", f"must be an integer >= 0, got {_short(seed)}")
    levels = raw.get("levels", MORRIS_LEVELS)
    if "levels" in raw and kind != "morris":
        raise fail("design.levels", f"only a Morris design takes levels (this one is {kind})")
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2 or levels % 2:
        raise fail("design.levels", f"must be an even integer >= 2, got {_short(levels)}")
    ranges = []
    for name, value in rest.items():
        key = f"design.{name}"
        if name not in numeric:
            raise fail(key, f"unknown key (a design takes kind, n, seed, levels and ranges of the numeric parameters "
                            f"{', '.join(numeric)})")
        ranges.append(_parse_range(name, value, key, fail))
    if not ranges:
        raise fail("design", "samples no parameter: add a range, e.g. sigma = {low = 0.3, high = 3.0, scale = \"log\"}")
    design = Design(kind, n, seed, tuple(ranges), levels)
    if design.count(len(ranges)) > MAX_POINTS:
        raise fail("design.n", f"gives {design.count(len(ranges)):,} points, more than {MAX_POINTS:,}")
    return design


def _parse_range(name, value, key, fail) -> Range:
    if not isinstance(value, dict):
        raise fail(key, "must be a range {low = ..., high = ..., scale = \"linear\" | \"log\"}")
    extra = sorted(set(value) - {"low", "high", "scale"})
    if extra:
        raise fail(f"{key}.{extra[0]}", "unknown key (a design range takes low, high and scale)")
    bounds = []
    for k in ("low", "high"):
        if k not in value:
            raise fail(f"{key}.{k}", "missing key")
        v = value[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise fail(f"{key}.{k}", f"must be a finite number, got {_short(v)}")
        bounds.append(float(v))
    low, high = bounds
    if not low < high:
        raise fail(key, f"range is empty or reversed (low {low:g}, high {high:g})")
    scale = value.get("scale", "linear")
    if scale not in ("linear", "log"):
        raise fail(f"{key}.scale", f"must be 'linear' or 'log', got {_short(scale)}")
    if scale == "log" and low <= 0:
        raise fail(f"{key}.low", f"a log range needs low > 0 (its logarithm is sampled), got {low:g}")
    return Range(name, low, high, scale)


def _short(value) -> str:
    from apfjax.errors import short

    return short(value)
