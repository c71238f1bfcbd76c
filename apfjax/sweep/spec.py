"""Sweep files (TOML; format in docs/sweep-files.md): parsing, validation, the resolved form.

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
[grid]                                 # swept axes, crossed as a full product per variant
sigma = [0.5, 1.0, 2.0]                # (of the axes that variant reads)
w2 = {start = 50, stop = 800, num = 5, scale = "log"}
restore = ["reset", "gradual"]
collision_check = ["positions", "swept"]   # or fixed in [params]; default "positions"
[heatmap]                              # optional: the two axes of the heatmaps
x = "sigma"
y = "w2"
```

Unknown keys, wrong types, empty or reversed ranges and out-of-range values raise
:class:`~apfjax.errors.InputError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import math
import re
import tomllib
from pathlib import Path

import numpy as np

from apfjax.errors import InputError, short
from apfjax.files import VerifiedFile
from apfjax.generators import GENERATORS, check_args, generate
from apfjax.limits import MAX_STEPS, finite_float, is_number
from apfjax.params import COLLISION_CHECKS, MAY_BE_INFINITE, NUMERIC_FIELDS, RESTORES, STATIC_FIELDS, VARIANTS, Params, reads
from apfjax.scenarios import Scenarios, load_scenarios, read_text_file
from apfjax.sweep.designs import Design, parse_design

TOP_KEYS = ("name", "description", "max_steps", "dtype", "scenarios", "params", "grid", "design", "heatmap")
ALL_PARAMS = NUMERIC_FIELDS + STATIC_FIELDS
POOLED = "all"  # the source label of the rows and heatmaps that pool every source
LABEL_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")  # ASCII: a label names heatmap files on any file system
SUMMARY_COLUMNS = (  # summary.csv's metrics per grid point and source (any of them, "runs" aside, can be a heatmap)
    "runs", "success_rate", "collision_rate", "timeout_rate", "success_ci_low", "success_ci_high",
    "median_steps_success", "median_time_success", "median_path_ratio_success",
    "feasible_runs", "success_rate_feasible", "success_feasible_ci_low", "success_feasible_ci_high", "median_optimality_success",
    "below_reference_runs", "cut_runs", "success_rate_clean", "barn_runs", "mean_barn_score", "barn_score_ci_low",
    "barn_score_ci_high",
)
DEFAULT_HEATMAP_METRICS = ("success_rate", "collision_rate", "timeout_rate", "success_rate_feasible")
MAX_STEPS_LIMIT = MAX_STEPS
MAX_AXIS_VALUES = 100_000  # values of one range axis (the grid's size is a sweep limit)
NAME_PATTERN = re.compile(r"[^\W_][\w.-]{0,99}")  # letters and digits (any script), _ - .


@dataclasses.dataclass(frozen=True)
class Source:
    """One ``[[scenarios]]`` entry: a scenario file, or a generator with its arguments."""

    file: str | None = None  # absolute path of a scenario file
    generator: str | None = None
    args: dict = dataclasses.field(default_factory=dict)  # every argument, defaults filled
    label: str = ""  # names the source in the tables and heatmaps (default: the generator or the file's stem)

    def load(self, where: str) -> Scenarios:
        if self.file is not None:
            return load_scenarios(self.file)
        return generate(self.generator, self.args, source=where)

    def as_toml(self) -> dict:
        what = {"file": self.file} if self.file is not None else {"generator": self.generator, **self.args}
        return {"label": self.label, **what}


@dataclasses.dataclass(frozen=True)
class Axis:
    name: str
    values: tuple  # floats, or str / int for categorical axes

    @property
    def categorical(self) -> bool:
        return self.name in STATIC_FIELDS


@dataclasses.dataclass(frozen=True)
class SampledAxis:
    """A design parameter as an axis (read as an :class:`Axis`): every value its points
    take, over the variants that sample it. Sampled when first read, not when the file
    is: a design's size follows from ``n`` and ``D``, so the limits refuse one that is too
    large before it samples (SALib takes minutes over a million Morris points)."""

    name: str
    design: Design
    variants: tuple[str, ...]
    categorical = False

    @functools.cached_property
    def values(self) -> tuple[float, ...]:
        columns = []
        for v in self.variants:
            ranges = _sampled(self.design, v)
            names = [r.name for r in ranges]
            if self.name in names:
                columns.append(self.design.points(ranges)[:, names.index(self.name)])
        return tuple(np.unique(np.concatenate(columns)).tolist())


def _sampled(design: Design, variant: str) -> tuple:
    """The ranges of ``design`` that ``variant`` samples (those it reads)."""
    return design.reading(lambda name: reads(variant, name))


@dataclasses.dataclass(frozen=True)
class Block:
    """The grid points of one categorical combination: grid indices [start, start + size).

    variant: the block's variant; categories: its values of the swept categorical axes it
    reads (``variant`` included when swept); axes: the swept numeric axes it reads, whose
    product (last axis fastest) are its points.
    """

    start: int
    variant: str
    categories: dict
    axes: tuple[Axis, ...]
    names: tuple[str, ...] = ()  # a design's block: the sampled parameters, and
    points: tuple | None = None  # (P,) tuples of len(names): their values at its points, in grid-index order

    @property
    def size(self) -> int:
        return len(self.points) if self.points is not None else math.prod(len(a.values) for a in self.axes)

    @property
    def swept(self) -> list[tuple[str, tuple]]:
        """(name, values) of every axis swept in this block, categorical first (variant excepted);
        a design's parameters with the values its points take, in increasing order."""
        cats = [(k, (v,)) for k, v in self.categories.items() if k != "variant"]
        if self.points is not None:
            values = np.asarray(self.points, np.float64).reshape(len(self.points), len(self.names))
            return cats + [(n, tuple(np.unique(values[:, j]).tolist())) for j, n in enumerate(self.names)]
        return cats + [(a.name, a.values) for a in self.axes]


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep. ``grid`` axes are ordered categorical first, then numeric, each
    group in file order. The grid is, for each variant, the product of the axes that
    variant reads (a parameter a variant ignores is not swept for it: every run appears
    once): ``grid_index`` enumerates :attr:`blocks` in order, variant outermost, then the
    other categorical axes, each block's numeric axes with the last fastest, so every
    categorical combination is one contiguous block of grid points."""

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
    heatmap_metrics: tuple[str, ...] = DEFAULT_HEATMAP_METRICS
    design: Design | None = None  # a sampling design of the numeric parameters (then grid holds their values)

    @functools.cached_property
    def blocks(self) -> tuple[Block, ...]:
        """The grid's categorical blocks, in grid-index order (see the class docstring). With a
        design, each block's points are the design's over the parameters its variant reads."""
        numeric = [a for a in self.grid if not a.categorical]
        swept = self._swept_variant
        out, start = [], 0
        for v in self._variants:
            cats = self._categories(v)
            design = {}
            if self.design is not None:
                ranges = _sampled(self.design, v)
                design = {"names": tuple(r.name for r in ranges), "points": tuple(map(tuple, self.design.points(ranges).tolist()))}
                axes = ()
            else:
                axes = tuple(a for a in numeric if reads(v, a.name))
            for combo in itertools.product(*(a.values for a in cats)):
                block = Block(start, v, {**({"variant": v} if swept else {}), **{a.name: c for a, c in zip(cats, combo)}}, axes,
                              **design)
                out.append(block)
                start += block.size
        return tuple(out)

    @property
    def _swept_variant(self) -> Axis | None:
        return next((a for a in self.grid if a.name == "variant"), None)

    @property
    def _variants(self) -> tuple[str, ...]:
        swept = self._swept_variant
        return swept.values if swept else (self.params.get("variant", Params().variant),)

    def _categories(self, variant: str) -> list[Axis]:
        """The swept categorical axes ``variant`` reads, ``variant`` aside: one block per combination of their values."""
        return [a for a in self.grid if a.categorical and a.name != "variant" and reads(variant, a.name)]

    def heatmap_groups(self) -> list[tuple[str, dict, list]]:
        """Per variant: (variant, {"variant": v} when swept else {}, [(axis, values)] swept
        for it, categorical first): what :func:`apfjax.plots.choose_maps` draws over."""
        out = []
        for v in dict.fromkeys(b.variant for b in self.blocks):
            mine = [b for b in self.blocks if b.variant == v]
            cats = {k: tuple(dict.fromkeys(b.categories[k] for b in mine)) for k in mine[0].categories if k != "variant"}
            named = {"variant": v} if "variant" in mine[0].categories else {}
            out.append((v, named, [*cats.items(), *((a.name, a.values) for a in mine[0].axes)]))
        return out

    def heatmaps(self, fmt: str = "png") -> list:
        """A grid sweep's heatmaps (:class:`apfjax.plots.Map`), in the order they are drawn.
        A design has no grid to draw: :func:`apfjax.sweep.binning.heatmaps` gives either
        kind's maps (a design's bin two of its parameters)."""
        from apfjax import plots

        if self.design is not None:
            raise ValueError("a design's maps are binned: apfjax.sweep.binning.heatmaps(spec)")
        return plots.choose_maps(self.heatmap_groups(), self.heatmap_x, self.heatmap_y, self.heatmap_metrics,
                               self.source_labels, POOLED)

    @property
    def grid_size(self) -> int:
        """Grid points: for a design, its points per variant times that variant's categorical
        combinations, counted from ``n`` and ``D`` without sampling (the limits size a sweep
        before anything is computed)."""
        if self.design is None:
            return sum(b.size for b in self.blocks)
        return sum(self.design.count(len(_sampled(self.design, v))) * math.prod(len(a.values) for a in self._categories(v))
                   for v in self._variants)

    def _point(self, block: Block, coords) -> dict:
        point = {f: getattr(Params(), f) for f in ALL_PARAMS}
        point.update(self.params)
        point["variant"] = block.variant
        point.update(block.categories)
        if block.points is not None:  # coords: the point's row
            point.update({n: float(v) for n, v in zip(block.names, block.points[coords])})
        else:
            point.update({a.name: a.values[int(c)] for a, c in zip(block.axes, coords)})
        return point

    def grid_points(self) -> list[dict]:
        """Every grid point's full parameter dict (fixed values, defaults, swept values;
        a parameter the point's variant does not read keeps its fixed or default value,
        which nothing uses: :func:`unread` names them)."""
        return [self._point(b, coords) for b in self.blocks for coords in self._coords(b)]

    @staticmethod
    def _coords(block: Block):
        if block.points is not None:
            return range(len(block.points))
        return itertools.product(*(range(len(a.values)) for a in block.axes))

    def grid_point(self, index: int) -> dict:
        """Grid point ``index``'s full parameter dict, without building the whole grid."""
        for block in self.blocks:
            if block.start <= index < block.start + block.size:
                if block.points is not None:
                    return self._point(block, int(index) - block.start)
                coords = np.unravel_index(int(index) - block.start, [len(a.values) for a in block.axes]) if block.axes else ()
                return self._point(block, coords)
        raise IndexError(index)

    def values(self, name: str) -> tuple:
        """Every value parameter ``name`` takes in the sweep: its axis, or the one fixed
        (or default) value."""
        axis = next((a.values for a in self.grid if a.name == name), None)
        return axis if axis is not None else (self.params.get(name, getattr(Params(), name)),)

    def with_max_steps(self, scenarios: Scenarios) -> "SweepSpec":
        """The sweep with ``max_steps`` set: as given, or the largest step budget
        ``min(ceil(budget_ratio * |goal - start| / lam), floor(time_limit / dt))``, ``dt =
        lam / speed``, over its scenarios and grid (float64), so that the budget, not the
        scan length, ends every run. InputError above the limit."""
        if self.max_steps is not None:
            return self
        from apfjax.limits import check_max_steps, largest_budget

        # The grid is a full product of the axes each variant reads (every variant reads these
        # four), and each budget term grows with budget_ratio, time_limit and speed and
        # shrinks with lam: the largest budget is at the largest of the three and the smallest lam.
        extreme = Params(lam=min(self.values("lam")), budget_ratio=max(self.values("budget_ratio")),
                         speed=max(self.values("speed")), time_limit=max(self.values("time_limit")))
        steps = largest_budget(scenarios, extreme)
        check_max_steps(steps, self.path, "max_steps", " (the default, the largest step budget min(ceil(budget_ratio * "
                        "|goal - start| / lam), floor(time_limit / dt)) of the sweep)")
        return dataclasses.replace(self, max_steps=steps)

    def load_scenarios(self) -> Scenarios:
        """All scenarios of all sources, in order, deterministic for the file."""
        return self.load_sources()[0]

    def load_sources(self) -> tuple[Scenarios, np.ndarray]:
        """All scenarios of all sources, in order, and (S,) the label of each one's source."""
        parts = [src.load(f"{self.path}: scenarios[{i}]") for i, src in enumerate(self.sources)]
        labels = np.repeat(np.array([src.label for src in self.sources], dtype=object), [len(p) for p in parts])
        return Scenarios.concatenate(parts), labels

    @property
    def source_labels(self) -> list[str]:
        return [src.label for src in self.sources]

    def resolved(self) -> dict:
        """The sweep as a TOML-ready dict with every default filled in and every range
        expanded, so that running it again needs nothing else."""
        out = {"name": self.name}
        if self.description:
            out["description"] = self.description
        out.update({"max_steps": self.max_steps, "dtype": self.dtype, "scenarios": [s.as_toml() for s in self.sources]})
        out["params"] = {f: (v if not isinstance(v, float) else float(v)) for f, v in self.params.items()}
        out["grid"] = {a.name: list(a.values) for a in self.grid if self.design is None or a.categorical}
        if self.design is not None:
            out["design"] = {**self.design.as_toml(), "sha256": self.sample_sha256()}
        if self.heatmap_x:
            out["heatmap"] = {"x": self.heatmap_x, **({"y": self.heatmap_y} if self.heatmap_y else {}),
                              "metrics": list(self.heatmap_metrics)}
        return out

    def sample_sha256(self) -> str:
        """sha256 of every design point's float64 values, block by block (a library that
        samples otherwise changes it); "" without a design."""
        if self.design is None:
            return ""
        h = hashlib.sha256()
        for block in self.blocks:
            h.update(",".join(block.names).encode() + np.ascontiguousarray(block.points, np.float64).tobytes())
        return h.hexdigest()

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


def load_sweep(path: str | Path, *, files_must_exist: bool = True) -> SweepSpec:
    """Read and validate a sweep file; raises :class:`InputError` naming the key.
    ``files_must_exist=False`` accepts scenario files that are not there (to read a
    finished run folder's ``sweep.toml`` after its scenario files moved). ``path`` may be
    a :class:`~apfjax.files.VerifiedFile`: its bytes are parsed, not the file again."""
    if isinstance(path, VerifiedFile):
        path, text = path.path, path.text()
    else:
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
    return parse_sweep(data, path, files_must_exist=files_must_exist)


def parse_sweep(data: dict, path: str | Path, *, files_must_exist: bool = True) -> SweepSpec:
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

    sources = _parse_sources(data.get("scenarios"), path, files_must_exist)
    params = _parse_params(data.get("params", {}), path)
    grid = _parse_grid(data.get("grid", {}), params, path)
    variants = next((a.values for a in grid if a.name == "variant"), (params.get("variant", Params().variant),))
    for a in grid:
        if not any(reads(v, a.name) for v in variants):
            raise _fail(path, f"grid.{a.name}", f"no variant of this sweep reads {a.name} (it runs {', '.join(variants)}): "
                                                "sweeping it would change nothing; remove the axis")
    raw_design = data.get("design")
    digest = None
    if isinstance(raw_design, dict) and "sha256" in raw_design:  # a resolved sweep.toml: the points it was run with
        digest = raw_design["sha256"]
        raw_design = {k: v for k, v in raw_design.items() if k != "sha256"}
    design = parse_design(raw_design, NUMERIC_FIELDS, lambda key, why: _fail(path, key, why))
    if design is not None:
        grid = _with_design(design, grid, params, variants, path)
    hx, hy = _parse_heatmap(data.get("heatmap"), grid, path)
    metrics = _parse_metrics((data.get("heatmap") or {}).get("metrics") if isinstance(data.get("heatmap"), dict) else None, path)
    spec = SweepSpec(str(path), name, description, max_steps, dtype, tuple(sources), params, tuple(grid), hx, hy, metrics, design)
    if digest is not None and digest != spec.sample_sha256():
        raise _fail(path, "design.sha256", "the design's points differ from those this sweep was run with (another SALib or "
                                           "SciPy version samples otherwise): run it with the version that made it")
    return spec


def _with_design(design: Design, grid: list[Axis], params: dict, variants, path) -> list[Axis]:
    """The grid's categorical axes and, for each design parameter, an axis of the values
    its points take; InputError for a design that a grid axis, a fixed value or the
    variants contradict."""
    for a in grid:
        if not a.categorical:
            raise _fail(path, f"grid.{a.name}", f"a sweep with a [design] samples its numeric parameters: give {a.name} a "
                                                "range in [design], or fix it in [params]")
    for r in design.ranges:
        key = f"design.{r.name}"
        if r.name in params:
            raise _fail(path, key, "is both fixed in [params] and sampled in [design]")
        if not any(reads(v, r.name) for v in variants):
            raise _fail(path, key, f"no variant of this sweep reads {r.name} (it runs {', '.join(variants)}): sampling it "
                                   "would change nothing; remove it")
        try:
            Params(**{r.name: np.array([r.low, r.high])}).validate()
        except InputError as exc:
            raise _fail(path, key, exc.detail) from None
    # A variant that reads none of the ranges would run one point, with nothing to bin
    # or analyse (other categorical axes never remove a range: only the variant decides).
    for v in variants:
        if not _sampled(design, v):
            readable = [n for n in NUMERIC_FIELDS if reads(v, n) and n not in params]
            raise _fail(path, "grid.variant", f"the {v} variant samples no parameter of the design (it reads none of "
                                              f"{', '.join(r.name for r in design.ranges)}): give [design] a range of a "
                                              f"parameter it reads ({', '.join(readable)}), or run it in a sweep of its own")
    # The values are sampled when first read, after the sweep is sized (SampledAxis).
    return grid + [SampledAxis(r.name, design, tuple(variants)) for r in design.ranges]


def _parse_metrics(raw, path) -> tuple[str, ...]:
    if raw is None:
        return DEFAULT_HEATMAP_METRICS
    drawable = [c for c in SUMMARY_COLUMNS if c != "runs"]
    if not isinstance(raw, list) or not raw:
        raise _fail(path, "heatmap.metrics", f"must be a list of summary columns ({', '.join(drawable)})")
    for j, m in enumerate(raw):
        if m not in drawable:
            raise _fail(path, f"heatmap.metrics[{j}]", f"{short(m)} is not a summary column (one of {', '.join(drawable)})")
    if len(set(raw)) != len(raw):
        raise _fail(path, "heatmap.metrics", "repeats a metric")
    return tuple(raw)


def _parse_sources(raw, path, files_must_exist: bool = True) -> list[Source]:
    if raw is None:
        raise _fail(path, "scenarios", "missing: add one or more [[scenarios]] tables")
    if not isinstance(raw, list) or not raw:
        raise _fail(path, "scenarios", "must be one or more [[scenarios]] tables")
    sources = []
    labels: dict[str, int] = {}
    for i, entry in enumerate(raw):
        key = f"scenarios[{i}]"
        if not isinstance(entry, dict):
            raise _fail(path, key, "must be a table")
        label = entry.get("label")
        if label is not None:
            entry = {k: v for k, v in entry.items() if k != "label"}
            if not isinstance(label, str) or not LABEL_PATTERN.fullmatch(label):
                raise _fail(path, f"{key}.label", "must be 1 to 100 ASCII letters, digits, _ - or . starting with a letter or "
                                                  f"digit (it names heatmap files), got {short(label)}")
            given = True
        else:  # the generator's name, or the file's stem made a label
            label = entry["generator"] if isinstance(entry.get("generator"), str) else (
                re.sub(r"[^A-Za-z0-9_.-]", "_", Path(entry["file"]).stem)[:100].lstrip("_-.") if isinstance(entry.get("file"), str) else "")
            given = False
        if label:
            hint = "" if given else f" (the default label {label!r}, from the {'file name' if 'file' in entry else 'generator'})"
            if label.lower() == POOLED:
                raise _fail(path, f"{key}.label", f"{POOLED!r} names the rows and heatmaps that pool every source{hint}; give "
                                                  "this source another label (label = \"...\")")
            if label.lower() in labels:
                raise _fail(path, f"{key}.label", f"{label!r} already labels scenarios[{labels[label.lower()]}] (labels are "
                                                  f"compared ignoring case){hint}; give each source its own label (label = \"...\")")
            labels[label.lower()] = i
        if ("file" in entry) == ("generator" in entry):
            raise _fail(path, key, "needs exactly one of 'file' or 'generator'")
        if "file" in entry:
            extra = sorted(set(entry) - {"file"})
            if extra:
                raise _fail(path, f"{key}.{extra[0]}", "unknown key (a file source takes only 'file' and 'label')")
            if not isinstance(entry["file"], str):
                raise _fail(path, f"{key}.file", "must be a string")
            try:
                file = (path.parent / entry["file"]).resolve()
                found = file.is_file()
            except (OSError, ValueError) as exc:  # a name too long, a NUL byte
                raise _fail(path, f"{key}.file", f"cannot be used as a file name ({getattr(exc, 'strerror', None) or exc})") from None
            if not found and files_must_exist:
                what = ("is a folder, not a scenario file" if file.is_dir() else "is not a regular file (a device, FIFO or "
                        "socket), not a scenario file" if file.exists() else "no such scenario file")
                raise _fail(path, f"{key}.file", f"{what}: {short(entry['file'])}")
            sources.append(Source(file=str(file), label=label))
            continue
        gen = entry["generator"]
        if gen not in GENERATORS:
            raise _fail(path, f"{key}.generator", f"unknown generator {short(gen)}; one of {', '.join(sorted(GENERATORS))}")
        args = {k: v for k, v in entry.items() if k != "generator"}
        try:
            full = check_args(gen, args)
        except InputError as exc:
            raise _fail(path, f"{key}.{exc.field}", exc.detail) from None
        sources.append(Source(generator=gen, args=full, label=label))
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
    elif name == "collision_check":
        if value not in COLLISION_CHECKS:
            raise _fail(path, key, f"must be one of {', '.join(COLLISION_CHECKS)}, got {short(value)}")
    else:
        if not is_number(value):
            raise _fail(path, key, f"must be a number, got {short(value)}")
        number = finite_float(value)
        if number is None and name in MAY_BE_INFINITE and isinstance(value, float) and not math.isnan(value):
            number = value  # inf: no limit (the range check refuses -inf)
        if number is None:
            nan = isinstance(value, float) and math.isnan(value)
            raise _fail(path, key, f"must be a number, not NaN, got {short(value)}" if nan and name in MAY_BE_INFINITE
                        else f"must be finite, got {short(value)}")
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
    # Categorical axes outermost: each (variant, restore, K, collision_check) is one contiguous block.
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

    def default_y(x):
        rest = [n for n in names if n != x]
        return "w2" if "w2" in rest else (next((n for n in rest if n not in STATIC_FIELDS), rest[0] if rest else None))

    if raw is None:
        x = "sigma" if "sigma" in names else (names[0] if names else None)
        return x, default_y(x)
    if not isinstance(raw, dict):
        raise _fail(path, "heatmap", "must be a table {x = ..., y = ...}")
    extra = sorted(set(raw) - {"x", "y", "metrics"})
    if extra:
        raise _fail(path, f"heatmap.{extra[0]}", "unknown key (heatmap takes x, y and metrics)")
    x, y = raw.get("x"), raw.get("y")
    for k, v in (("x", x), ("y", y)):
        if v is not None and v not in names:
            raise _fail(path, f"heatmap.{k}", f"{short(v)} is not a grid axis (the grid has {', '.join(names) or 'none'})")
    if x is None and y is None:
        return _parse_heatmap(None, grid, path)
    if x is None:
        raise _fail(path, "heatmap.x", "missing key (heatmap.y is given)")
    if "y" not in raw:  # the default y beside the given x
        y = default_y(x)
    if y == x:
        raise _fail(path, "heatmap.y", "must differ from heatmap.x")
    return x, y
