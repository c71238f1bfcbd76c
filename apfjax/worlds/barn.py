"""The 300 static worlds of BARN, the Benchmark for Autonomous Robot Navigation.

BARN (Perille et al., "Benchmarking Metric Ground Navigation", 2020; the GitHub repository
Daffan/the-barn-challenge, MIT licence, ``LICENSE-BARN.txt`` beside this module) is a set
of disc worlds: every obstacle is a cylinder of radius 0.075 on a grid of pitch 0.15,
walls included. The challenge's robot starts at :data:`START` and drives to :data:`GOAL`;
each world has a reference path, whose length sets the challenge's score.

The worlds are read from ``barn.npz``, a package file (made by
:mod:`apfjax.worlds.make_barn` from the repository's ``world_N.world`` and
``path_files/path_N.npy``), so they work offline and from an installed wheel.
"""

from __future__ import annotations

import functools
import io
import math
from collections.abc import Iterable
from importlib import resources
from typing import Any

import numpy as np

from apfjax.errors import InputError, short

WORLDS = 300
START = (-2.25, 3.0)  # the challenge's run.py: INIT_POSITION = [-2.25, 3, 1.57] for the static worlds
GOAL = (-2.25, 13.0)  # run.py: GOAL_POSITION = [0, 10], relative to the start
# The Jackal's footprint 0.42 x 0.33 (costmap_common_params.yaml) has the circumscribed radius
# hypot(0.21, 0.165) = 0.26707, 0.267 to three decimals.
ROBOT_RADIUS = 0.267
OBSTACLE_RADIUS = 0.075
SOURCE_REPOSITORY = "Daffan/the-barn-challenge"  # on GitHub
SOURCE_COMMIT = "bf5a226f6088ec96bf0d2dbee3253a8ea6119b83"  # the commit barn.npz was made from
DATA_FILE = "barn.npz"


@functools.lru_cache(maxsize=1)
def _data() -> dict[str, np.ndarray]:
    """barn.npz's arrays, read once through importlib.resources (read-only)."""
    raw = resources.files("apfjax.worlds").joinpath(DATA_FILE).read_bytes()
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
        out = {name: npz[name] for name in npz.files}
    for array in out.values():
        array.setflags(write=False)
    return out


def source() -> dict[str, str]:
    """Where the data came from: ``{"repository", "commit", "files"}``, as barn.npz records it."""
    d = _data()
    return {"repository": str(d["source_repository"]), "commit": str(d["source_commit"]), "files": str(d["source_files"])}


def _index(value: Any, field: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputError(f"world indices must be integers 0 to {WORLDS - 1}, got {short(value)}", field=field)
    if not 0 <= value < WORLDS:
        raise InputError(f"world indices must be 0 to {WORLDS - 1}, got {int(value)}", field=field)
    return int(value)


def _obstacles(i: int) -> np.ndarray:
    d = _data()
    a, b = d["obstacle_start"][i], d["obstacle_start"][i + 1]
    out = np.empty((b - a, 3))
    out[:, :2] = (75 * d["obstacle_units"][a:b].astype(np.int64)) / 1000  # exactly the poses' six-decimal values (make_barn)
    out[:, 2] = d["obstacle_radius"][a:b]
    return out


def world(i: int) -> dict:
    """World ``i`` (0 to 299): ``{"name": "barn-i", "index": i, "obstacles": (n, 3) float64
    [x, y, r] in the file's order, "path": (m, 2) float64 the reference path from START to
    GOAL (as the challenge's run.py converts it), "path_length": its length}``.
    Raises :class:`InputError` (field ``world``) for anything but an integer 0 to 299."""
    i = _index(i, "world")
    d = _data()
    a, b = d["path_start"][i], d["path_start"][i + 1]
    return {"name": f"barn-{i}", "index": i, "obstacles": _obstacles(i), "path": np.array(d["path"][a:b]),
            "path_length": float(d["path_length"][i])}


def check_worlds(worlds: Iterable[int] | None, field: str = "worlds") -> list[int]:
    """``worlds`` (integers 0 to 299, each once; None: all 300) as a list of ints, else
    :class:`InputError` naming ``field``."""
    if worlds is None:
        return list(range(WORLDS))
    if isinstance(worlds, np.ndarray):
        worlds = worlds.tolist() if worlds.ndim == 1 and worlds.dtype.kind in "iu" else [worlds]
    if isinstance(worlds, (str, bytes, dict)) or not isinstance(worlds, Iterable):
        raise InputError(f"must be a list of world indices 0 to {WORLDS - 1}, got {short(worlds)}", field=field)
    out = [_index(v, field) for v in worlds]
    if not out:
        raise InputError("holds no world indices", field=field)
    seen = set()
    for v in out:
        if v in seen:
            raise InputError(f"names world {v} twice", field=field)
        seen.add(v)
    return out


def check_robot_radius(robot_radius: Any, field: str = "robot_radius") -> float:
    """``robot_radius`` as a float if it is a finite number > 0, else :class:`InputError`."""
    if isinstance(robot_radius, (bool, np.bool_)) or not isinstance(robot_radius, (int, float, np.integer, np.floating)):
        raise InputError(f"must be a number, got {short(robot_radius)}", field=field)
    value = float(robot_radius)
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"must be a finite number > 0, got {short(robot_radius)}", field=field)
    return value


def records(worlds: Iterable[int] | None = None, robot_radius: float = ROBOT_RADIUS) -> list[dict]:
    """BARN worlds as scenario-file records (:meth:`apfjax.Scenarios.from_records`):
    ``{"name": "barn-N", "start": START, "goal": GOAL, "robot_radius": R, "obstacles":
    [[x, y, r], ...], "reference_path_length": L}``, one per world of ``worlds`` (default all
    300, in the order given).

    Raises :class:`InputError` naming ``worlds`` or ``robot_radius``. A robot too large for
    the start or the goal is left to the scenario checks, which refuse it naming the world.
    """
    indices = check_worlds(worlds)
    radius = check_robot_radius(robot_radius)
    d = _data()
    return [{"name": f"barn-{i}", "start": list(START), "goal": list(GOAL), "robot_radius": radius,
             "obstacles": _obstacles(i).tolist(), "reference_path_length": float(d["path_length"][i])} for i in indices]


def largest_robot(i: int) -> float:
    """The clearance of world ``i``'s start and goal: the robot radius above which one of
    them touches an obstacle (the scenario checks refuse a robot radius >= it)."""
    obstacles = _obstacles(_index(i, "world"))
    return float(min((np.hypot(p[0] - obstacles[:, 0], p[1] - obstacles[:, 1]) - obstacles[:, 2]).min() for p in (START, GOAL)))
