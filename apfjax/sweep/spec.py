"""Sweep files (TOML; format in the README): parsing, validation, the resolved form.

```toml
name = "paper"
max_steps = 1200
dtype = "float32"                      # or "float64"
[[scenarios]]
generator = "paper"                    # or: file = "cases.json" (relative to this file)
[[scenarios]]
generator = "random"
count = 500
seed = 1
obstacles = [5, 15]
[params]                               # fixed values
kappa = 0.5
[grid]                                 # swept axes, crossed as a full product
sigma = [0.5, 1.0, 2.0]
w2 = {start = 50, stop = 800, num = 5, scale = "log"}
restore = ["reset", "gradual"]
[heatmap]                              # optional: the two axes of the heatmaps
x = "sigma"
y = "w2"
```

Unknown keys, wrong types, empty or reversed ranges and out-of-range values raise
:class:`~apfjax.errors.InputError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import re
import tomllib
from pathlib import Path

import numpy as np

from apfjax.errors import InputError, short
from apfjax.generators import GENERATORS, check_args, generate
from apfjax.limits import MAX_STEPS, finite_float, is_number
from apfjax.params import NUMERIC_FIELDS, RESTORES, STATIC_FIELDS, VARIANTS, Params
from apfjax.scenarios import Scenarios, load_scenarios, read_text_file

TOP_KEYS = ("name", "description", "max_steps", "dtype", "scenarios", "params", "grid", "heatmap")
ALL_PARAMS = NUMERIC_FIELDS + STATIC_FIELDS
MAX_STEPS_LIMIT = MAX_STEPS
MAX_AXIS_VALUES = 100_000  # values of one range axis (the grid's size is a sweep limit)
NAME_PATTERN = re.compile(r"[^\W_][\w.-]{0,99}")  # letters and digits (any script), _ - .


@dataclasses.dataclass(frozen=True)
class Source:
    """One ``[[scenarios]]`` entry: a scenario file, or a generator with its arguments."""

    file: str | None = None  # absolute path of a scenario file
    generator: str | None = None
    args: dict = dataclasses.field(default_factory=dict)  # every argument, defaults filled

    def load(self, where: str) -> Scenarios:
        if self.file is not None:
            return load_scenarios(self.file)
        return generate(self.generator, self.args, source=where)

    def as_toml(self) -> dict:
        return {"file": self.file} if self.file is not None else {"generator": self.generator, **self.args}


@dataclasses.dataclass(frozen=True)
class Axis:
    name: str
    values: tuple  # floats, or str / int for categorical axes

    @property
    def categorical(self) -> bool:
        return self.name in STATIC_FIELDS


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep. ``grid`` axes are ordered categorical first, then numeric, each
    group in file order; ``grid_index`` enumerates their product with the last axis
    fastest, so every categorical combination is one contiguous block of grid points."""

    path: str
    name: str
    description: str
    max_steps: int | None  # None until resolved: the largest step budget of the sweep (see with_max_steps)
    dtype: str
    sources: tuple[Source, ...]
    params: dict  # fixed parameter values (only those given)
    grid: tuple[Axis, ...]
    heatmap_x: str | None
    heatmap_y: str | None

    @property
    def grid_size(self) -> int:
        return math.prod(len(a.values) for a in self.grid)

    def grid_points(self) -> list[dict]:
        """Every grid point's full parameter dict (fixed values, defaults, swept values)."""
        base = {f: getattr(Params(), f) for f in ALL_PARAMS}
        base.update(self.params)
        names = [a.name for a in self.grid]
        return [{**base, **dict(zip(names, combo))} for combo in itertools.product(*(a.values for a in self.grid))]

    def grid_point(self, index: int) -> dict:
        """Grid point ``index``'s full parameter dict, without building the whole grid."""
        base = {f: getattr(Params(), f) for f in ALL_PARAMS}
        base.update(self.params)
        if self.grid:
            coords = np.unravel_index(int(index), [len(a.values) for a in self.grid])
            base.update({a.name: a.values[int(c)] for a, c in zip(self.grid, coords)})
        elif index != 0:
            raise IndexError(index)
        return base

    def values(self, name: str) -> tuple:
        """Every value parameter ``name`` takes in the sweep: its axis, or the one fixed
        (or default) value."""
        axis = next((a.values for a in self.grid if a.name == name), None)
        return axis if axis is not None else (self.params.get(name, getattr(Params(), name)),)

    def with_max_steps(self, scenarios: Scenarios) -> "SweepSpec":
        """The sweep with ``max_steps`` set: as given, or the largest step budget
        ``ceil(budget_ratio * |goal - start| / lam)`` over its scenarios and grid (float64),
        so that the budget, not the scan length, ends every run. InputError above the limit."""
        if self.max_steps is not None:
            return self
        from apfjax.limits import check_max_steps
        from apfjax.rollouts import largest_budget

        # The grid is a full product, so its largest budget is at the largest ratio and smallest lam.
        extreme = Params(lam=min(self.values("lam")), budget_ratio=max(self.values("budget_ratio")))
        steps = largest_budget(scenarios, extreme)
        check_max_steps(steps, self.path, "max_steps", " (the default, the largest step budget ceil(budget_ratio * "
                        "|goal - start| / lam) of the sweep)")
        return dataclasses.replace(self, max_steps=steps)

    def load_scenarios(self) -> Scenarios:
        """All scenarios of all sources, in order, deterministic for the file."""
        parts = [src.load(f"{self.path}: scenarios[{i}]") for i, src in enumerate(self.sources)]
        return Scenarios.concatenate(parts)

    def resolved(self) -> dict:
        """The sweep as a TOML-ready dict with every default filled in and every range
        expanded, so that running it again needs nothing else."""
        out = {"name": self.name}
        if self.description:
            out["description"] = self.description
        out.update({"max_steps": self.max_steps, "dtype": self.dtype, "scenarios": [s.as_toml() for s in self.sources]})
        out["params"] = {f: (v if not isinstance(v, float) else float(v)) for f, v in self.params.items()}
        out["grid"] = {a.name: list(a.values) for a in self.grid}
        if self.heatmap_x:
            out["heatmap"] = {"x": self.heatmap_x, **({"y": self.heatmap_y} if self.heatmap_y else {})}
        return out

    def fingerprint(self) -> str:
        """sha256 of the resolved sweep and the bytes of every scenario file it reads."""
        import json

        h = hashlib.sha256(json.dumps(self.resolved(), sort_keys=True).encode())
        for src in self.sources:
            if src.file is not None:
                h.update(Path(src.file).read_bytes())
        return h.hexdigest()


def _fail(path, key, why):
    return InputError(why, source=str(path), field=key)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file; raises :class:`InputError` naming the key."""
    path = Path(path)
    text = read_text_file(path, "sweep file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML ({exc})", source=str(path)) from None
    except RecursionError:
        raise InputError("not a sweep file: nested too deeply", source=str(path)) from None
    except ValueError as exc:  # integers of more than 4300 digits
        raise InputError(f"not valid TOML ({str(exc).split(';')[0]})", source=str(path)) from None
    return parse_sweep(data, path)


def parse_sweep(data: dict, path: str | Path) -> SweepSpec:
    path = Path(path)
    unknown = [k for k in data if k not in TOP_KEYS]
    if unknown:
        raise _fail(path, unknown[0], f"unknown key (a sweep file takes {', '.join(TOP_KEYS)})")

    name = data.get("name", path.stem)
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise _fail(path, "name", "must be 1 to 100 letters, digits, '_', '-' or '.', starting with a letter or digit "
                                  f"(it names the default output folder runs/NAME), got {short(name)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise _fail(path, "description", "must be a string")
    max_steps = data.get("max_steps")  # None: the largest step budget, fixed once the scenarios are built
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int)
                                  or not 1 <= max_steps <= MAX_STEPS_LIMIT):
        raise _fail(path, "max_steps", f"must be an integer in [1, {MAX_STEPS_LIMIT:,}], got {short(max_steps)}")
    dtype = data.get("dtype", "float32")
    if dtype not in ("float32", "float64"):
        raise _fail(path, "dtype", f"must be 'float32' or 'float64', got {short(dtype)}")

    sources = _parse_sources(data.get("scenarios"), path)
    params = _parse_params(data.get("params", {}), path)
    grid = _parse_grid(data.get("grid", {}), params, path)
    hx, hy = _parse_heatmap(data.get("heatmap"), grid, path)
    return SweepSpec(str(path), name, description, max_steps, dtype, tuple(sources), params, tuple(grid), hx, hy)


def _parse_sources(raw, path) -> list[Source]:
    if raw is None:
        raise _fail(path, "scenarios", "missing: add one or more [[scenarios]] tables")
    if not isinstance(raw, list) or not raw:
        raise _fail(path, "scenarios", "must be one or more [[scenarios]] tables")
    sources = []
    for i, entry in enumerate(raw):
        key = f"scenarios[{i}]"
        if not isinstance(entry, dict):
            raise _fail(path, key, "must be a table")
        if ("file" in entry) == ("generator" in entry):
            raise _fail(path, key, "needs exactly one of 'file' or 'generator'")
        if "file" in entry:
            extra = sorted(set(entry) - {"file"})
            if extra:
                raise _fail(path, f"{key}.{extra[0]}", "unknown key (a file source takes only 'file')")
            if not isinstance(entry["file"], str):
                raise _fail(path, f"{key}.file", "must be a string")
            try:
                file = (path.parent / entry["file"]).resolve()
                found = file.is_file()
            except (OSError, ValueError) as exc:  # a name too long, a NUL byte
                raise _fail(path, f"{key}.file", f"cannot be used as a file name ({getattr(exc, 'strerror', None) or exc})") from None
            if not found:
                raise _fail(path, f"{key}.file", f"no such scenario file: {short(entry['file'])}")
            sources.append(Source(file=str(file)))
            continue
        gen = entry["generator"]
        if gen not in GENERATORS:
            raise _fail(path, f"{key}.generator", f"unknown generator {short(gen)}; one of {', '.join(sorted(GENERATORS))}")
        args = {k: v for k, v in entry.items() if k != "generator"}
        try:
            full = check_args(gen, args)
        except InputError as exc:
            raise _fail(path, f"{key}.{exc.field}", exc.detail) from None
        sources.append(Source(generator=gen, args=full))
    return sources


def _check_param_value(name, value, path, key):
    if name == "K":
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(path, key, f"must be an integer, got {short(value)}")
    elif name == "restore":
        if value not in RESTORES:
            raise _fail(path, key, f"must be one of {', '.join(RESTORES)}, got {short(value)}")
    elif name == "variant":
        if value not in VARIANTS:
            raise _fail(path, key, f"must be one of {', '.join(VARIANTS)}, got {short(value)}")
    else:
        if not is_number(value):
            raise _fail(path, key, f"must be a number, got {short(value)}")
        number = finite_float(value)
        if number is None:
            raise _fail(path, key, f"must be finite, got {short(value)}")
        value = number
    return value


def _parse_params(raw, path) -> dict:
    if not isinstance(raw, dict):
        raise _fail(path, "params", "must be a table")
    out = {}
    for name, value in raw.items():
        key = f"params.{name}"
        if name not in ALL_PARAMS:
            raise _fail(path, key, f"unknown parameter (one of {', '.join(ALL_PARAMS)})")
        out[name] = _check_param_value(name, value, path, key)
    try:
        Params(**out).validate(source=str(path))
    except InputError as exc:
        raise _fail(path, f"params.{exc.field}", exc.detail) from None
    return out


def _parse_grid(raw, params, path) -> list[Axis]:
    if not isinstance(raw, dict):
        raise _fail(path, "grid", "must be a table")
    axes = []
    for name, value in raw.items():
        key = f"grid.{name}"
        if name not in ALL_PARAMS:
            raise _fail(path, key, f"unknown parameter (one of {', '.join(ALL_PARAMS)})")
        if name in params:
            raise _fail(path, key, "is both fixed in [params] and swept in [grid]")
        if isinstance(value, dict):
            if name in STATIC_FIELDS:
                raise _fail(path, key, "a categorical axis takes a list of values")
            values = _expand_range(value, path, key)
        elif isinstance(value, list):
            if not value:
                raise _fail(path, key, "is empty")
            values = [_check_param_value(name, v, path, f"{key}[{j}]") for j, v in enumerate(value)]
        else:
            raise _fail(path, key, "must be a list of values or {start, stop, num, scale}")
        if len(set(values)) != len(values):
            raise _fail(path, key, "repeats a value")
        # Each axis against its parameter's range (ranges are per parameter, so this is
        # every grid point's check without expanding the grid).
        try:
            if name in NUMERIC_FIELDS:
                Params(**{name: np.asarray(values, dtype=np.float64)}).validate()
            else:
                for v in values:
                    Params(**{name: v}).validate()
        except InputError as exc:
            raise _fail(path, key, exc.detail) from None
        axes.append(Axis(name, tuple(values)))
    # Categorical axes outermost: each (variant, restore, K) is one contiguous block.
    return [a for a in axes if a.categorical] + [a for a in axes if not a.categorical]


def _expand_range(value, path, key) -> list[float]:
    allowed = {"start", "stop", "num", "scale"}
    extra = sorted(set(value) - allowed)
    if extra:
        raise _fail(path, f"{key}.{extra[0]}", "unknown key (a range takes start, stop, num, scale)")
    for k in ("start", "stop", "num"):
        if k not in value:
            raise _fail(path, f"{key}.{k}", "missing key")
    start, stop, num = value["start"], value["stop"], value["num"]
    scale = value.get("scale", "linear")
    for k, v in (("start", start), ("stop", stop)):
        if finite_float(v) is None:
            raise _fail(path, f"{key}.{k}", f"must be a finite number, got {short(v)}")
    start, stop = float(start), float(stop)
    if isinstance(num, bool) or not isinstance(num, int):
        raise _fail(path, f"{key}.num", f"must be an integer, got {short(num)}")
    if num < 1:
        raise _fail(path, f"{key}.num", f"range is empty (num = {num})")
    if num > MAX_AXIS_VALUES:
        raise _fail(path, f"{key}.num", f"must be at most {MAX_AXIS_VALUES:,} values per axis, got {short(num)}")
    if stop < start:
        raise _fail(path, key, f"range is reversed (start {start:g} > stop {stop:g})")
    if num > 1 and start == stop:
        raise _fail(path, key, f"range is empty (start = stop = {start:g} with num = {num})")
    if scale not in ("linear", "log"):
        raise _fail(path, f"{key}.scale", f"must be 'linear' or 'log', got {short(scale)}")
    if scale == "log":
        if start <= 0:
            raise _fail(path, f"{key}.start", f"a log range needs start > 0, got {start:g}")
        vals = np.geomspace(start, stop, num)
    else:
        vals = np.linspace(start, stop, num)
    # Round away float noise so that values read back as written (0.1, not 0.1000000001).
    return [float(f"{v:.12g}") for v in vals]


def _parse_heatmap(raw, grid, path):
    names = [a.name for a in grid]
    if raw is None:
        x = "sigma" if "sigma" in names else (names[0] if names else None)
        rest = [n for n in names if n != x]
        y = "w2" if "w2" in rest else (next((n for n in rest if n not in STATIC_FIELDS), rest[0] if rest else None))
        return x, y
    if not isinstance(raw, dict):
        raise _fail(path, "heatmap", "must be a table {x = ..., y = ...}")
    extra = sorted(set(raw) - {"x", "y"})
    if extra:
        raise _fail(path, f"heatmap.{extra[0]}", "unknown key (heatmap takes x and y)")
    x, y = raw.get("x"), raw.get("y")
    for k, v in (("x", x), ("y", y)):
        if v is not None and v not in names:
            raise _fail(path, f"heatmap.{k}", f"{short(v)} is not a grid axis (the grid has {', '.join(names) or 'none'})")
    if x is None:
        raise _fail(path, "heatmap.x", "missing key")
    if y == x:
        raise _fail(path, "heatmap.y", "must differ from heatmap.x")
    return x, y
