"""Scenarios: a validated, named host-side set, and the padded array batch the core takes.

A scenario is a disc robot (radius ``R``) going from ``start`` to ``goal`` among disc
obstacles ``(x, y, r[, influence])``. Obstacle counts vary per scenario, so the batch is
padded to a capacity ``M`` with a boolean mask; padded slots never change a result.
"""

from __future__ import annotations

import dataclasses
import json
import math
import stat
import unicodedata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, NamedTuple, Sequence

import numpy as np

if TYPE_CHECKING:  # annotations only: the host-side scenarios never need JAX
    import jax

from apfjax.errors import InputError, short
from apfjax.files import atomic_write
from apfjax.limits import MAX_FILE_BYTES, finite_float, is_number

SCENARIO_KEYS = ("name", "start", "goal", "robot_radius", "obstacles", "reference_path_length")
REQUIRED_KEYS = ("start", "goal", "robot_radius", "obstacles")
MAX_NAME = 200  # characters of a scenario name


class ScenarioBatch(NamedTuple):
    """The core's scenario input (a pytree of arrays), ``S`` scenarios, capacity ``M``."""

    start: jax.Array  # (S, 2)
    goal: jax.Array  # (S, 2)
    robot_radius: jax.Array  # (S,)
    obstacle_xy: jax.Array  # (S, M, 2)
    obstacle_radius: jax.Array  # (S, M)
    obstacle_influence: jax.Array  # (S, M)   s_i, widens obstacle i's field
    obstacle_mask: jax.Array  # (S, M)   bool, True where an obstacle is present


@dataclasses.dataclass(frozen=True, eq=False)
class Scenarios:
    """A validated set of ``S`` scenarios, padded to ``M`` obstacle slots (float64, host).

    Build one with :meth:`from_records` (Python lists / dicts, as in a scenario file),
    :func:`load_scenarios` (a JSON file) or a generator such as ``paper_cases()``.

    ``reference_path_length`` is scene data the planner never reads: the length of a
    benchmark's own reference path (the BARN worlds' score needs it), NaN where the scene
    has none; omitted, it is NaN for every scene.
    """

    names: tuple[str, ...]  # (S,)
    start: np.ndarray  # (S, 2)
    goal: np.ndarray  # (S, 2)
    robot_radius: np.ndarray  # (S,)
    obstacle_xy: np.ndarray  # (S, M, 2)
    obstacle_radius: np.ndarray  # (S, M)
    obstacle_influence: np.ndarray  # (S, M)
    obstacle_mask: np.ndarray  # (S, M) bool
    reference_path_length: np.ndarray | None = None  # (S,) float64, NaN where the scene has none

    def __post_init__(self):
        if self.reference_path_length is None and isinstance(self.names, (tuple, list)):  # other names: validate_scenarios says so
            object.__setattr__(self, "reference_path_length", np.full(len(self.names), np.nan))

    def __len__(self) -> int:
        return len(self.names)

    @property
    def capacity(self) -> int:
        """``M``, the number of obstacle slots per scenario."""
        return self.obstacle_mask.shape[1]

    @property
    def obstacle_counts(self) -> np.ndarray:
        """(S,) present obstacles per scenario."""
        return self.obstacle_mask.sum(axis=1)

    @classmethod
    def from_records(
        cls,
        records: Sequence[dict],
        *,
        source: str = "scenarios",
        capacity: int | None = None,
    ) -> "Scenarios":
        """Validate scenario dicts (the scenario-file format) and pad them into a batch.

        ``records[i]``: ``{"name": str (optional), "start": [x, y], "goal": [x, y],
        "robot_radius": R, "obstacles": [[x, y, r] or [x, y, r, influence], ...],
        "reference_path_length": L (optional, finite > 0)}``.
        ``capacity``: obstacle slots ``M`` (default: the largest count), so that batches
        of different contents keep one shape and one compiled program.
        Raises :class:`InputError` naming ``source``, the scenario and the field.
        """
        if not isinstance(records, (list, tuple)):
            raise InputError("must be a list of scenarios", source=source, field="scenarios")
        if len(records) == 0:
            raise InputError("holds no scenarios", source=source, field="scenarios")
        parsed = [_parse_record(rec, i, source) for i, rec in enumerate(records)]
        most = max(len(p[4]) for p in parsed)
        if capacity is None:
            capacity = most
        elif capacity < most:
            raise InputError(f"capacity {capacity} is below the largest obstacle count {most}", source=source, field="capacity")
        s = len(parsed)
        obstacle_xy = np.zeros((s, capacity, 2))
        obstacle_radius = np.zeros((s, capacity))
        obstacle_influence = np.ones((s, capacity))
        obstacle_mask = np.zeros((s, capacity), dtype=bool)
        for i, (_, _, _, _, obstacles, _) in enumerate(parsed):
            n = len(obstacles)
            if n:
                arr = np.asarray(obstacles, dtype=np.float64)
                obstacle_xy[i, :n] = arr[:, :2]
                obstacle_radius[i, :n] = arr[:, 2]
                obstacle_influence[i, :n] = arr[:, 3]
                obstacle_mask[i, :n] = True
        out = cls(
            names=tuple(p[0] for p in parsed),
            start=np.array([p[1] for p in parsed], dtype=np.float64),
            goal=np.array([p[2] for p in parsed], dtype=np.float64),
            robot_radius=np.array([p[3] for p in parsed], dtype=np.float64),
            obstacle_xy=obstacle_xy,
            obstacle_radius=obstacle_radius,
            obstacle_influence=obstacle_influence,
            obstacle_mask=obstacle_mask,
            reference_path_length=np.array([p[5] for p in parsed], dtype=np.float64),
        )
        check_values(out, source)
        return out

    def to_records(self) -> list[dict]:
        """The scenario-file form (``from_records(s.to_records())`` gives ``s`` back); a
        scene's ``reference_path_length`` is written where it has one."""
        out = []
        for i, name in enumerate(self.names):
            m = self.obstacle_mask[i]
            obstacles = []
            for xy, r, s in zip(self.obstacle_xy[i][m], self.obstacle_radius[i][m], self.obstacle_influence[i][m]):
                row = [float(xy[0]), float(xy[1]), float(r)]
                if s != 1.0:
                    row.append(float(s))
                obstacles.append(row)
            record = {
                "name": name,
                "start": [float(v) for v in self.start[i]],
                "goal": [float(v) for v in self.goal[i]],
                "robot_radius": float(self.robot_radius[i]),
                "obstacles": obstacles,
            }
            length = float(self.reference_path_length[i])
            if not math.isnan(length):
                record["reference_path_length"] = length
            out.append(record)
        return out

    def padded(self, capacity: int) -> "Scenarios":
        """The same scenarios with ``capacity`` obstacle slots (only growing is allowed)."""
        m = self.capacity
        if capacity < m:
            raise ValueError(f"capacity {capacity} is below the current {m}")
        extra = capacity - m
        s = len(self)
        return dataclasses.replace(
            self,
            obstacle_xy=np.concatenate([self.obstacle_xy, np.zeros((s, extra, 2))], axis=1),
            obstacle_radius=np.concatenate([self.obstacle_radius, np.zeros((s, extra))], axis=1),
            obstacle_influence=np.concatenate([self.obstacle_influence, np.ones((s, extra))], axis=1),
            obstacle_mask=np.concatenate([self.obstacle_mask, np.zeros((s, extra), dtype=bool)], axis=1),
        )

    def subset(self, index: Iterable[int] | slice | np.ndarray) -> "Scenarios":
        """The scenarios at ``index`` (same capacity)."""
        idx = np.arange(len(self))[index] if isinstance(index, slice) else np.asarray(list(index) if not isinstance(index, np.ndarray) else index, dtype=np.int64)
        return Scenarios(
            names=tuple(self.names[i] for i in idx),
            start=self.start[idx],
            goal=self.goal[idx],
            robot_radius=self.robot_radius[idx],
            obstacle_xy=self.obstacle_xy[idx],
            obstacle_radius=self.obstacle_radius[idx],
            obstacle_influence=self.obstacle_influence[idx],
            obstacle_mask=self.obstacle_mask[idx],
            reference_path_length=self.reference_path_length[idx],
        )

    @staticmethod
    def concatenate(parts: Sequence["Scenarios"]) -> "Scenarios":
        """One set from several, padded to the largest capacity."""
        cap = max(p.capacity for p in parts)
        parts = [p.padded(cap) for p in parts]
        return Scenarios(
            names=tuple(n for p in parts for n in p.names),
            **{
                f: np.concatenate([getattr(p, f) for p in parts], axis=0)
                for f in ("start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius", "obstacle_influence", "obstacle_mask",
                          "reference_path_length")
            },
        )

    def batch(self, dtype="float32") -> ScenarioBatch:
        """The arrays the core takes, cast to ``dtype`` (the mask stays bool).

        ``dtype``: ``"float32"`` or ``"float64"`` (or ``np.float32``, ``np.dtype("float64")``,
        ``jnp.float32``); anything else raises :class:`~apfjax.errors.InputError`.
        """
        import jax

        dtype = _working_dtype(dtype, "Scenarios.batch")

        def f(a):  # cast on the host and copied over: jnp.asarray would compile a program per array shape
            return jax.device_put(np.asarray(a, dtype=dtype))

        return ScenarioBatch(
            start=f(self.start),
            goal=f(self.goal),
            robot_radius=f(self.robot_radius),
            obstacle_xy=f(self.obstacle_xy),
            obstacle_radius=f(self.obstacle_radius),
            obstacle_influence=f(self.obstacle_influence),
            obstacle_mask=jax.device_put(np.asarray(self.obstacle_mask, dtype=bool)),
        )


WORKING_DTYPES = ("float32", "float64")  # what the planner computes in (rollout's and the sweep's dtype)


def _working_dtype(dtype, source: str) -> str:
    """The name of ``dtype`` if it is a working dtype, else :class:`InputError`: an integer
    dtype would round every radius and coordinate silently (0.5 to 0), and the dtype checks
    of :mod:`apfjax.limits` know float32 and float64 only."""
    if isinstance(dtype, str) or dtype is None or isinstance(dtype, bool):
        name = dtype  # a string by its exact name, as rollout takes it; None is not float64 here
    else:  # np.float32, np.dtype("float64"), jnp.float32
        try:
            name = np.dtype(dtype).name
        except (TypeError, ValueError):
            name = None
    if name not in WORKING_DTYPES:
        raise InputError(f"must be 'float32' or 'float64', got {short(dtype)}", source=source, field="dtype")
    return name


# ----------------------------------------------------------------------------- checks of a whole set

ARRAY_FIELDS = ("start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius", "obstacle_influence", "obstacle_mask",
                "reference_path_length")
CHECK_BLOCK = 1 << 20  # obstacle slots checked at once: bounds the checks' temporaries (about 40 MB)
# What check_values tests, in the order a scenario file's reader meets it: per scenario,
# then per obstacle slot. The first failing test of the first failing scenario is reported.
_SCENE_TESTS = ("start[0] finite", "start[1] finite", "goal[0] finite", "goal[1] finite", "robot_radius finite",
                "robot_radius >= 0", "start != goal", "reference_path_length NaN or finite > 0")
_OBSTACLE_TESTS = ("x finite", "y finite", "radius finite", "radius >= 0", "influence finite", "influence > 0",
                   "start clear", "goal clear")


def validate_scenarios(value: Any, source: str, field: str = "scenarios") -> "Scenarios":
    """``value`` checked as an argument ``field`` of the call ``source`` (``rollout``,
    ``shortest_paths``): a :class:`Scenarios` of consistent shapes and of values a
    scenario file may hold (:func:`check_values`). Returns it with float64 arrays, a bool
    mask and a tuple of names (``value`` itself when it has them already, as every set
    built by :meth:`Scenarios.from_records`, :func:`load_scenarios` or a generator has).
    Raises :class:`InputError` ``SOURCE: FIELD: ...``; vectorised, no JAX.
    """
    if not isinstance(value, Scenarios):
        hint = ("a list of scenario dicts: pass apfjax.Scenarios.from_records(...) of it"
                if isinstance(value, (list, tuple)) and value and all(isinstance(v, dict) for v in value) else
                "a scenario dict: pass apfjax.Scenarios.from_records([...]) of it" if isinstance(value, dict) else
                "a file name: pass apfjax.load_scenarios(path)" if isinstance(value, (str, Path)) else
                type(value).__name__ + "; build one with Scenarios.from_records(records), load_scenarios(path) or a "
                "generator such as paper_cases()")
        raise InputError(f"must be apfjax.Scenarios, got {hint}", source=source, field=field)
    names = value.names
    if not isinstance(names, (tuple, list)) or not all(isinstance(n, str) for n in names):
        raise InputError(f"names must be a tuple of strings, got {short(names)}", source=source, field=field)
    S = len(names)
    if S == 0:
        raise InputError("holds no scenarios", source=source, field=field)
    arrays = {}
    for name in ARRAY_FIELDS:
        raw = getattr(value, name)
        try:
            arr = np.asarray(raw)
        except (TypeError, ValueError):  # ragged nested lists
            arr = None
        kinds = "b" if name == "obstacle_mask" else "iuf"
        if arr is None or arr.dtype.kind not in kinds:
            what = "a bool array" if name == "obstacle_mask" else "an array of real numbers"
            got = f"dtype {arr.dtype}" if arr is not None else short(raw)
            raise InputError(f"{name} must be {what}, got {got}", source=source, field=field)
        arrays[name] = arr if name == "obstacle_mask" else arr.astype(np.float64, copy=False)
    mask = arrays["obstacle_mask"]
    if mask.ndim != 2 or mask.shape[0] != S:
        raise InputError(f"obstacle_mask must have shape (S, M) with S = {S} (one row per name), got {mask.shape}",
                         source=source, field=field)
    M = mask.shape[1]
    shapes = {"start": (S, 2), "goal": (S, 2), "robot_radius": (S,), "obstacle_xy": (S, M, 2), "obstacle_radius": (S, M),
              "obstacle_influence": (S, M), "reference_path_length": (S,)}
    for name, want in shapes.items():
        if arrays[name].shape != want:
            raise InputError(f"{name} must have shape {want} (S = {S} names, M = {M} obstacle slots as in obstacle_mask), "
                             f"got {arrays[name].shape}", source=source, field=field)
    same = all(arrays[n] is getattr(value, n) for n in ARRAY_FIELDS) and isinstance(names, tuple)
    out = value if same else Scenarios(names=tuple(names), **arrays)
    check_values(out, source, field)
    return out


def check_values(scenarios: "Scenarios", source: str, field: str | None = None) -> None:
    """Refuse (:class:`InputError`) the first scenario holding a value a scenario file may
    not: a non-finite number (in any slot, padding included), a negative radius, an
    influence <= 0, start equal to goal, a reference path length that is neither NaN (none)
    nor finite and > 0, a start or goal touching a present obstacle
    (clearance ``|p - o_i| - r_i - R <= 0``). The message names ``source``, ``field``,
    the scenario and the value's place as in the file (``obstacles[3][2]``).

    The one copy of these checks: :meth:`Scenarios.from_records` (files, generators) and
    :func:`validate_scenarios` (the Python API) both call it. Vectorised over blocks of
    CHECK_BLOCK slots, so a million scenes take a fraction of a second.
    """
    S, M = scenarios.obstacle_mask.shape
    step = max(1, CHECK_BLOCK // max(M, 1))
    for a in range(0, S, step):
        b = min(S, a + step)
        scene, obstacle = _failed_tests(scenarios, slice(a, b))
        bad = scene.any(axis=1) | obstacle.reshape(b - a, -1).any(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            where, detail = _describe(scenarios, a + i, scene[i], obstacle[i])
            label = f"scenario {short(scenarios.names[a + i], 2 * MAX_NAME + 2)} (#{a + i})"
            raise InputError(detail, source=source, field=": ".join(f for f in (field, label, where) if f))


def _failed_tests(sc: "Scenarios", rows: slice) -> tuple[np.ndarray, np.ndarray]:
    """(B, len(_SCENE_TESTS)) and (B, M, len(_OBSTACLE_TESTS)) bool: the failed tests of scenarios ``rows``."""
    start, goal, R, L = sc.start[rows], sc.goal[rows], sc.robot_radius[rows], sc.reference_path_length[rows]
    xy, r, s, present = sc.obstacle_xy[rows], sc.obstacle_radius[rows], sc.obstacle_influence[rows], sc.obstacle_mask[rows]
    with np.errstate(invalid="ignore", over="ignore"):
        scene = np.stack([~np.isfinite(start[:, 0]), ~np.isfinite(start[:, 1]), ~np.isfinite(goal[:, 0]),
                          ~np.isfinite(goal[:, 1]), ~np.isfinite(R), R < 0, np.all(start == goal, axis=1),
                          ~np.isnan(L) & ~(np.isfinite(L) & (L > 0))], axis=1)
        obstacle = np.stack([~np.isfinite(xy[..., 0]), ~np.isfinite(xy[..., 1]), ~np.isfinite(r), present & (r < 0),
                             ~np.isfinite(s), present & (s <= 0), _touches(start, xy, r, R, present),
                             _touches(goal, xy, r, R, present)], axis=-1)
    return scene, obstacle


def _touches(p: np.ndarray, xy: np.ndarray, r: np.ndarray, R: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(B, M) bool: ``p`` (B, 2) has clearance <= 0 to a present obstacle.

    ``np.hypot`` and ``math.hypot`` (CPython's own, correctly rounded more often) differ
    in the last bit for about 0.6% of pairs (measured on 10^6 random ones), so a point
    within a few units of the last place of the boundary is decided again with
    ``math.hypot``: files read before this check was vectorised are accepted exactly as
    then, and the API refuses exactly what a file would."""
    dx, dy = p[:, None, 0] - xy[..., 0], p[:, None, 1] - xy[..., 1]
    dist = np.hypot(dx, dy)
    gap = dist - r - R[:, None]
    touch = present & (gap <= 0)
    near = np.argwhere(present & (np.abs(gap) <= 64 * np.finfo(np.float64).eps * (dist + np.abs(r) + np.abs(R)[:, None])))
    for i, j in near:
        touch[i, j] = math.hypot(dx[i, j], dy[i, j]) - r[i, j] - R[i] <= 0
    return touch


def _describe(sc: "Scenarios", i: int, scene: np.ndarray, obstacle: np.ndarray) -> tuple[str, str]:
    """(field, what is wrong) of scenario ``i``'s first failed test, worded as the file reader words it."""
    start, goal, R = [float(v) for v in sc.start[i]], [float(v) for v in sc.goal[i]], float(sc.robot_radius[i])
    failed = np.flatnonzero(np.concatenate([scene, obstacle.ravel()]))[0]
    if failed < len(_SCENE_TESTS):
        if failed < 4:
            point, j = ("start", start) if failed < 2 else ("goal", goal), failed % 2
            return f"{point[0]}[{j}]", f"coordinate must be finite, got {short(point[1][j])}"
        return {4: ("robot_radius", f"radius must be finite, got {short(R)}"),
                5: ("robot_radius", f"must be >= 0, got {R:g}"),
                6: ("goal", "start and goal coincide"),
                7: ("reference_path_length", f"must be finite and > 0, got {short(float(sc.reference_path_length[i]))}")}[int(failed)]
    j, test = divmod(int(failed) - len(_SCENE_TESTS), len(_OBSTACLE_TESTS))
    (x, y), r, s = (float(v) for v in sc.obstacle_xy[i, j]), float(sc.obstacle_radius[i, j]), float(sc.obstacle_influence[i, j])
    where = f"obstacles[{j}]"
    padding = "" if sc.obstacle_mask[i, j] else " (a padded slot, obstacle_mask False: it must hold finite numbers too)"
    if test in (6, 7):
        what, p = ("start", start) if test == 6 else ("goal", goal)
        gap = math.hypot(p[0] - x, p[1] - y) - r - R
        return where, f"{what} {p} touches this obstacle (clearance {gap:.3g})"
    return {0: (f"{where}[0]", f"x must be finite, got {short(x)}{padding}"),
            1: (f"{where}[1]", f"y must be finite, got {short(y)}{padding}"),
            2: (f"{where}[2]", f"radius must be finite, got {short(r)}{padding}"),
            3: (f"{where}[2]", f"radius must be >= 0, got {r:g}"),
            4: (f"{where}[3]", f"influence must be finite, got {short(s)}{padding}"),
            5: (f"{where}[3]", f"influence must be > 0, got {s:g}")}[test]


def read_text_file(path: Path, what: str) -> str:
    """The UTF-8 text of a user's file, or one-line :class:`InputError` naming it."""
    source = str(path) if len(str(path)) <= 200 else short(str(path), 200)
    try:
        info = path.stat()  # before opening: opening a FIFO would block
        if stat.S_ISDIR(info.st_mode):
            raise InputError(f"is a folder, not a {what}", source=source)
        if not stat.S_ISREG(info.st_mode):
            raise InputError(f"is not a regular file (a device, FIFO or socket), not a {what}", source=source)
        if info.st_size > MAX_FILE_BYTES:
            raise InputError(f"is {info.st_size / 2**20:,.0f} MB, above the limit of {MAX_FILE_BYTES // 2**20} MB for a {what}",
                             source=source)
        with open(path, "rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise InputError(f"is above the limit of {MAX_FILE_BYTES // 2**20} MB for a {what}", source=source)
    except FileNotFoundError:
        raise InputError(f"no such {what}", source=source) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=source) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        hint = " (it looks like UTF-16)" if data[:2] in (b"\xff\xfe", b"\xfe\xff") else ""
        raise InputError(f"is not UTF-8 text: byte 0x{data[exc.start]:02x} at offset {exc.start}{hint}", source=source) from None


def load_scenarios(path: str | Path, *, capacity: int | None = None) -> Scenarios:
    """Read a scenario file (UTF-8 JSON ``{"scenarios": [...]}``, as :meth:`Scenarios.from_records` takes)."""
    path = Path(path)
    source = str(path)
    text = read_text_file(path, "scenario file")
    try:
        data = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_repeated_keys)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", source=source) from None
    except RecursionError:
        raise InputError("not a scenario file: JSON nested too deeply", source=source) from None
    except ValueError as exc:  # non-finite constants, integers of more than 4300 digits
        raise InputError(str(exc).split(";")[0], source=source) from None
    if not isinstance(data, dict):
        raise InputError('must be a JSON object {"scenarios": [...]}', source=source)
    unknown = sorted(set(data) - {"scenarios"})
    if unknown:
        raise InputError("unknown key", source=source, field=short(unknown[0], 40))
    if "scenarios" not in data:
        raise InputError("missing key", source=source, field="scenarios")
    return Scenarios.from_records(data["scenarios"], source=source, capacity=capacity)


def save_scenarios(scenarios: Scenarios, path: str | Path) -> None:
    """Write ``scenarios`` as a scenario file, atomically (a reader never sees half of it)."""
    with atomic_write(Path(path)) as tmp:
        tmp.write_text(json.dumps({"scenarios": scenarios.to_records()}, indent=1) + "\n")


def _no_repeated_keys(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"key {short(key, 40)} appears twice in one object")
        out[key] = value
    return out


def _reject_constant(name: str):
    raise ValueError(f"non-finite number {name} is not allowed")


def _number(value: Any, where: str, label: str) -> float:
    if not is_number(value):
        raise InputError(f"{label} must be a number, got {short(value)}", field=where)
    out = finite_float(value)
    if out is None:
        raise InputError(f"{label} must be finite, got {short(value)}", field=where)
    return out


def check_name(name: Any, field: str = "name") -> str:
    """A scenario (or sweep) name: a non-empty string of printable characters (no
    control, format or bidi-override characters, which would break printed tables), at
    most MAX_NAME characters."""
    if not isinstance(name, str) or not name:
        raise InputError(f"must be a non-empty string, got {short(name)}", field=field)
    if len(name) > MAX_NAME:
        raise InputError(f"must be at most {MAX_NAME} characters, got {len(name):,}", field=field)
    bad = next((ch for ch in name if unicodedata.category(ch) in ("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp")), None)
    if bad is not None:
        raise InputError(f"must not hold control or format characters, got U+{ord(bad):04X} in {short(name, 40)}", field=field)
    return name


def _point(value: Any, where: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise InputError(f"must be [x, y], got {short(value)}", field=where)
    return [_number(v, f"{where}[{j}]", "coordinate") for j, v in enumerate(value)]


def _parse_record(rec: Any, index: int, source: str):
    label = f"scenario #{index}"
    try:
        if not isinstance(rec, dict):
            raise InputError(f"must be an object, got {type(rec).__name__}")
        name = check_name(rec.get("name", f"scenario{index}"))
        label = f"scenario {name!r} (#{index})"
        unknown = sorted(set(rec) - set(SCENARIO_KEYS))
        if unknown:
            raise InputError("unknown key", field=short(unknown[0], 40))
        for key in REQUIRED_KEYS:
            if key not in rec:
                raise InputError("missing key", field=key)
        start = _point(rec["start"], "start")
        goal = _point(rec["goal"], "goal")
        radius = _number(rec["robot_radius"], "robot_radius", "radius")
        length = math.nan  # none
        if "reference_path_length" in rec:
            length = _number(rec["reference_path_length"], "reference_path_length", "length")
            if not length > 0:
                raise InputError(f"length must be > 0, got {length:g}", field="reference_path_length")
        raw = rec["obstacles"]
        if not isinstance(raw, (list, tuple)):
            raise InputError(f"must be a list of [x, y, r] or [x, y, r, influence], got {short(raw)}", field="obstacles")
        obstacles = []
        for j, ob in enumerate(raw):
            where = f"obstacles[{j}]"
            if not isinstance(ob, (list, tuple)) or len(ob) not in (3, 4):
                raise InputError(f"must be [x, y, r] or [x, y, r, influence], got {short(ob)}", field=where)
            x = _number(ob[0], f"{where}[0]", "x")
            y = _number(ob[1], f"{where}[1]", "y")
            r = _number(ob[2], f"{where}[2]", "radius")
            s = _number(ob[3], f"{where}[3]", "influence") if len(ob) == 4 else 1.0
            obstacles.append([x, y, r, s])
    except InputError as exc:
        field = exc.field
        raise InputError(exc.detail, source=source, field=f"{label}: {field}" if field else label) from None
    return name, start, goal, radius, obstacles, length  # its values' ranges and clearances: check_values, on the whole batch
