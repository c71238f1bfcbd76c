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

SCENARIO_KEYS = ("name", "start", "goal", "robot_radius", "obstacles")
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
    """

    names: tuple[str, ...]  # (S,)
    start: np.ndarray  # (S, 2)
    goal: np.ndarray  # (S, 2)
    robot_radius: np.ndarray  # (S,)
    obstacle_xy: np.ndarray  # (S, M, 2)
    obstacle_radius: np.ndarray  # (S, M)
    obstacle_influence: np.ndarray  # (S, M)
    obstacle_mask: np.ndarray  # (S, M) bool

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
        "robot_radius": R, "obstacles": [[x, y, r] or [x, y, r, influence], ...]}``.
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
        for i, (_, _, _, _, obstacles) in enumerate(parsed):
            n = len(obstacles)
            if n:
                arr = np.asarray(obstacles, dtype=np.float64)
                obstacle_xy[i, :n] = arr[:, :2]
                obstacle_radius[i, :n] = arr[:, 2]
                obstacle_influence[i, :n] = arr[:, 3]
                obstacle_mask[i, :n] = True
        return cls(
            names=tuple(p[0] for p in parsed),
            start=np.array([p[1] for p in parsed], dtype=np.float64),
            goal=np.array([p[2] for p in parsed], dtype=np.float64),
            robot_radius=np.array([p[3] for p in parsed], dtype=np.float64),
            obstacle_xy=obstacle_xy,
            obstacle_radius=obstacle_radius,
            obstacle_influence=obstacle_influence,
            obstacle_mask=obstacle_mask,
        )

    def to_records(self) -> list[dict]:
        """The scenario-file form (``from_records(s.to_records())`` gives ``s`` back)."""
        out = []
        for i, name in enumerate(self.names):
            m = self.obstacle_mask[i]
            obstacles = []
            for xy, r, s in zip(self.obstacle_xy[i][m], self.obstacle_radius[i][m], self.obstacle_influence[i][m]):
                row = [float(xy[0]), float(xy[1]), float(r)]
                if s != 1.0:
                    row.append(float(s))
                obstacles.append(row)
            out.append(
                {
                    "name": name,
                    "start": [float(v) for v in self.start[i]],
                    "goal": [float(v) for v in self.goal[i]],
                    "robot_radius": float(self.robot_radius[i]),
                    "obstacles": obstacles,
                }
            )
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
                for f in ("start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius", "obstacle_influence", "obstacle_mask")
            },
        )

    def batch(self, dtype="float32") -> ScenarioBatch:
        """The arrays the core takes, cast to ``dtype`` (the mask stays bool)."""
        import jax.numpy as jnp

        def f(a):  # cast on the host: a device-side cast would compile a program per array
            return jnp.asarray(np.asarray(a, dtype=dtype))

        return ScenarioBatch(
            start=f(self.start),
            goal=f(self.goal),
            robot_radius=f(self.robot_radius),
            obstacle_xy=f(self.obstacle_xy),
            obstacle_radius=f(self.obstacle_radius),
            obstacle_influence=f(self.obstacle_influence),
            obstacle_mask=jnp.asarray(self.obstacle_mask, dtype=bool),
        )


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
        if radius < 0:
            raise InputError(f"must be >= 0, got {radius:g}", field="robot_radius")
        if start == goal:
            raise InputError("start and goal coincide", field="goal")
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
            if r < 0:
                raise InputError(f"radius must be >= 0, got {r:g}", field=f"{where}[2]")
            s = _number(ob[3], f"{where}[3]", "influence") if len(ob) == 4 else 1.0
            if s <= 0:
                raise InputError(f"influence must be > 0, got {s:g}", field=f"{where}[3]")
            for what, p in (("start", start), ("goal", goal)):
                gap = math.hypot(p[0] - x, p[1] - y) - r - radius
                if gap <= 0:
                    raise InputError(f"{what} {p} touches this obstacle (clearance {gap:.3g})", field=where)
            obstacles.append([x, y, r, s])
    except InputError as exc:
        field = exc.field
        raise InputError(exc.detail, source=source, field=f"{label}: {field}" if field else label) from None
    return name, start, goal, radius, obstacles
