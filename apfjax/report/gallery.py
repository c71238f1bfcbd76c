"""The failure gallery: small drawings of failed runs, taken from the runs the recording
(``trajectories.rrd``) logs.

:func:`read_recording` reads the logged runs and their scenes back from a recording
(:mod:`apfjax.recording` writes them), checking each run against the results table: its
scenario, outcome and steps must be those of ``results.parquet`` and its path must have
``steps + 1`` points. :func:`pick` chooses what the gallery shows and :func:`svg` draws
one run as an inline SVG (obstacles, start, goal and its tolerance circle, the path, and
the shortest free path when the scene has one).
"""

from __future__ import annotations

import dataclasses
import html
import itertools
import re

import numpy as np

from apfjax.errors import InputError
from apfjax.metrics import REACHED, STATUS_NAMES
from apfjax.recording import OUTCOME_COLORS, SHORTEST_PATH_COLOR

SETTINGS = 6  # the settings (grid points) with the most failures shown
PER_SETTING = 8  # failed runs drawn per setting at most
SIZE = 200  # pixels: each drawing's width and height
_LABEL = re.compile(r"(?=#(\d+): )")  # every place a "#INDEX: " starts (they may overlap)


@dataclasses.dataclass
class Scene:
    """One logged scenario. obstacles: (M, 3) x, y, radius; start, goal: (2,)."""

    obstacles: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    tolerance: float
    robot_radius: float
    shortest: np.ndarray | None  # (P, 2) the shortest free path, None when there is none


@dataclasses.dataclass
class LoggedRun:
    """One logged run: path (steps + 1, 2)."""

    grid_index: int
    scenario_index: int
    status: str
    path: np.ndarray
    differs: bool = False  # a float32 replay that came out otherwise than the table (its label says so)


def _cells(batch, name):
    return batch.column(name).to_pylist() if name in batch.schema.names else []


class Recording:
    """The logged runs and scenes of recording ``path``, decoded on demand (a sweep's
    recording holds thousands of paths; the gallery draws a few dozen). names: (S,)
    scenario names by index. InputError (naming the file) for a file the Rerun SDK cannot
    read, a path whose label names no scenario, or a logged scenario without its scene."""

    def __init__(self, path, names: list):
        from rerun.chunk import RrdReader

        self.source = str(path)
        self.names = names
        try:
            chunks = list(RrdReader(self.source).store().stream())
        except Exception as exc:  # noqa: BLE001 (the SDK raises its own types for a damaged file)
            raise InputError(f"cannot be read as a Rerun recording ({str(exc).splitlines()[0][:200]})", source=self.source) from None
        self._parts: dict = {}
        for chunk in chunks:
            if re.fullmatch(r"/grid/g\d+/paths|/scenes/s\d+(/shortest_path|/obstacles)?", chunk.entity_path):
                self._parts.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
        self._scenes: dict = {}

    def runs_of(self, g: int) -> list:
        """[LoggedRun] of grid point ``g`` (empty: none logged), in the recording's order."""
        runs = []
        for b in self._parts.get(f"/grid/g{g:06d}/paths", []):
            for strips, labels in zip(_cells(b, "LineStrips2D:strips"), _cells(b, "LineStrips2D:labels")):
                for strip, label in zip(strips or [], labels or []):
                    s, status = _scenario_of(label, self.names, self.source)
                    runs.append(LoggedRun(g, s, status, np.asarray(strip, dtype=np.float64).reshape(-1, 2),
                                          "[replay differs from the table" in label))
        return runs

    def scene(self, s: int) -> Scene:
        """Scenario ``s`` as the recording logged it."""
        if s in self._scenes:
            return self._scenes[s]
        entity = f"/scenes/s{s:06d}"
        batches = self._parts.get(entity, [])
        rings = [c for b in batches for c in _cells(b, "LineStrips2D:strips") if c]
        points = [c for b in batches for c in _cells(b, "Points2D:positions") if c]
        radii = [c for b in batches for c in _cells(b, "Points2D:radii") if c]
        obstacles = self._parts.get(f"{entity}/obstacles", [])
        centres = [c for b in obstacles for c in _cells(b, "Points2D:positions") if c is not None]
        sizes = [c for b in obstacles for c in _cells(b, "Points2D:radii") if c is not None]
        if (not (rings and points and radii and centres and sizes) or len(points[0]) != 2 or len(centres[0]) != len(sizes[0])
                or len(rings[0][0]) < 3):
            raise InputError(f"logs runs of scenario {s} without its scene (entities {entity} and {entity}/obstacles)",
                             source=self.source)
        c, r = np.asarray(centres[0], float).reshape(-1, 2), np.asarray(sizes[0], float).reshape(-1)
        goal = np.asarray(points[0][1], float)
        tolerance = float(np.hypot(*(np.asarray(rings[0][0][0], float) - goal)))  # the ring's first vertex
        shortest = None
        for b in self._parts.get(f"{entity}/shortest_path", []):
            strips = [x for x in _cells(b, "LineStrips2D:strips") if x]
            if strips:
                shortest = np.asarray(strips[0][0], float).reshape(-1, 2)
        self._scenes[s] = Scene(np.c_[c, r], np.asarray(points[0][0], float), goal, tolerance, float(radii[0][0]), shortest)
        return self._scenes[s]


def _scenario_of(label: str, names: list, source: str) -> tuple[int, str]:
    """(scenario index, status) of a path's label ``NAME #INDEX: STATUS (...)``: the match
    whose name is the scenario's (a name may itself hold ``#1: reached``)."""
    for m in _LABEL.finditer(label or ""):
        s = int(m.group(1))
        prefix = f"{names[s]} #{s}: " if s < len(names) else None
        if prefix and label.startswith(prefix):
            status = label[len(prefix):].split(" ", 1)[0]
            if status in STATUS_NAMES:
                return s, status
    raise InputError(f"holds a path labelled {label[:80]!r}, which names no scenario of results.parquet", source=source)


def pick(failures: list, runs_of, settings: int = SETTINGS, per_setting: int = PER_SETTING) -> tuple[list, dict]:
    """What the gallery shows: ([(grid index, [LoggedRun])], {(grid index, scenario index):
    LoggedRun} of every run decoded on the way) for the ``settings`` grid points with the
    most failures (``failures``: [(grid index, failed runs)], most first) that have failed
    runs logged (``runs_of(g)``: the logged runs of g), each with at most ``per_setting``
    of them: collided and timed-out runs taken in turn (so that both show when both
    occur), each kind by scenario index. A grid point whose drawings would repeat those of
    one already chosen (the same scenarios, outcomes and steps) is passed over for the next.
    A float32 replay that came out otherwise than the table is not drawn."""
    out, seen, shown = [], {}, set()
    for g, _ in failures:
        logged = runs_of(g)
        seen.update({(r.grid_index, r.scenario_index): r for r in logged})
        kinds = [sorted((r for r in logged if r.status == kind and not r.differs), key=lambda r: r.scenario_index)
                 for kind in ("collided", "timeout")]
        runs = [r for pair in itertools.zip_longest(*kinds) for r in pair if r is not None][:per_setting]
        signature = tuple((r.scenario_index, r.status, len(r.path)) for r in runs)
        if runs and signature not in shown:
            out.append((g, runs))
            shown.add(signature)
        if len(out) == settings:
            break
    return out, seen


def _points(xy: np.ndarray, quantum: float) -> str:
    """``x,y x,y ...`` rounded to ``quantum`` (consecutive repeats dropped: an oscillating
    robot revisits the same places)."""
    q = np.round(np.asarray(xy, float) / quantum).astype(np.int64)
    keep = np.r_[True, np.any(np.diff(q, axis=0) != 0, axis=1)] if len(q) else np.zeros(0, bool)
    digits = max(0, int(-np.floor(np.log10(quantum))))
    return " ".join(f"{x * quantum:.{digits}f},{y * quantum:.{digits}f}" for x, y in q[keep])


def _rgb(color) -> str:
    return "rgb({},{},{})".format(*color)


def svg(scene: Scene, run: LoggedRun, title: str) -> str:
    """One drawing, SIZE x SIZE pixels, y up; ``title`` is its tooltip."""
    ob = scene.obstacles
    xs = [ob[:, 0] - ob[:, 2], ob[:, 0] + ob[:, 2], run.path[:, 0], [scene.start[0], scene.goal[0]]]
    ys = [ob[:, 1] - ob[:, 2], ob[:, 1] + ob[:, 2], run.path[:, 1], [scene.start[1], scene.goal[1]]]
    lo = np.array([min(np.min(v) for v in xs if len(v)), min(np.min(v) for v in ys if len(v))]) - scene.robot_radius
    hi = np.array([max(np.max(v) for v in xs if len(v)), max(np.max(v) for v in ys if len(v))]) + scene.robot_radius
    span = float(max(hi - lo)) * 1.04 or 1.0
    centre = (lo + hi) / 2
    x0, y0 = centre[0] - span / 2, centre[1] - span / 2
    quantum = 10.0 ** np.floor(np.log10(span / 1000))
    stroke = span / SIZE  # one pixel
    code = STATUS_NAMES.index(run.status)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{SIZE}" height="{SIZE}" viewBox="{x0:.6g} {-(y0 + span):.6g} {span:.6g} {span:.6g}" '
             f'role="img" class="drawing"><title>{html.escape(title)}</title><g transform="scale(1,-1)">',
             f'<rect x="{x0:.6g}" y="{y0:.6g}" width="{span:.6g}" height="{span:.6g}" fill="#fafafa"/>']
    parts += [f'<circle cx="{x:.6g}" cy="{y:.6g}" r="{r:.6g}" fill="#9a9a9a"/>' for x, y, r in ob]
    parts.append(f'<circle cx="{scene.goal[0]:.6g}" cy="{scene.goal[1]:.6g}" r="{scene.tolerance:.6g}" fill="none" '
                 f'stroke="{_rgb(OUTCOME_COLORS[REACHED])}" stroke-width="{stroke:.3g}"/>')
    if scene.shortest is not None:
        parts.append(f'<polyline class="shortest" points="{_points(scene.shortest, quantum)}" fill="none" stroke="{_rgb(SHORTEST_PATH_COLOR)}" '
                     f'stroke-width="{1.2 * stroke:.3g}" stroke-dasharray="{4 * stroke:.3g} {3 * stroke:.3g}"/>')
    parts.append(f'<polyline class="path" points="{_points(run.path, quantum)}" fill="none" stroke="{_rgb(OUTCOME_COLORS[code])}" '
                 f'stroke-width="{1.6 * stroke:.3g}" stroke-linejoin="round"/>')
    end = run.path[-1]
    parts.append(f'<circle cx="{end[0]:.6g}" cy="{end[1]:.6g}" r="{scene.robot_radius:.6g}" fill="none" '
                 f'stroke="{_rgb(OUTCOME_COLORS[code])}" stroke-width="{stroke:.3g}"/>')
    parts.append(f'<circle cx="{scene.start[0]:.6g}" cy="{scene.start[1]:.6g}" r="{scene.robot_radius:.6g}" fill="rgb(40,90,220)" fill-opacity="0.35" '
                 f'stroke="rgb(40,90,220)" stroke-width="{stroke:.3g}"/>')
    parts.append(f'<circle cx="{scene.goal[0]:.6g}" cy="{scene.goal[1]:.6g}" r="{3 * stroke:.3g}" fill="{_rgb(OUTCOME_COLORS[REACHED])}"/>')
    parts.append("</g></svg>")
    return "".join(parts)
