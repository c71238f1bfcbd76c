"""Rerun recordings (``trajectories.rrd``) of plans and sweeps.

What a recording holds (entity paths):

* ``scenes/sNNNNNN``: one scenario, static: the goal's tolerance circle (``goal_ratio *
  lam``, a closed line strip), start and goal points labelled with the scenario name. Each logged scene, with
  the runs on it, is drawn on a tile of a contact sheet of its own (shifted so that no two
  scenes overlap; the shift is in the start's and goal's labels).
* ``scenes/sNNNNNN/obstacles``: its obstacles as filled discs of their true radii (points
  of that radius: a world of hundreds of cylinders draws as fast as a few), under the paths.
* ``scenes/sNNNNNN/frame``: the tile's frame, coloured by the worst outcome of the
  scene's logged runs and labelled with its name and the outcomes (the labels show on a
  sheet of up to :data:`SHOWN_LABELS` tiles; on a larger one, on hover).
* ``scenes/sNNNNNN/shortest_path``: the scenario's shortest free path (the reference,
  :mod:`apfjax.tangent_graph`) as a thin line of its own colour, labelled with its
  length; an entity of its own, so the viewer can hide it.
* ``grid/gNNNNNN/paths``: every logged run of grid point ``NNNNNN`` as one batch of
  line strips, coloured by outcome (class ids of the ``/`` annotation context:
  reached, collided, timeout) and labelled ``name #index: status``.
* ``grid/gNNNNNN/robot``: the robots of those runs along the ``step`` timeline
  (``send_columns``, one column per step, not one call per step).
* ``grid/gNNNNNN/w2``: w2cur of those runs over ``step``, one series per run.
* ``grid/index``: a table of the grid points' parameters; ``legend``: the colours.
* ``heatmaps/NAME``: the sweep's success-rate heatmaps (PNG).
* ``potential/sNNNNNN/image`` and ``/surface`` (plans only): the total potential over
  the arena at the start's w2, as an image and a 3-D surface.

A default blueprint (:meth:`Recorder.blueprint`) opens on the contact sheet, beside the
w2 series, the heatmaps side by side and the legend. Rerun's 2D views point y down, so the
viewer shows the sheet mirrored top to bottom (the positions logged are the scenes' own,
plus the tile's shift; a transform that mirrors y back makes the web viewer 0.41 draw the
entities displaced from one another, so none is logged).
Recording is headless: nothing is spawned or served; the file is written with a
``RecordingStream`` and ``save``, then ``disconnect``ed. Writing goes to a temporary
name and is renamed at the end, so a reader never sees half a recording.
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path
from typing import Callable

import numpy as np

from apfjax import files
from apfjax.errors import OutputError
from apfjax.files import arrow_source
from apfjax.metrics import COLLIDED, REACHED, STATUS_NAMES, TIMEOUT
from apfjax.params import Params
from apfjax.scenarios import ScenarioBatch, Scenarios

OUTCOME_COLORS = {REACHED: (46, 160, 67), COLLIDED: (220, 50, 47), TIMEOUT: (255, 153, 0)}
SHORTEST_PATH_COLOR = (150, 80, 210)
FAILURE_FIRST = {COLLIDED: 0, TIMEOUT: 1, REACHED: 2}  # order in which runs are picked
POTENTIAL_PICTURES = 16  # plans: potential pictures for at most this many scenarios
POTENTIAL_RESOLUTION = 128
RING_SEGMENTS = 48  # the goal's tolerance circle as a polygon of this many sides
SHOWN_LABELS = 25  # a contact sheet of more tiles shows its frames' labels on hover only (they would overlap)
OBSTACLE_DRAW_ORDER = 5.0  # below the frames (10), paths (20) and robots (30)
TILE_GAP = 0.25  # the contact sheet's gap between tiles, as a share of the larger tile side
# The views' entity queries (Rerun's query expressions: a path, or a path ending in "/**" for
# its whole subtree; no other wildcard). The scene view draws scenes, paths and robots (the
# w2 series and the grid index table are not 2D data: it leaves them out by itself).
SCENE_CONTENTS = ("+ /scenes/**", "+ /grid/**")
W2_CONTENTS = ("+ /grid/**",)
HEATMAP_GRID = 16  # heatmaps shown side by side in one grid view; more go in tabs of this many


RERUN_OFF_MESSAGE = ("RERUN=off is set in the environment, which disables the Rerun SDK: trajectories.rrd is not "
                     "written (unset RERUN to record)")


def rerun_disabled() -> bool:
    """True when ``RERUN`` in the environment switches the SDK off (it then logs nothing)."""
    return os.environ.get("RERUN", "").strip().lower() in ("off", "0", "false", "no")


def select_runs(grid_index: np.ndarray, scenario_index: np.ndarray, status: np.ndarray, per_point) -> np.ndarray:
    """Row indices of the runs to log: at most ``per_point`` per grid point (``"all"``:
    every run), failures first (collided, then timeout, then reached), then by
    scenario index. Returned sorted by (grid index, scenario index)."""
    if per_point == "none" or per_point == 0:
        return np.zeros(0, dtype=np.int64)
    priority = np.vectorize(FAILURE_FIRST.get)(status) if len(status) else status
    order = np.lexsort((scenario_index, priority, grid_index))
    if per_point == "all":
        chosen = order
    else:
        g = grid_index[order]
        first = np.r_[0, np.flatnonzero(np.diff(g)) + 1]
        rank = np.arange(len(g)) - np.repeat(first, np.diff(np.r_[first, len(g)]))
        chosen = order[rank < int(per_point)]
    return chosen[np.lexsort((scenario_index[chosen], grid_index[chosen]))]


def scene_box(scenarios: Scenarios, index: int, tolerance: float = 0.0, paths=()) -> np.ndarray:
    """(2, 2) float64 ``[[xmin, ymin], [xmax, ymax]]`` of what is drawn of scenario
    ``index``: its present obstacles (grown by the robot's radius, where a path around
    them runs), its start and goal (with the robot's radius, and the goal's tolerance),
    and the points of ``paths`` (arrays (n, 2): its runs' positions, its shortest path),
    each grown by the robot's radius."""
    m = scenarios.obstacle_mask[index]
    R = float(scenarios.robot_radius[index])
    xy = np.asarray(scenarios.obstacle_xy[index][m], np.float64)
    r = np.asarray(scenarios.obstacle_radius[index][m], np.float64) + R
    points = [np.vstack([scenarios.start[index], scenarios.goal[index]]).astype(np.float64)]
    points += [np.asarray(q, np.float64).reshape(-1, 2) for q in paths]
    points = np.vstack(points)
    pad = max(R, tolerance)
    lo = np.vstack([xy - r[:, None], points - pad]).min(axis=0)
    hi = np.vstack([xy + r[:, None], points + pad]).max(axis=0)
    return np.stack([lo, hi])


def contact_sheet(boxes: list[np.ndarray], gap: float = TILE_GAP) -> tuple[np.ndarray, np.ndarray]:
    """Tiles for ``n`` scenes of bounding boxes ``boxes`` ((2, 2) each, :func:`scene_box`),
    laid out row by row, ``ceil(sqrt(n))`` to a row, the first row on top, every tile the
    size of the largest box plus a gap (twice that between rows, where the labels go): ``(offsets (n, 2), frames (n, 2, 2))``, the shift
    that puts each scene in its tile (whole units, so that a shifted coordinate tells its
    original exactly: subtract the shift) and the tile's frame ``[[xmin, ymin], [xmax,
    ymax]]`` in the shifted coordinates. Each frame holds its shifted box; no two overlap."""
    n = len(boxes)
    if n == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2))
    sizes = np.array([b[1] - b[0] for b in boxes])
    w, h = sizes.max(axis=0)
    pad = gap * max(w, h, 1.0)
    # whole units: the centres, and so the shifts, are whole; rows twice the gap apart, for
    # the frame's label under each tile
    pitch = np.ceil(np.array([w, h]) + 1.0 + np.array([pad, 2 * pad]))
    cols = int(np.ceil(np.sqrt(n)))
    k = np.arange(n)
    centres = np.stack([(k % cols) * pitch[0], -(k // cols) * pitch[1]], axis=1)
    offsets = centres - np.round(np.array([(b[0] + b[1]) / 2 for b in boxes]))
    half = np.array([w, h]) / 2 + 0.5 + pad / 4  # the box, its centre rounded (0.5), and a quarter of the gap
    return offsets, np.stack([centres - half, centres + half], axis=1)


def tolerance_ring(centre, radius: float, n: int = RING_SEGMENTS) -> np.ndarray:
    """(n + 1, 2) float32 the closed polygon drawn for a circle of ``radius`` round ``centre``
    (a line strip, drawn as the paths that end in it are)."""
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    return (np.asarray(centre, np.float64) + radius * np.stack([np.cos(t), np.sin(t)], axis=1)).astype(np.float32)


FLUSH_TIMEOUT_S = 120.0  # the SDK's encoder must hand over the recording within this


class Recorder:
    """Writes one ``.rrd`` file; use as a context manager.

    The SDK encodes into memory (``binary_stream``) and apfjax writes the bytes itself,
    atomically: a full disk or a read-only folder is an ordinary
    :class:`~apfjax.errors.OutputError`, never a hung SDK writer thread (its file sink can
    wait forever on a full disk), and the SDK's flush is bounded by FLUSH_TIMEOUT_S.
    """

    def __init__(self, path: Path, application_id: str = "apfjax"):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.rec = rr.RecordingStream(application_id, recording_id=f"{application_id}-{self.path.parent.name}")
        self.stream = None
        self.heatmaps: list[str] = []
        self.potentials: list[str] = []
        self._scenes: set[int] = set()
        self.offsets: dict[int, np.ndarray] = {}  # scenario index -> its shift on the contact sheet
        self.w2_max = 0.0

    def __enter__(self):
        self.stream = self.rec.binary_stream()
        rr = self.rr
        self.rec.log("/", rr.AnnotationContext([(code, name, OUTCOME_COLORS[code]) for code, name in enumerate(STATUS_NAMES)]), static=True)
        names = {REACHED: "green", COLLIDED: "red", TIMEOUT: "orange"}
        colours = ", ".join(f"**{STATUS_NAMES[c]}** {names[c]}" for c in (REACHED, COLLIDED, TIMEOUT))
        self.rec.log("legend", rr.TextDocument(
            f"Runs and robots: {colours}; **shortest free path** thin purple. A tile's frame takes the colour of the "
            "worst logged outcome of its scene. Hover a path or a series for its scenario, index and status.",
            media_type="text/markdown"), static=True)
        return self

    def lay_out(self, scenarios: Scenarios, outcomes: dict[int, list[int]], tolerance: float = 0.0, paths=None,
                reference=None) -> None:
        """Give each scenario of ``outcomes`` ({scenario index: the status codes of its
        logged runs}, in the order the tiles are to come) a tile of the contact sheet
        (:func:`contact_sheet`) that holds everything drawn of it (``paths``: {scenario
        index: [its logged runs' positions (n, 2)]}; ``reference``: for its shortest
        path), and log its frame (static, ``scenes/sNNNNNN/frame``):
        coloured by the worst logged outcome (collided, else timeout, else reached),
        labelled with the scenario's name, index and its runs' outcomes. Every scene and run
        logged after this is drawn shifted onto its tile (the start's and goal's hover labels
        give their true coordinates and the shift)."""
        rr = self.rr
        order = list(outcomes)
        paths = paths or {}
        drawn = {i: list(paths.get(i, [])) + ([reference.paths[i]] if reference is not None and reference.feasible[i] else [])
                 for i in order}
        offsets, frames = contact_sheet([scene_box(scenarios, i, tolerance, drawn[i]) for i in order])
        for i, offset, frame in zip(order, offsets, frames):
            self.offsets[i] = offset
            codes = outcomes[i]
            worst = COLLIDED if COLLIDED in codes else TIMEOUT if TIMEOUT in codes else REACHED
            counts = ", ".join(f"{codes.count(c)} {STATUS_NAMES[c]}" for c in (REACHED, COLLIDED, TIMEOUT) if codes.count(c))
            label = f"{scenarios.names[i]} #{i}: {counts or 'no runs logged'}"
            self.rec.log(f"scenes/s{i:06d}/frame", rr.Boxes2D(mins=[frame[0].astype(np.float32)],
                                                               sizes=[(frame[1] - frame[0]).astype(np.float32)],
                                                               colors=[OUTCOME_COLORS[worst]], labels=[label],
                                                               show_labels=len(order) <= SHOWN_LABELS,
                                                               radii=rr.Radius.ui_points(2.0)), static=True)

    def _shift(self, index: int):
        return self.offsets.get(index, np.zeros(2))

    def scene(self, scenarios: Scenarios, index: int, tolerance: float, reference=None) -> None:
        """Log scenario ``index`` once (static), with its shortest path when ``reference``
        (:class:`~apfjax.tangent_graph.ShortestPaths` of ``scenarios``) is given; on its
        tile when :meth:`lay_out` gave it one."""
        if index in self._scenes:
            return
        self._scenes.add(index)
        rr = self.rr
        m = scenarios.obstacle_mask[index]
        name = scenarios.names[index]
        shift = self._shift(index)
        path = f"scenes/s{index:06d}"
        self.rec.log(f"{path}/obstacles", rr.Points2D(
            (scenarios.obstacle_xy[index][m] + shift).astype(np.float32), radii=scenarios.obstacle_radius[index][m].astype(np.float32),
            colors=[(120, 120, 120)], labels=[f"{name} obstacle {j}" for j in range(int(m.sum()))], show_labels=False,
            draw_order=OBSTACLE_DRAW_ORDER), static=True)
        self.rec.log(
            path,
            rr.LineStrips2D([tolerance_ring(scenarios.goal[index] + shift, tolerance)], colors=[(46, 160, 67)],
                            radii=rr.Radius.ui_points(1.0), labels=[f"{name} goal tolerance"], show_labels=False),
            rr.Points2D(
                (np.vstack([scenarios.start[index], scenarios.goal[index]]) + shift).astype(np.float32),
                radii=[float(scenarios.robot_radius[index]), 0.08], colors=[(40, 90, 220), (46, 160, 67)],
                labels=[f"{name} {what} ({xy[0]:.4g}, {xy[1]:.4g}), drawn shifted by ({shift[0]:+.4g}, {shift[1]:+.4g})"
                        for what, xy in (("start", scenarios.start[index]), ("goal", scenarios.goal[index]))],
                show_labels=False,
            ),
            static=True,
        )
        if reference is not None and reference.feasible[index]:
            self.rec.log(f"{path}/shortest_path", rr.LineStrips2D(
                [(reference.paths[index] + shift).astype(np.float32)], colors=[SHORTEST_PATH_COLOR], radii=rr.Radius.ui_points(1.0),
                labels=[f"{name} shortest free path: {reference.length[index]:.4g}"], show_labels=False), static=True)

    def runs(self, key: str, positions, w2cur, status, steps, labels, robot_radius, scenario_index=None) -> None:
        """Log a batch of runs of one grid point: paths (static), robots and w2 over ``step``.

        positions: (n, T + 1, 2), w2cur: (n, T), status, steps, robot_radius, scenario_index
        (their scenarios, for their tiles; None: unshifted): (n,), for ``n`` runs.
        """
        rr = self.rr
        n = len(status)
        if n == 0:
            return
        status = np.asarray(status)
        steps = np.asarray(steps)
        if scenario_index is not None and self.offsets:
            positions = positions + np.stack([self._shift(int(i)) for i in scenario_index])[:, None, :].astype(positions.dtype)
        self.w2_max = max(self.w2_max, float(np.max(w2cur[:, : max(int(steps.max()), 1)])))
        T = int(steps.max()) + 1 if n else 1  # nothing moves past the longest run
        strips = [positions[r, : steps[r] + 1].astype(np.float32) for r in range(n)]
        self.rec.log(f"{key}/paths", rr.LineStrips2D(strips, class_ids=status.astype(np.uint16), labels=labels,
                                                      show_labels=False, radii=rr.Radius.ui_points(1.5)), static=True)
        pos = np.ascontiguousarray(positions[:, :T].transpose(1, 0, 2)).reshape(-1, 2).astype(np.float32)
        # No outcome label on each robot: robots that end in one place (a U-trap's pocket)
        # would stack their labels; the tile's caption counts the outcomes, the colour tells them.
        self.rec.log(f"{key}/robot", rr.Points2D.from_fields(show_labels=False), static=True)
        self.rec.send_columns(
            f"{key}/robot",
            indexes=[rr.TimeColumn("step", sequence=np.arange(T))],
            columns=rr.Points2D.columns(positions=pos, radii=np.tile(np.asarray(robot_radius, np.float32), T),
                                        class_ids=np.tile(status.astype(np.uint16), T)).partition(np.full(T, n)),
        )
        colors = [OUTCOME_COLORS[int(s)] for s in status]
        self.rec.log(f"{key}/w2", rr.SeriesLines(names=labels, colors=colors, widths=1.0), static=True)
        w2 = np.ascontiguousarray(w2cur[:, : max(T - 1, 1)].T).reshape(-1).astype(np.float64)
        self.rec.send_columns(
            f"{key}/w2",
            indexes=[rr.TimeColumn("step", sequence=np.arange(max(T - 1, 1)))],
            columns=rr.Scalars.columns(scalars=w2).partition(np.full(max(T - 1, 1), n)),
        )

    def heatmap(self, png: Path) -> None:
        """Log a heatmap PNG at ``heatmaps/NAME`` (NAME from the file name, readable in
        the viewer and unique in this recording). An SVG or PDF heatmap is not logged:
        the viewer shows encoded PNG / JPEG images only."""
        png = Path(png)
        if png.suffix.lower() != ".png":
            return
        name = _entity_name(png.stem)
        key, n = f"heatmaps/{name}", 2
        while key in self.heatmaps:
            key, n = f"heatmaps/{name}-{n}", n + 1
        self.rec.log(key, self.rr.EncodedImage(path=png, media_type="image/png"), static=True)
        self.heatmaps.append(key)

    def text(self, key: str, markdown: str) -> None:
        self.rec.log(key, self.rr.TextDocument(markdown, media_type="text/markdown"), static=True)

    def potential(self, key: str, image_rgb: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, vertex_colors: np.ndarray) -> None:
        rr = self.rr
        self.rec.log(f"{key}/image", rr.Image(image_rgb), static=True)
        self.rec.log(f"{key}/surface", rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_colors=vertex_colors), static=True)
        self.potentials.append(key)

    def blueprint(self, title: str):
        """The layout the viewer opens with: the contact sheet of every logged scene with its
        runs (the robots at the step the timeline shows) beside the w2cur series (on an axis
        from 0 to the largest logged w2cur), the heatmaps side by side (small multiples, up
        to HEATMAP_GRID a grid) and the legend, on the ``step`` timeline."""
        import rerun.blueprint as rrb

        side = [rrb.TimeSeriesView(name="w2cur over steps", origin="/grid", contents=list(W2_CONTENTS),
                                   plot_legend=rrb.PlotLegend(visible=False),  # hover a series for its run
                                   axis_y=rrb.ScalarAxis(range=(0.0, 1.05 * self.w2_max if self.w2_max > 0 else 1.0)))]
        views = [rrb.Spatial2DView(name=k.split("/")[-1], origin=f"/{k}") for k in self.heatmaps]
        grids = [rrb.Grid(*views[i:i + HEATMAP_GRID], name=f"heatmaps {i + 1}-{min(i + HEATMAP_GRID, len(views))}"
                          if len(views) > HEATMAP_GRID else "heatmaps") for i in range(0, len(views), HEATMAP_GRID)]
        pictures = list(grids)
        for k in self.potentials:
            pictures.append(rrb.Spatial2DView(name=f"{k.split('/')[-1]} potential", origin=f"/{k}/image"))
            pictures.append(rrb.Spatial3DView(name=f"{k.split('/')[-1]} surface", origin=f"/{k}/surface"))
        if pictures:
            side.append(pictures[0] if len(pictures) == 1 else rrb.Tabs(*pictures, name="heatmaps and potentials"))
        side.append(rrb.TextDocumentView(name="legend", origin="/legend"))
        scene = rrb.Spatial2DView(name=f"{title}: every logged scene on a tile of its own, with its runs", origin="/",
                                  contents=list(SCENE_CONTENTS))
        return rrb.Blueprint(rrb.Horizontal(scene, rrb.Vertical(*side, row_shares=[2, 3, 1][: len(side)]), column_shares=[3, 2]),
                             rrb.TimePanel(state="expanded", timeline="step"), rrb.SelectionPanel(state="collapsed"))

    def close(self, title: str) -> Path:
        self.rec.send_blueprint(self.blueprint(title))
        self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        data = self.stream.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S)
        self.rec.disconnect()
        if not data:
            raise OutputError(self.path, f"the Rerun SDK handed over no data within {FLUSH_TIMEOUT_S:g} s")
        files.write_bytes(self.path, data)
        return self.path

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:  # nothing is written; take what the SDK encoded, so that it drops nothing noisily
            try:
                self.stream.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S)
            except Exception:  # noqa: BLE001 (the recording is abandoned either way)
                pass
            self.rec.disconnect()
        return False


def _entity_name(text: str) -> str:
    """``text`` as one entity path part that Rerun shows as it is: Rerun escapes every
    character but ASCII letters, digits and ``-._`` (``=`` shows as ``\\=``), so a
    heatmap's ``success_rate_variant=adaptive_lam=0.2`` becomes
    ``success_rate_variant-adaptive_lam-0.2`` (``=`` -> ``-``, any other character ->
    ``_``). Never empty, never ``.`` or ``..``."""
    name = "".join(ch if ch.isascii() and (ch.isalnum() or ch in "._-") else "-" if ch == "=" else "_" for ch in text)
    return name if name.strip(".") else f"_{name}"


def _point_label(point: dict, swept: list[str]) -> str:
    """``sigma=0.5, w2=100``: the swept parameters the point's variant reads (``point``:
    :func:`apfjax.sweep.outputs.used_params`, None where not read)."""
    shown = [k for k in swept if point[k] is not None]
    return ", ".join(f"{k}={point[k]:g}" if isinstance(point[k], float) else f"{k}={point[k]}" for k in shown)


def _trajectories(scenarios: Scenarios, points: list[dict], scenario_index, grid_index, kept: dict, *, max_steps: int,
                  dtype: str):
    """(positions, w2cur, status, steps, replayed) of the chosen runs: those in ``kept``
    ({(grid index, scenario index): (positions, w2cur, status, steps)}, kept by the kernel
    as their chunks ran) as they are, the others replayed (``replayed``: (n,) bool, for the ``n`` chosen runs)."""
    n = len(scenario_index)
    missing = np.array([(int(g), int(s)) not in kept for g, s in zip(grid_index, scenario_index)], dtype=bool)
    positions = np.zeros((n, max_steps + 1, 2), dtype=dtype)
    w2cur = np.zeros((n, max_steps), dtype=dtype)
    status = np.zeros(n, dtype=np.int32)
    steps = np.zeros(n, dtype=np.int32)
    for r in np.flatnonzero(~missing):
        positions[r], w2cur[r], status[r], steps[r] = kept[int(grid_index[r]), int(scenario_index[r])]
    if missing.any():
        from apfjax.kernels import replay

        rows = np.flatnonzero(missing)
        positions[rows], w2cur[rows], status[rows], steps[rows] = replay(
            scenarios, points, scenario_index[rows], grid_index[rows], max_steps=max_steps, dtype=dtype)
    return positions, w2cur, status, steps, missing


def write_sweep_recording(out: Path, spec, scenarios: Scenarios, per_point, *, results: Path | None = None,
                          heatmaps=None, reference=None, kept: dict | None = None) -> Path:
    """``out/trajectories.rrd`` for a finished sweep: the chosen runs (from ``kept``, the
    trajectories the kernel kept as chunks ran, else replayed), scenes (with their
    shortest paths from ``reference``, if given), heatmaps and the blueprint.
    ``per_point``: an int, ``"all"`` or ``"none"``. ``heatmaps``: their paths, or a
    function that returns them (called after the runs are logged, so that they can be
    drawn meanwhile)."""
    import pyarrow.parquet as pq

    results = results or out / "results.parquet"
    table = pq.read_table(arrow_source(results), columns=["grid_index", "scenario_index", "status", "steps"])
    names = {n: i for i, n in enumerate(STATUS_NAMES)}
    grid_index = table.column("grid_index").to_numpy()
    scenario_index = table.column("scenario_index").to_numpy()
    status = np.array([names[s] for s in table.column("status").to_pylist()], dtype=np.int32)
    rows = select_runs(grid_index, scenario_index, status, per_point)
    from apfjax.sweep.outputs import used_params

    points = spec.grid_points()
    used = [used_params(p) for p in points]
    swept = [a.name for a in spec.grid]
    positions, w2cur, rstatus, rsteps, _ = _trajectories(scenarios, points, scenario_index[rows], grid_index[rows], kept or {},
                                                         max_steps=spec.max_steps, dtype=spec.dtype)
    steps_table = table.column("steps").to_numpy()[rows]
    # In float32 a replay is a different compiled program, and a near-tie can go the other
    # way (docs/method.md, numerics); such runs are logged as replayed and labelled with both.
    # Runs whose trajectories the kernel kept are the table's own computation.
    differs = (rstatus != status[rows]) | (rsteps != steps_table)
    path = out / "trajectories.rrd"
    with Recorder(path) as rec:
        index_lines = ["| grid point | " + " | ".join(swept or ["(no swept axes)"]) + " |", "|---" * (1 + max(1, len(swept))) + "|"]
        for g in np.unique(grid_index[rows]):
            index_lines.append(f"| g{g:06d} | " + " | ".join("-" if used[g][k] is None else str(used[g][k]) for k in swept) + " |")
        rec.text("grid/index", "### Grid points with logged runs\n" + "\n".join(index_lines))
        outcomes: dict[int, list[int]] = {}
        drawn: dict[int, list] = {}
        for j, (s, st) in enumerate(zip(scenario_index[rows], rstatus)):
            outcomes.setdefault(int(s), []).append(int(st))
            drawn.setdefault(int(s), []).append(positions[j, : rsteps[j] + 1])
        rec.lay_out(scenarios, dict(sorted(outcomes.items())), max(p["goal_ratio"] * p["lam"] for p in points), drawn, reference)
        starts = np.r_[0, np.flatnonzero(np.diff(grid_index[rows])) + 1, len(rows)]
        for a, b in zip(starts[:-1], starts[1:]):
            if a == b:
                continue
            g = int(grid_index[rows[a]])
            sel = scenario_index[rows[a:b]]
            p = points[g]
            for s in sel:
                rec.scene(scenarios, int(s), p["goal_ratio"] * p["lam"], reference)
            point_label = _point_label(used[g], swept)
            labels = [
                f"{scenarios.names[s]} #{s}: {STATUS_NAMES[st]} ({point_label})"
                + (f" [replay differs from the table: {STATUS_NAMES[status[rows[a + j]]]} in {steps_table[a + j]} steps]" if differs[a + j] else "")
                for j, (s, st) in enumerate(zip(sel, rstatus[a:b]))
            ]
            rec.runs(f"grid/g{g:06d}", positions[a:b], w2cur[a:b], rstatus[a:b], rsteps[a:b], labels, scenarios.robot_radius[sel], sel)
        for png in (heatmaps() if callable(heatmaps) else heatmaps) or []:  # last: they may still be drawn elsewhere
            rec.heatmap(png)
        return rec.close(spec.name)


class SweepRecorder:
    """The ``record`` hook :func:`apfjax.sweep.runner.run_sweep` calls after the tables:
    ``per_point`` runs per grid point (an int, ``"all"`` or ``"none"``)."""

    def __init__(self, per_point, log: Callable[[str], None] = print):
        self.per_point = per_point
        self.log = log
        self.kept: dict = {}  # (grid index, scenario index) -> (positions, w2cur, status, steps)

    def prepare(self) -> None:
        """Import the Rerun SDK in a background thread (about half a second), so that it
        is loaded by the time the recording is written; the sweep calls it when its
        chunks start (their compile and kernel leave the interpreter mostly idle)."""
        if self.per_point in ("none", 0) or rerun_disabled() or "rerun.blueprint" in sys.modules:
            return

        def load():
            import rerun  # noqa: F401
            import rerun.blueprint  # noqa: F401

        threading.Thread(target=load, name="apfjax-import-rerun", daemon=True).start()

    def collect(self, metrics: dict) -> None:
        """Keep the trajectories of the runs a finished chunk's kernel kept (``positions``
        and ``w2cur`` among its arrays) that this recording may log: per grid point, the
        first ``per_point`` by :func:`select_runs`' order within the chunk, which include
        every run the recording picks over the whole sweep."""
        if "positions" not in metrics or self.per_point in ("none", 0) or rerun_disabled():
            return
        rows = select_runs(metrics["grid_index"], metrics["scenario_index"], metrics["status"], self.per_point)
        for r in rows:
            self.kept[int(metrics["grid_index"][r]), int(metrics["scenario_index"][r])] = (
                metrics["positions"][r], metrics["w2cur"][r], int(metrics["status"][r]), int(metrics["steps"][r]))

    def logged_runs(self, grid_points: int, scenarios: int) -> int:
        """How many runs the recording replays and holds (what sizes its memory)."""
        if self.per_point == "none" or rerun_disabled():
            return 0
        per = scenarios if self.per_point == "all" else min(int(self.per_point), scenarios)
        return grid_points * per

    def __call__(self, out, spec, scenarios, rows, heatmaps=None, reference=None):
        if rerun_disabled():
            self.log(RERUN_OFF_MESSAGE)
            return None
        return write_sweep_recording(Path(out), spec, scenarios, self.per_point, heatmaps=heatmaps, reference=reference,
                                     kept=self.kept)


def sweep_recorder(per_point, log: Callable[[str], None] = print) -> SweepRecorder:
    """The ``record`` hook for :func:`apfjax.sweep.runner.run_sweep`: ``per_point`` runs per grid point."""
    return SweepRecorder(per_point, log)


def potential_picture(scenarios: Scenarios, index: int, params: Params, resolution: int = POTENTIAL_RESOLUTION):
    """The total potential of scenario ``index`` over its arena at ``w2cur = w2``.

    Returns (rgb image (n, n, 3) uint8 with the arena's +y up, mesh vertices (n*n, 3),
    triangles (2(n-1)^2, 3), vertex colours (n*n, 3)). Heights are clipped at the 90th
    percentile so that the obstacle peaks do not flatten the rest, as in the paper's
    figures.
    """
    import jax
    from matplotlib import colormaps

    from apfjax import potentials

    m = scenarios.obstacle_mask[index]
    pts = np.vstack([scenarios.start[index], scenarios.goal[index], scenarios.obstacle_xy[index][m]])
    reach = np.r_[0, 0, scenarios.obstacle_radius[index][m]] + 2.0
    lo = (pts - reach[:, None]).min(axis=0)
    hi = (pts + reach[:, None]).max(axis=0)
    xs = np.linspace(lo[0], hi[0], resolution)
    ys = np.linspace(lo[1], hi[1], resolution)
    X, Y = np.meshgrid(xs, ys)
    grid = np.column_stack([X.ravel(), Y.ravel()])
    f32 = lambda a: jax.device_put(np.asarray(a, np.float32))  # noqa: E731  (cast on the host, as Scenarios.batch)
    scenario = ScenarioBatch(  # one scenario, float32 (the robot radius a Python float, as it always was here)
        start=f32(scenarios.start[index]), goal=f32(scenarios.goal[index]),
        robot_radius=float(scenarios.robot_radius[index]), obstacle_xy=f32(scenarios.obstacle_xy[index]),
        obstacle_radius=f32(scenarios.obstacle_radius[index]),
        obstacle_influence=f32(scenarios.obstacle_influence[index]), obstacle_mask=jax.device_put(m),
    )
    u = np.asarray(potentials.field(f32(grid), scenario, params, float(params.w2)))
    cap = float(np.percentile(u, 90))
    z = np.minimum(u, cap)
    unit = (z - z.min()) / max(z.max() - z.min(), 1e-12)
    rgb = (colormaps["viridis"](unit)[:, :3] * 255).astype(np.uint8)
    image = rgb.reshape(resolution, resolution, 3)[::-1]  # image rows run downwards
    height = 0.5 * float(max(hi - lo))
    vertices = np.column_stack([grid, unit * height]).astype(np.float32)
    i = np.arange(resolution - 1)
    a = (i[:, None] * resolution + i[None, :]).ravel()
    tri = np.vstack([np.column_stack([a, a + 1, a + resolution]), np.column_stack([a + 1, a + resolution + 1, a + resolution])])
    return image, vertices, tri.astype(np.uint32), rgb


def write_plan_recording(path: Path, scenarios: Scenarios, params: Params, result, reference=None) -> Path:
    """``trajectories.rrd`` for ``apfjax plan``: every scenario's run at one parameter
    point, its scene (and shortest path, from ``reference``), and the potential pictures
    of the first POTENTIAL_PICTURES."""
    with Recorder(Path(path)) as rec:
        n = len(scenarios)
        tolerance = float(params.goal_ratio) * float(params.lam)
        rec.lay_out(scenarios, {s: [int(result.status[s])] for s in range(n)}, tolerance,
                    {s: [result.positions[s, : result.steps[s] + 1]] for s in range(n)}, reference)
        for s in range(n):
            rec.scene(scenarios, s, tolerance, reference)
        labels = [f"{scenarios.names[s]} #{s}: {result.status_names[s]}" for s in range(n)]
        rec.runs("grid/g000000", result.positions, result.w2cur, result.status, result.steps, labels, scenarios.robot_radius,
                 np.arange(n))
        for s in range(min(n, POTENTIAL_PICTURES)):
            rec.potential(f"potential/s{s:06d}", *potential_picture(scenarios, s, params))
        return rec.close("plan")
