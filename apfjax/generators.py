"""Scenario generators: the paper's cases, four families of random scenes and the BARN worlds.

Each generator is deterministic for its arguments (``seed`` included) on any machine:
a random one draws from one ``numpy.random.default_rng(seed)`` in a fixed order, in
float64. No random start or goal touches an obstacle (a ``margin`` of free space is kept).
``barn`` reads the 300 BARN benchmark worlds shipped with apfjax (no seed, no count).

The registry :data:`GENERATORS` describes every generator's arguments, so that sweep
files and ``apfjax scenarios`` validate them the same way (unknown keys are errors).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Callable

import numpy as np

from apfjax.errors import InputError, short
from apfjax.limits import MAX_OBSTACLES_GENERATED, MAX_SCENARIOS_GENERATED, finite_float
from apfjax.scenarios import Scenarios
from apfjax.worlds import barn

PAPER_RADIUS = 0.5  # the paper gives no radii; apfjax uses R = r = 0.5
MAX_TRIES = 10_000
MAX_REDRAWS = 1_000  # draws of one scene under require_feasible


def paper_cases() -> Scenarios:
    """The three cases of the paper (docs/method.md), named case1, case2, case3.

    Start (2, 6), R = r = 0.5. Case 1: goal (14, 6), obstacle (9, 6). Case 2: goal
    (14, 6), obstacles (9, 4) and (9, 7). Case 3: goal (10.8, 6), obstacle (12, 6) with
    influence 4/3 (the paper's enlarged influence sphere).
    """
    r = PAPER_RADIUS
    records = [
        {"name": "case1", "start": [2, 6], "goal": [14, 6], "robot_radius": r, "obstacles": [[9, 6, r]]},
        {"name": "case2", "start": [2, 6], "goal": [14, 6], "robot_radius": r, "obstacles": [[9, 4, r], [9, 7, r]]},
        {"name": "case3", "start": [2, 6], "goal": [10.8, 6], "robot_radius": r, "obstacles": [[12, 6, r, 4.0 / 3.0]]},
    ]
    return Scenarios.from_records(records, source="paper_cases")


# ----------------------------------------------------------------------------- helpers


def _uniform(rng, value):
    lo, hi = value
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _integer(rng, value):
    lo, hi = value
    return int(lo) if lo == hi else int(rng.integers(lo, hi + 1))


def _clear(p, obstacles, robot_radius, margin):
    """True when the disc robot at p keeps ``margin`` of free space to every obstacle."""
    return all(math.hypot(p[0] - x, p[1] - y) - r - robot_radius > margin for x, y, r, *_ in obstacles)


def _record(name, start, goal, robot_radius, obstacles):
    return {
        "name": name,
        "start": [float(start[0]), float(start[1])],
        "goal": [float(goal[0]), float(goal[1])],
        "robot_radius": float(robot_radius),
        "obstacles": [[float(v) for v in ob] for ob in obstacles],
    }


def _origin_inside(rng, arena, extent, angle, what: str):
    """A uniform origin such that the local box ``extent`` = (xmin, ymin, xmax, ymax),
    turned by ``angle``, lies inside ``arena``: every generated point stays in the arena."""
    xs, ys = zip(*(_rotate(c, (0.0, 0.0), angle) for c in
                   ((extent[0], extent[1]), (extent[0], extent[3]), (extent[2], extent[1]), (extent[2], extent[3]))))
    lo = (arena[0] - min(xs), arena[1] - min(ys))
    hi = (arena[2] - max(xs), arena[3] - max(ys))
    if lo[0] > hi[0] or lo[1] > hi[1]:
        raise InputError(f"a {what} of {extent[2] - extent[0]:.3g} x {extent[3] - extent[1]:.3g} does not fit in the arena "
                         f"{list(arena)}; enlarge the arena", field="arena")
    return (float(rng.uniform(lo[0], hi[0])), float(rng.uniform(lo[1], hi[1])))


def _rotate(local, origin, angle):
    """Local (along, across) coordinates to the plane, frame at ``origin`` turned by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    a, b = local
    return (origin[0] + a * c - b * s, origin[1] + a * s + b * c)


def _disc_line(p0, p1, radius, spacing):
    """Disc centres from p0 to p1 (both included), no more than ``spacing`` apart."""
    length = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
    ratio = length / spacing if spacing > 0 else math.inf
    if not ratio <= MAX_OBSTACLES_GENERATED:  # refuse before building: a tiny radius makes millions of discs
        raise InputError(f"a wall of discs of radius {radius:.3g} over {length:.3g} needs {ratio:.3g} discs, above "
                         f"{MAX_OBSTACLES_GENERATED:,} per scene; use larger discs or a smaller scene", field="obstacle_radius")
    n = max(1, math.ceil(ratio))
    return [(p0[0] + (p1[0] - p0[0]) * j / n, p0[1] + (p1[1] - p0[1]) * j / n) for j in range(n + 1)]


def _random_clutter(rng, n, arena, radius, keep_clear, robot_radius, margin):
    obstacles = []
    xmin, ymin, xmax, ymax = arena
    for _ in range(MAX_TRIES):
        if len(obstacles) == n:
            return obstacles
        r = _uniform(rng, radius)
        x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        ob = (float(x), float(y), r)
        if all(_clear(p, [ob], robot_radius, margin) for p in keep_clear):
            obstacles.append(ob)
    raise InputError(f"could not place {n} obstacles clear of start and goal; enlarge the arena or shrink the obstacles", field="obstacles")


def _feasible(record: dict) -> bool:
    """A free path joins the scene's start and goal (the shortest-path reference)."""
    from apfjax.tangent_graph import shortest_paths

    return bool(shortest_paths(Scenarios.from_records([record], source="generator")).feasible[0])


def _draw_all(draw: Callable[[int], dict], count: int, require_feasible: bool) -> list[dict]:
    """``count`` scenes ``draw(i)``; with ``require_feasible`` an infeasible scene is drawn
    again (from the same generator stream, so the result stays deterministic for the seed)."""
    records = []
    for i in range(count):
        for _ in range(MAX_REDRAWS):
            record = draw(i)
            if not require_feasible or _feasible(record):
                break
        else:
            raise InputError(f"no feasible scene in {MAX_REDRAWS} draws for scene {i}; these arguments make the goal unreachable "
                             "(widen gaps, fewer or smaller obstacles)", field="require_feasible")
        records.append(record)
    return records


# ----------------------------------------------------------------------------- generators


def random_scenes(*, count, seed, obstacles, radius, arena, robot_radius, min_distance, margin, require_feasible=False):
    """Uniform clutter: start and goal anywhere in ``arena`` at least ``min_distance``
    apart, then ``obstacles`` discs (a count or an inclusive [lo, hi] range) of radius in
    ``radius``, each placed uniformly and kept clear of start and goal."""
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = arena

    def draw(i):
        R = _uniform(rng, robot_radius)
        for _ in range(MAX_TRIES):
            start = rng.uniform([xmin, ymin], [xmax, ymax])
            goal = rng.uniform([xmin, ymin], [xmax, ymax])
            if math.hypot(*(goal - start)) >= min_distance:
                break
        else:
            raise InputError(f"no start and goal {min_distance:g} apart fit in the arena {list(arena)}", field="min_distance")
        n = _integer(rng, obstacles)
        obs = _random_clutter(rng, n, arena, radius, (start, goal), R, margin)
        return _record(f"random-s{seed}-{i:05d}", start, goal, R, obs)

    return _draw_all(draw, count, require_feasible)


def trap_scenes(*, count, seed, width, depth, obstacle_radius, robot_radius, goal_distance, arena, margin, require_feasible=False):
    """Concave U-shaped traps of discs, the classic local minimum.

    The robot starts inside the U; the U's closed bottom lies between it and the goal, so
    the opening faces away from the goal. ``width`` is the free space between the arms,
    ``depth`` the free length from the opening to the bottom, ``goal_distance`` the free
    space between the bottom's outer surface and the goal. Orientation is random and the
    position uniform among those that keep the whole scene (discs, start, goal and the
    robot there) inside ``arena``.
    """
    rng = np.random.default_rng(seed)

    def draw(i):
        w, d = _uniform(rng, width), _uniform(rng, depth)
        r, R = _uniform(rng, obstacle_radius), _uniform(rng, robot_radius)
        g = _uniform(rng, goal_distance)
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        half = w / 2 + r  # arm centre line, across
        reach = d + 2 * r + 2 * R + g  # the goal's far side, along
        origin = _origin_inside(rng, arena, (-r, -half - r, reach, half + r), angle, "trap")
        spacing = 1.5 * r  # neighbouring discs overlap: the wall has no hole
        local = _disc_line((d + r, -half), (d + r, half), r, spacing)  # bottom
        local += _disc_line((0.0, half), (d + r, half), r, spacing)[:-1]  # arms, corners once
        local += _disc_line((0.0, -half), (d + r, -half), r, spacing)[:-1]
        obs = [(*_rotate(c, origin, angle), r) for c in local]
        start = _rotate((d / 2, 0.0), origin, angle)
        goal = _rotate((d + 2 * r + R + g, float(rng.uniform(-w / 4, w / 4))), origin, angle)
        if not (_clear(start, obs, R, margin) and _clear(goal, obs, R, margin)):
            raise InputError(f"a trap of width {w:.3g} and depth {d:.3g} cannot hold a robot of radius {R:.3g}", field="width")
        return _record(f"trap-s{seed}-{i:05d}", start, goal, R, obs)

    return _draw_all(draw, count, require_feasible)


def corridor_scenes(*, count, seed, gap, wall_length, obstacle_radius, robot_radius, distance, arena, margin, require_feasible=False):
    """A straight wall of discs across the way from start to goal, with one gap.

    ``gap`` is the free space between the surfaces of the two discs bordering it (the
    robot fits through when it exceeds ``2 * robot_radius``); the wall is
    ``wall_length`` long, centred between start and goal, which are ``distance`` apart;
    the whole scene lies inside ``arena`` (orientation random, position uniform).
    """
    rng = np.random.default_rng(seed)

    def draw(i):
        w = _uniform(rng, gap)
        r, R = _uniform(rng, obstacle_radius), _uniform(rng, robot_radius)
        L = _uniform(rng, wall_length)
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        side = max(distance / 2 + R, r)
        origin = _origin_inside(rng, arena, (-side, -L / 2 - r, side, L / 2 + r), angle, "corridor")
        spacing = 1.5 * r
        room = max(L / 2 - w / 2 - 2 * r, 0.0)
        centre = float(rng.uniform(-room, room))  # gap centre along the wall
        lo_edge, hi_edge = centre - w / 2 - r, centre + w / 2 + r  # centres of the bordering discs
        if lo_edge < -L / 2 or hi_edge > L / 2:
            raise InputError(f"a wall of length {L:.3g} cannot hold a gap of {w:.3g} between discs of radius {r:.3g}", field="wall_length")
        local = _disc_line((0.0, -L / 2), (0.0, lo_edge), r, spacing)
        local += _disc_line((0.0, hi_edge), (0.0, L / 2), r, spacing)
        obs = [(*_rotate(c, origin, angle), r) for c in local]
        across = float(rng.uniform(-L / 4, L / 4))
        start = _rotate((-distance / 2, across), origin, angle)
        goal = _rotate((distance / 2, float(rng.uniform(-L / 4, L / 4))), origin, angle)
        if not (_clear(start, obs, R, margin) and _clear(goal, obs, R, margin)):
            raise InputError(f"start or goal {distance:g} apart touches the wall; increase distance", field="distance")
        return _record(f"corridor-s{seed}-{i:05d}", start, goal, R, obs)

    return _draw_all(draw, count, require_feasible)


def goal_near_obstacle_scenes(*, count, seed, clearance, obstacle_radius, robot_radius, distance, influence, obstacles, radius, arena, margin,
                              require_feasible=False):
    """The goal inside an obstacle's field (goals non-reachable with obstacles nearby).

    One obstacle lies beyond the goal, within 90 degrees of the direction of approach,
    its surface ``clearance`` (beyond the robot radius) from the goal; its ``influence``
    may widen its field as in the paper's case 3. ``obstacles`` more random discs
    clutter the ``arena``.
    """
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = arena

    def draw(i):
        R, r = _uniform(rng, robot_radius), _uniform(rng, obstacle_radius)
        c, s = _uniform(rng, clearance), _uniform(rng, influence)
        approach = float(rng.uniform(0.0, 2.0 * math.pi))
        behind = approach + float(rng.uniform(-math.pi / 2, math.pi / 2))
        goal = (float(rng.uniform(xmin, xmax)), float(rng.uniform(ymin, ymax)))
        start = (goal[0] - distance * math.cos(approach), goal[1] - distance * math.sin(approach))
        near = (goal[0] + (R + r + c) * math.cos(behind), goal[1] + (R + r + c) * math.sin(behind), r, s)
        if not _clear(start, [near], R, margin):
            raise InputError("start touches the obstacle near the goal; increase distance", field="distance")
        clutter = _random_clutter(rng, _integer(rng, obstacles), arena, radius, (start, goal), R, margin)
        return _record(f"goal_near_obstacle-s{seed}-{i:05d}", start, goal, R, [near, *clutter])

    return _draw_all(draw, count, require_feasible)


def paper_scenes():
    return paper_cases().to_records()


def barn_scenes(*, worlds, robot_radius):
    """The BARN benchmark worlds ``worlds`` (:mod:`apfjax.worlds.barn`), robot radius
    ``robot_radius``, each with its reference path length. A robot too large for a
    world's start or goal is refused naming ``robot_radius`` and the world."""
    for i in worlds:
        fits = barn.largest_robot(i)
        if not robot_radius < fits:
            raise InputError(f"a robot of radius {robot_radius:g} touches an obstacle at the start or goal of barn-{i}; "
                             f"it must be below {fits:.4g} there", field="robot_radius")
    return barn.records(worlds, robot_radius)


# ----------------------------------------------------------------------------- registry


@dataclasses.dataclass(frozen=True)
class Arg:
    """One generator argument. kind: "bool", "int", "count", "float", "range" ([lo, hi]
    floats; a number means lo = hi), "irange" (the same, integers), "box" ([xmin, ymin, xmax, ymax])."""

    kind: str
    default: Any
    minimum: float = 0.0
    help: str = ""
    maximum: float = math.inf
    positive: bool = False  # the minimum is exclusive (a disc radius of 0 makes a wall of infinitely many discs)
    many: bool = False  # kind "int" only: a list of distinct integers (one integer is a list of one; "all": minimum to maximum)


@dataclasses.dataclass(frozen=True)
class Generator:
    function: Callable[..., list]
    args: dict
    help: str


_ARENA = Arg("box", [0.0, 0.0, 20.0, 20.0], help="xmin ymin xmax ymax")
_MARGIN = Arg("float", 0.1, help="free space kept around start and goal")
_COUNT = Arg("count", 100, minimum=1, maximum=MAX_SCENARIOS_GENERATED, help="scenarios to generate")
_SEED = Arg("int", 0, help="random seed (>= 0)")
_ROBOT = Arg("range", [0.5, 0.5], help="robot radius (a number or [lo, hi])")
_WALL_RADIUS = Arg("range", [0.4, 0.4], positive=True, help="wall disc radius")
_FEASIBLE = Arg("bool", False, help="redraw each scene until a free path joins start and goal")

GENERATORS: dict[str, Generator] = {
    "paper": Generator(paper_scenes, {}, "the three cases of the paper"),
    "random": Generator(
        random_scenes,
        {
            "count": _COUNT, "seed": _SEED,
            "obstacles": Arg("irange", [10, 10], maximum=MAX_OBSTACLES_GENERATED, help="obstacles per scenario (a count or [lo, hi])"),
            "radius": Arg("range", [0.3, 1.0], positive=True, help="obstacle radius range"),
            "arena": _ARENA, "robot_radius": _ROBOT,
            "min_distance": Arg("float", 10.0, help="least start-goal distance"),
            "margin": _MARGIN, "require_feasible": _FEASIBLE,
        },
        "uniform random clutter",
    ),
    "trap": Generator(
        trap_scenes,
        {
            "count": _COUNT, "seed": _SEED,
            "width": Arg("range", [2.0, 4.0], help="free width between the arms"),
            "depth": Arg("range", [2.0, 4.0], help="free depth from opening to bottom"),
            "obstacle_radius": _WALL_RADIUS,
            "robot_radius": _ROBOT,
            "goal_distance": Arg("range", [1.0, 4.0], help="free space from the bottom to the goal"),
            "arena": _ARENA, "margin": _MARGIN, "require_feasible": _FEASIBLE,
        },
        "U-shaped traps opening away from the goal",
    ),
    "corridor": Generator(
        corridor_scenes,
        {
            "count": _COUNT, "seed": _SEED,
            "gap": Arg("range", [1.2, 2.5], help="free width of the gap"),
            "wall_length": Arg("range", [12.0, 12.0], help="wall length"),
            "obstacle_radius": _WALL_RADIUS,
            "robot_radius": _ROBOT,
            "distance": Arg("float", 12.0, help="start-goal distance across the wall"),
            "arena": _ARENA, "margin": _MARGIN, "require_feasible": _FEASIBLE,
        },
        "a wall of discs with one gap (the narrow passage)",
    ),
    "goal_near_obstacle": Generator(
        goal_near_obstacle_scenes,
        {
            "count": _COUNT, "seed": _SEED,
            "clearance": Arg("range", [0.1, 1.0], help="free space between goal robot and obstacle"),
            "obstacle_radius": Arg("range", [0.5, 1.0], positive=True, help="radius of the obstacle near the goal"),
            "robot_radius": _ROBOT,
            "distance": Arg("float", 10.0, help="start-goal distance"),
            "influence": Arg("range", [1.0, 1.5], positive=True, help="influence multiplier of the near obstacle"),
            "obstacles": Arg("irange", [0, 3], maximum=MAX_OBSTACLES_GENERATED, help="extra random obstacles"),
            "radius": Arg("range", [0.3, 1.0], positive=True, help="extra obstacle radius range"),
            "arena": _ARENA, "margin": _MARGIN, "require_feasible": _FEASIBLE,
        },
        "goals inside an obstacle's field",
    ),
    "barn": Generator(
        barn_scenes,
        {
            "worlds": Arg("int", "all", maximum=barn.WORLDS - 1, many=True, help="BARN world indices 0 to 299 (a list, or all)"),
            "robot_radius": Arg("float", barn.ROBOT_RADIUS, positive=True, help="robot radius (the Jackal's circumscribed disc)"),
        },
        "the 300 BARN benchmark worlds (shipped with apfjax; no seed)",
    ),
}


def check_args(name: str, given: dict) -> dict:
    """Validate ``given`` against generator ``name``; return every argument, defaults filled.

    Raises :class:`InputError` with ``field`` set to the offending key.
    """
    if name not in GENERATORS:
        raise InputError(f"unknown generator {name!r}; one of {sorted(GENERATORS)}", field="generator")
    spec = GENERATORS[name].args
    unknown = sorted(set(given) - set(spec))
    if unknown:
        raise InputError(f"unknown argument of generator {name!r} (it takes {sorted(spec) or 'none'})", field=unknown[0])
    out = {}
    for key, arg in spec.items():
        value = given.get(key, arg.default)
        out[key] = _convert(key, arg, value)
    return out


def _convert(key: str, arg: Arg, value: Any):
    def bad(why):
        return InputError(why, field=key)

    def in_range(v, shown):
        if v < arg.minimum or (arg.positive and v <= arg.minimum):
            raise bad(f"must be {'>' if arg.positive else '>='} {arg.minimum:g}, got {shown}")
        if v > arg.maximum:
            raise bad(f"must be <= {int(arg.maximum):,}, got {shown}")

    if arg.many:
        return _convert_many(key, arg, value)
    if arg.kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise bad(f"must be true or false, got {short(value)}")
        return bool(value)
    if arg.kind in ("int", "count"):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise bad(f"must be an integer, got {short(value)}")
        in_range(value, short(value))
        return int(value)
    if arg.kind == "float":
        number = finite_float(value)
        if number is None:
            raise bad(f"must be a finite number, got {short(value)}")
        in_range(number, f"{number:g}")
        return number
    if arg.kind in ("range", "irange"):
        pair = [value, value] if isinstance(value, numbers.Real) else value
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise bad(f"must be a number or [lo, hi], got {short(value)}")
        numbers_ = [finite_float(v) for v in pair]
        if any(v is None for v in numbers_):
            raise bad(f"must be finite numbers, got {short(value)}")
        if arg.kind == "irange":
            if not all(v.is_integer() for v in numbers_):
                raise bad(f"must be integers, got {short(value)}")
            lo, hi = (int(v) for v in numbers_)
        else:
            lo, hi = numbers_
        if lo > hi:
            raise bad(f"range is reversed: [{lo:g}, {hi:g}]")
        in_range(lo, f"{lo:g}")
        in_range(hi, f"{hi:g}")
        return [lo, hi]
    if arg.kind == "box":
        if not isinstance(value, (list, tuple)) or len(value) != 4 or any(finite_float(v) is None for v in value):
            raise bad(f"must be [xmin, ymin, xmax, ymax] of finite numbers, got {short(value)}")
        xmin, ymin, xmax, ymax = (float(v) for v in value)
        if xmin >= xmax or ymin >= ymax:
            raise bad(f"is empty or reversed: {short(list(value))}")
        return [xmin, ymin, xmax, ymax]
    raise AssertionError(arg.kind)


def _convert_many(key: str, arg: Arg, value: Any) -> list[int]:
    """A list of distinct integers in [minimum, maximum] (``"all"``: every one of them)."""
    lo, hi = int(arg.minimum), int(arg.maximum)
    if isinstance(value, str) and value == "all":
        return list(range(lo, hi + 1))
    items = [value] if isinstance(value, (int, np.integer)) and not isinstance(value, bool) else value
    if not isinstance(items, (list, tuple)) or not items:
        raise InputError(f"must be an integer {lo} to {hi}, a list of them or 'all', got {short(value)}", field=key)
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise InputError(f"must be integers {lo} to {hi}, got {short(v)}", field=key)
        if not lo <= v <= hi:
            raise InputError(f"must be integers {lo} to {hi}, got {int(v)}", field=key)
        if int(v) in out:
            raise InputError(f"holds {int(v)} twice", field=key)
        out.append(int(v))
    return out


def generate(name: str, args: dict | None = None, *, source: str = "generator", capacity: int | None = None) -> Scenarios:
    """Scenarios from generator ``name`` with ``args`` (validated; defaults filled)."""
    try:
        full = check_args(name, dict(args or {}))
        records = GENERATORS[name].function(**full)
    except InputError as exc:
        raise exc.located(source) from None
    return Scenarios.from_records(records, source=f"{source} ({name})", capacity=capacity)
