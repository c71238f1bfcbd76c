"""apfjax.shortest_paths, the exact shortest-path reference (the tangent visibility graph),
against closed forms, constructions whose answer is known, an independent fast-marching
grid (tests/grid_check.py) and properties any shortest path has.

Free space: robot centres at distance >= R + r_i from every obstacle centre (closed),
unbounded plane. ``rho`` below is always an inflated radius R + r_i.

The grid is a check, not a reference: it only sees what its cells resolve. A scene is
*resolved* (:func:`resolved`) when start and goal keep RESOLVE clearance, every two inflated
discs are either RESOLVE apart or overlap by RESOLVE with a waist (the chord where their
boundaries cross) at least RESOLVE wide, or one holds the other, or a third disc covers
their gap (or waist) with RESOLVE to spare. Every passage of such a free space is
at least RESOLVE wide (a bottleneck of the free space lies on the segment between two
centres, so its width is a pairwise gap) and every wall at least RESOLVE thick, three
coarse cells, so both grids see the same topology. Sub-cell passages are tested against
their construction instead (exact straight lines through the gap, or the same length as a
resolved variant), never against the grid.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import apfjax
from tests.grid_check import grid_shortest, one_obstacle_length

H = (0.05, 0.025)  # the two grid steps (scenes are about 10 units wide)
RESOLVE = 3 * H[0]  # see the module docstring

# Grid error (grid length - exact length), measured with tests/grid_check.py:
#   one disc against the closed form, 300 geometries:  h = 0.05: -0.26 h .. 2.8 h,  h = 0.025: -0.25 h .. 3.6 h,
#       Richardson 2 l(h/2) - l(h) - exact: -0.020 .. 0.037; error(h) / error(h/2) about 2 (first order);
#   against apfjax.shortest_paths on resolved scenes (180 random, 60 rings of which 25 closed, the
#       constructed ones):  -0.23 h .. 6.5 h (h = 0.05),  -0.23 h .. 6.9 h (h = 0.025), the staircase
#       costing about 1.8 h per radian the path wraps; Richardson -0.020 .. 0.033;
#   open plane (50 pairs): |error| <= 0.24 h.
# The grid is almost never shorter (its free nodes are truly free). Tolerances, with margin:
GRID_BELOW = 0.5  # in h: grid >= exact - GRID_BELOW * h
GRID_ABOVE = 10.0  # in h: grid <= exact + GRID_ABOVE * h
RICHARDSON = 0.05  # |2 l(h/2) - l(h) - exact| <= RICHARDSON
OPEN_PLANE = 0.3  # in h, no obstacles

FREE_TOL = 1e-7  # a path point may be this much inside an inflated disc (rounding)


# ----------------------------------------------------------------------------- helpers


def record(start, goal, R, obstacles, name="s") -> dict:
    return {"name": name, "start": [float(v) for v in start], "goal": [float(v) for v in goal], "robot_radius": float(R),
            "obstacles": [[float(v) for v in ob] for ob in obstacles]}


def solve(records, **kw):
    return apfjax.shortest_paths(apfjax.Scenarios.from_records(list(records), **kw))


def solve_one(rec):
    sp = solve([rec])
    return bool(sp.feasible[0]), float(sp.length[0]), sp


def _xyr(rec):
    obs = np.array([ob[:3] for ob in rec["obstacles"]], dtype=np.float64).reshape(-1, 3)
    return obs[:, :2], obs[:, 2] + rec["robot_radius"]


def pairwise_resolved(rec, m=RESOLVE) -> bool:
    """Every two inflated discs are m apart, overlap with a waist >= m, or one holds the
    other, unless a third disc covers their gap (waist) with m to spare."""
    c, rho = _xyr(rec)

    def covered(p, q, i, j):  # a third disc holds the segment p-q, m inside
        return any(k not in (i, j) and math.hypot(*(p - c[k])) <= rho[k] - m and math.hypot(*(q - c[k])) <= rho[k] - m for k in range(len(rho)))

    for i in range(len(rho)):
        for j in range(i + 1, len(rho)):
            d = math.hypot(*(c[i] - c[j]))
            if d <= abs(rho[i] - rho[j]):
                continue
            g = d - rho[i] - rho[j]
            u = (c[j] - c[i]) / d
            if 0 <= g < m and not covered(c[i] + rho[i] * u, c[j] - rho[j] * u, i, j):
                return False
            if g < 0:
                a = (d * d + rho[i] ** 2 - rho[j] ** 2) / (2 * d)
                half = math.sqrt(max(rho[i] ** 2 - a * a, 0.0))
                n = np.array([-u[1], u[0]])
                if (g > -m or 2 * half < m) and not covered(c[i] + a * u + half * n, c[i] + a * u - half * n, i, j):
                    return False
    return True


def resolved(rec, m=RESOLVE) -> bool:
    c, rho = _xyr(rec)
    for p in (rec["start"], rec["goal"]):
        if len(rho) and (np.hypot(*(c - np.asarray(p)).T) - rho).min() < m:
            return False
    return pairwise_resolved(rec, m)


def clearance_along(p, q, c, rho) -> float:
    """Least |x - c_i| - rho_i over the segment p-q."""
    if len(rho) == 0:
        return math.inf
    d = q - p
    t = np.clip(((c - p) @ d) / max(float(d @ d), 1e-300), 0.0, 1.0)
    return float((np.hypot(*(p + t[:, None] * d - c).T) - rho).min())


def check_path(sp, s, rec):
    """Everything a returned path must satisfy, whatever the scene."""
    start, goal = np.asarray(rec["start"], float), np.asarray(rec["goal"], float)
    c, rho = _xyr(rec)
    feasible, length, path, pieces = bool(sp.feasible[s]), float(sp.length[s]), sp.paths[s], sp.pieces[s]
    if not feasible:
        assert length == math.inf
        assert path.shape == (0, 2)
        assert len(pieces) == 0
        return
    straight = math.hypot(*(goal - start))
    assert math.isfinite(length)
    assert length >= straight * (1 - 1e-12)
    assert path.ndim == 2 and path.shape[1] == 2 and path.shape[0] >= 2 and path.dtype == np.float64
    np.testing.assert_allclose(path[0], start, rtol=0, atol=1e-12)
    np.testing.assert_allclose(path[-1], goal, rtol=0, atol=1e-12)
    if len(rho):
        gaps = np.hypot(path[:, None, 0] - c[None, :, 0], path[:, None, 1] - c[None, :, 1]) - rho[None, :]
        assert gaps.min() >= -FREE_TOL, f"polyline point inside an inflated disc by {-gaps.min():.3g}"
    # The polyline follows the pieces: its chords never exceed the exact length, and with arcs
    # sampled finely (every few degrees) fall short of it by little.
    poly = float(np.hypot(*np.diff(path, axis=0).T).sum())
    assert length * (1 - 1e-3) <= poly <= length * (1 + 1e-12) + 1e-12
    assert len(pieces) >= 1
    np.testing.assert_allclose(pieces[0].start, start, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pieces[-1].end, goal, rtol=0, atol=1e-9)
    assert math.isclose(math.fsum(p.length for p in pieces), length, rel_tol=1e-12, abs_tol=1e-12)
    for a, b in zip(pieces[:-1], pieces[1:]):
        np.testing.assert_allclose(a.end, b.start, rtol=0, atol=1e-9)
    for k, p in enumerate(pieces):
        assert p.kind in ("segment", "arc")
        assert p.length >= 0
        if p.kind == "segment":
            assert math.isclose(p.length, math.hypot(*(p.end - p.start)), rel_tol=1e-12, abs_tol=1e-12)
            assert clearance_along(np.asarray(p.start), np.asarray(p.end), c, rho) >= -FREE_TOL, f"segment piece {k} crosses a disc"
        else:
            which = np.flatnonzero((np.hypot(*(c - p.center).T) <= 1e-12 * (1 + np.abs(c).max())) & (np.abs(rho - p.radius) <= 1e-12 * (1 + rho)))
            assert len(which), f"arc piece {k}: no obstacle with centre {p.center} and inflated radius {p.radius}"
            assert math.isclose(p.length, p.radius * abs(p.sweep), rel_tol=1e-12, abs_tol=1e-12)
            ends = p.center + p.radius * np.array([[math.cos(p.angle0), math.sin(p.angle0)],
                                                   [math.cos(p.angle0 + p.sweep), math.sin(p.angle0 + p.sweep)]])
            np.testing.assert_allclose(ends[0], p.start, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ends[1], p.end, rtol=0, atol=1e-9)
            t = p.angle0 + p.sweep * np.linspace(0, 1, 201)
            arc = p.center + p.radius * np.stack([np.cos(t), np.sin(t)], axis=1)
            gaps = np.hypot(arc[:, None, 0] - c[None, :, 0], arc[:, None, 1] - c[None, :, 1]) - rho[None, :]
            assert gaps.min() >= -FREE_TOL, f"arc piece {k} runs inside another disc by {-gaps.min():.3g}"
    # A shortest path is tangent to every arc it follows: where a segment meets an arc, the
    # segment's direction is the arc's direction of travel.
    for a, b in zip(pieces[:-1], pieces[1:]):
        if {a.kind, b.kind} != {"segment", "arc"} or min(a.length, b.length) < 1e-6:
            continue
        seg, arc = (a, b) if a.kind == "segment" else (b, a)
        u = (seg.end - seg.start) / seg.length
        at = arc.angle0 if arc is b else arc.angle0 + arc.sweep
        v = math.copysign(1.0, arc.sweep) * np.array([-math.sin(at), math.cos(at)])
        assert u @ v >= 1 - 1e-6, f"segment meets an arc at {math.degrees(math.acos(min(1, u @ v))):.3g} degrees"


def grid_pair(rec):
    start, goal, R = rec["start"], rec["goal"], rec["robot_radius"]
    return [grid_shortest(start, goal, R, rec["obstacles"], h) for h in H]


def check_against_grid(rec, is_resolved: bool):
    """The grid rule. Both grids agree -> the exact feasibility is theirs. A resolved scene:
    the grids must agree, and the exact length must lie within the measured grid error of
    both (GRID_BELOW, GRID_ABOVE) and of their Richardson extrapolation (RICHARDSON).
    Grids that disagree (only allowed in an unresolved scene: a passage or a wall thinner
    than a cell) say nothing; such scenes are tested against their construction."""
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    (f1, l1), (f2, l2) = grid_pair(rec)
    if is_resolved:
        assert f1 == f2, f"the checker: grids disagree on a resolved scene ({f1} at h={H[0]}, {f2} at h={H[1]})"
    if f1 == f2:
        assert feasible == f1, f"exact feasible={feasible}, both grids say {f1}"
    if is_resolved and feasible:
        for h, lg in zip(H, (l1, l2)):
            assert lg >= length - GRID_BELOW * h, f"exact {length:.6f} exceeds the grid {lg:.6f} (h={h}) by more than {GRID_BELOW} h"
            assert lg <= length + GRID_ABOVE * h, f"exact {length:.6f} is below the grid {lg:.6f} (h={h}) by more than {GRID_ABOVE} h"
        extrapolated = 2 * l2 - l1
        assert abs(extrapolated - length) <= RICHARDSON, f"exact {length:.6f}, grid extrapolation {extrapolated:.6f} ({l1:.6f}, {l2:.6f})"
    return feasible, length


# ----------------------------------------------------------------------------- scenes


def random_scene(seed: int) -> dict:
    """Random overlapping discs between a start on the left and a goal on the right,
    redrawn until resolved."""
    rng = np.random.default_rng(seed)
    while True:
        R = float(rng.uniform(0.1, 0.5))
        start = rng.uniform([0, 0], [1, 10])
        goal = rng.uniform([9, 0], [10, 10])
        obs = []
        for _ in range(int(rng.integers(5, 15))):
            x, y = rng.uniform([1.5, 0], [8.5, 10])
            r = float(rng.uniform(0.3, 1.6))
            if min(math.hypot(x - p[0], y - p[1]) for p in (start, goal)) > r + R + RESOLVE:
                obs.append([x, y, r])
        rec = record(start, goal, R, obs, f"random{seed}")
        if resolved(rec):
            return rec


def random_ring_scene(seed: int) -> dict:
    """Jittered discs on a circle around the start or the goal, some left out: some
    enclose it, some leave an exit. Redrawn until resolved."""
    rng = np.random.default_rng(seed)
    while True:
        R = float(rng.uniform(0.1, 0.4))
        start, goal = np.array([0.0, 0.0]), rng.uniform([6, -3], [9, 3])
        centre = start if rng.random() < 0.5 else goal
        ring = float(rng.uniform(1.8, 3.0))
        n = int(rng.integers(10, 16))
        obs = []
        for k in range(n):
            if rng.random() < 0.1:
                continue
            t = 2 * math.pi * (k + rng.uniform(-0.15, 0.15)) / n
            rr = ring + rng.uniform(-0.2, 0.2)
            obs.append([centre[0] + rr * math.cos(t), centre[1] + rr * math.sin(t), float(rng.uniform(0.4, 0.9))])
        obs = [ob for ob in obs if min(math.hypot(ob[0] - p[0], ob[1] - p[1]) - ob[2] - R for p in (start, goal)) > RESOLVE]
        rec = record(start, goal, R, obs, f"ring{seed}")
        if resolved(rec):
            return rec


def ring(centre, radius, n, r, skip=()):
    return [[centre[0] + radius * math.cos(2 * math.pi * k / n), centre[1] + radius * math.sin(2 * math.pi * k / n), r]
            for k in range(n) if k not in skip]


def line_of_discs(p, q, r, spacing):
    """Discs of radius r from p to q, centres at most `spacing` apart."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    n = max(1, math.ceil(math.hypot(*(q - p)) / spacing))
    return [[*(p + (q - p) * k / n), r] for k in range(n + 1)]


WALL_R = 0.5  # robot radius of the wall scenes
WALL_r = 0.5  # wall disc radius: rho = 1


def wall_scene(delta: float, closed: bool, start=(0.0, 0.0), goal=(10.0, 0.0)) -> dict:
    """A wall of discs along x = 5 with one gap at y = 0 whose surface-to-surface width is
    2 R + delta (inflated gap delta: two discs at (5, +-(rho + delta / 2)), the others at
    (5, +-(rho + 0.8 k)) whatever delta). Open: the wall spans |y| <= 5, so going around is
    over 15 long against 10 through the gap. Closed: the wall spans the box
    [-2, 12] x [-6.6, 6.6] whose sides are discs too: the gap is the only way."""
    rho = WALL_R + WALL_r
    y0 = rho + delta / 2
    top = 6.6 if closed else 5.0
    obs = [[5.0, y0, WALL_r], [5.0, -y0, WALL_r]]
    for sign in (1, -1):  # the rest of the wall does not move with delta
        obs += [[5.0, sign * y, WALL_r] for y in np.arange(rho + 0.8, top + 0.4, 0.8)]
    if closed:
        for p, q in (((-2, -top), (12, -top)), ((12, -top), (12, top)), ((12, top), (-2, top)), ((-2, top), (-2, -top))):
            obs += line_of_discs(p, q, WALL_r, 0.8)
    return record(start, goal, WALL_R, obs, f"wall{delta:+g}{'closed' if closed else 'open'}")


def _constructed_scenes():
    """(record, resolved by hand, expected feasibility, expected length or None where only the grid knows it)."""
    out = []
    out.append((record([0, 0], [10, 0], 0.5, []), True, True, 10.0))
    out.append((record([0.3, -1.2], [8.9, 2.4], 0.25, [[4.6, 0.7, 1.1]]), True, True, one_obstacle_length([0.3, -1.2], [8.9, 2.4], [4.6, 0.7], 1.35)))
    # Rings of overlapping discs (neighbours overlap by 0.83, waist 1.6) around the start,
    # around the goal, and with one disc left out (a passage of 0.3, exit facing away).
    out.append((record([0, 0], [8, 1], 0.4, ring((0, 0), 3.0, 16, 0.6)), True, False, math.inf))
    out.append((record([0, 0], [8, 1], 0.4, ring((8, 1), 3.0, 16, 0.6)), True, False, math.inf))
    out.append((record([0, 0], [8, 1], 0.4, ring((0, 0), 3.0, 16, 0.6, skip=(8,))), True, True, None))
    out.append((record([0, 0], [8, 1], 0.4, ring((8, 1), 3.0, 16, 0.6, skip=(1,))), True, True, None))
    # Walls with a gap 0.2 above and 0.2 below 2R, open and closed: through the gap straight,
    # around the open wall, no way out of the closed box.
    out.append((wall_scene(0.2, True), True, True, 10.0))
    out.append((wall_scene(0.2, False), True, True, 10.0))
    out.append((wall_scene(-0.2, True), True, False, math.inf))
    out.append((wall_scene(-0.2, False), True, True, None))
    out.append((wall_scene(0.2, True, start=(0, 3), goal=(10, -4)), True, True, None))
    out.append((wall_scene(-0.2, False, start=(0, 3), goal=(10, -4)), True, True, None))
    # Obstacles all but touching the start: a disc straight ahead, a channel between two
    # discs (straight up it), three discs closing a pocket around the start, the same with a
    # disc all but touching the goal (unresolved: nothing near the start is).
    for eps in (1e-3, 1e-6):
        out.append((record([0, 0], [10, 0.5], 0.3, [[1 + eps, 0, 0.7]]), False, True, one_obstacle_length([0, 0], [10, 0.5], [1 + eps, 0], 1.0)))
        out.append((record([0, 0], [0, 5], 0.3, [[1 + eps, 0, 0.7], [-1 - eps, 0, 0.7]]), False, True, 5.0))
        pocket = [[(1 + eps) * math.cos(t), (1 + eps) * math.sin(t), 0.7] for t in (0, 2 * math.pi / 3, 4 * math.pi / 3)]
        out.append((record([0, 0], [6, 1], 0.3, pocket), False, False, math.inf))
        out.append((record([0, 0], [6, 1], 0.3, pocket + [[6.0, 1.0 + 1.3 + eps, 1.0]]), False, False, math.inf))
    return out


CONSTRUCTED = _constructed_scenes()


# ----------------------------------------------------------------------------- the grid checker on its own


def test_grid_open_plane_is_the_straight_distance():
    rng = np.random.default_rng(3)
    for _ in range(12):
        s, g = rng.uniform(-5, 5, 2), rng.uniform(-5, 5, 2)
        for h in H:
            ok, length = grid_shortest(s, g, 0.4, [], h)
            assert ok and abs(length - math.hypot(*(g - s))) <= OPEN_PLANE * h, (s, g, h, length)


def one_disc_geometries(n, seed):
    """Start and goal at distances a, b from the disc's centre, an angle phi apart (uniform
    in [0, pi], a and b 1.01 to 3 inflated radii): most wrap it."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R, r, c = float(rng.uniform(0, 0.6)), float(rng.uniform(0.3, 2.0)), rng.uniform(-1, 1, 2)
        a, b = (R + r) * rng.uniform(1.01, 3.0, 2)
        t, phi = rng.uniform(-math.pi, math.pi), rng.uniform(0, math.pi)
        s = c + a * np.array([math.cos(t), math.sin(t)])
        g = c + b * np.array([math.cos(t + phi), math.sin(t + phi)])
        out.append((s, g, R, [[c[0], c[1], r]]))
    return out


def test_grid_error_against_the_closed_form_for_one_disc():
    """The measured error bounds (GRID_*) hold against the closed form, and the grid
    converges: the error at h/2 is about half the error at h where a path wraps."""
    wraps = 0
    ratios = []
    for s, g, R, obs in one_disc_geometries(60, seed=11):
        exact = one_obstacle_length(s, g, obs[0][:2], R + obs[0][2])
        (f1, l1), (f2, l2) = [grid_shortest(s, g, R, obs, h) for h in H]
        assert f1 and f2
        for h, lg in zip(H, (l1, l2)):
            assert exact - GRID_BELOW * h <= lg <= exact + GRID_ABOVE * h, (s, g, R, obs, h, lg, exact)
        assert abs(2 * l2 - l1 - exact) <= RICHARDSON
        if exact > math.hypot(*(g - s)) + 0.05:
            wraps += 1
            ratios.append((l1 - exact) / max(l2 - exact, 1e-6))
    assert wraps >= 8
    assert 1.4 <= float(np.median(ratios)) <= 2.6, ratios  # first order


def test_grid_sees_walls_and_rings():
    """The checker itself: a closed ring is closed at both resolutions, an opened one open."""
    closed = record([0, 0], [8, 1], 0.4, ring((0, 0), 3.0, 16, 0.6))
    opened = record([0, 0], [8, 1], 0.4, ring((0, 0), 3.0, 16, 0.6, skip=(8,)))
    assert [f for f, _ in grid_pair(closed)] == [False, False]
    assert [f for f, _ in grid_pair(opened)] == [True, True]
    assert all(math.isinf(length) for _, length in grid_pair(closed))


# ----------------------------------------------------------------------------- closed forms


ONE_DISC = [
    # start, goal, R, obstacle: blocking, off-centre, grazing, clear, near-tangent, behind, same side, R = 0, r = 0, a big disc
    ([0, 0], [10, 0], 0.5, [5, 0, 1.0]),
    ([0, 0], [10, 0], 0.5, [5, 0.7, 1.0]),
    ([0, 0], [10, 0], 0.5, [5, 1.4999, 1.0]),
    ([0, 0], [10, 0], 0.5, [5, 2.0, 1.0]),
    ([0, 0], [10, 0], 0.5, [5, 1.5, 1.0]),
    ([-1.7, 0.2], [3.1, -0.4], 0.3, [0.6, 0.0, 1.2]),
    ([1.6, 0], [0, 1.6], 0.25, [0, 0, 1.25]),
    ([2, 0.1], [-2, -0.1], 0.0, [0, 0, 1.0]),
    ([2, 0.1], [-2, -0.1], 0.7, [0, 0, 0.0]),
    ([-60, 3], [70, -2], 0.5, [0, 0, 50.0]),
    ([0, 0], [10, 0.5], 0.3, [1.001, 0, 0.7]),
    ([3.0, 4.0], [-3.0, -4.0], 1.0, [0.1, -0.2, 2.5]),
]


@pytest.mark.parametrize("case", ONE_DISC, ids=[f"disc{k}" for k in range(len(ONE_DISC))])
def test_one_disc_closed_form(case):
    start, goal, R, ob = case
    rec = record(start, goal, R, [ob])
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    expected = one_obstacle_length(start, goal, ob[:2], R + ob[2])
    assert feasible
    assert math.isclose(length, expected, rel_tol=1e-9), (length, expected)


def test_one_disc_closed_form_batch():
    """60 random geometries at once, against the closed form, wrapping and not."""
    cases = one_disc_geometries(60, seed=5)
    sp = solve([record(s, g, R, obs) for s, g, R, obs in cases])
    expected = np.array([one_obstacle_length(s, g, obs[0][:2], R + obs[0][2]) for s, g, R, obs in cases])
    straight = np.array([math.hypot(*(g - s)) for s, g, _, _ in cases])
    assert sp.feasible.all()
    np.testing.assert_allclose(sp.length, expected, rtol=1e-9)
    assert 10 <= int((expected > straight + 1e-6).sum()) <= 50  # both kinds present


def test_no_obstacles_is_the_straight_segment():
    rng = np.random.default_rng(2)
    recs = [record(rng.uniform(-50, 50, 2), rng.uniform(-50, 50, 2), float(rng.uniform(0, 2)), []) for _ in range(8)]
    sp = solve(recs)
    for s, rec in enumerate(recs):
        start, goal = np.array(rec["start"]), np.array(rec["goal"])
        assert sp.feasible[s]
        assert math.isclose(sp.length[s], math.hypot(*(goal - start)), rel_tol=1e-12)
        np.testing.assert_allclose(sp.paths[s], np.stack([start, goal]), rtol=0, atol=1e-12)
        assert [p.kind for p in sp.pieces[s]] == ["segment"]


@pytest.mark.parametrize("case", [([0, 0], [10, 0], [[5, 0, 0.0], [2, 0, 0.0]]), ([0, 0], [1, 1], [[0.3, 0.3, 0.0]]),
                                  ([0, 0], [-2, -2], [[-1.5, -1.5, 0.0]])], ids=["points_on_x", "point_diagonal", "point_diagonal2"])
def test_point_obstacles_block_nothing(case):
    """R = 0 and r = 0: the free set is the whole plane (|x - o| >= 0), even on the segment."""
    start, goal, obs = case
    rec = record(start, goal, 0.0, obs)
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    assert feasible and math.isclose(length, math.hypot(goal[0] - start[0], goal[1] - start[1]), rel_tol=1e-12)


POINT_INSIDE = [
    # A point obstacle (inflated radius 0 or 1e-12) inside a disc changes nothing.
    ([-2, 0], [2, 0], 0.0, [[0, 0, 0.0], [0, 0, 1.0]], 2 * math.sqrt(3) + math.pi / 3),
    ([0, 0], [-3, -3], 0.0, [[-1.5, -1.5, 1e-12], [-1.5, -1.5, 1.0]], one_obstacle_length([0, 0], [-3, -3], [-1.5, -1.5], 1.0)),
    ([0, 0], [-3, -3], 1e-12, [[-1.5, -1.5, 0.0], [-1.5, -1.5, 1.0]], one_obstacle_length([0, 0], [-3, -3], [-1.5, -1.5], 1.0 + 1e-12)),
    ([-3, 0.97], [3, 0.97], 0.0, [[0, 0, 1.0], [0, 0.95, 0.0]], one_obstacle_length([-3, 0.97], [3, 0.97], [0, 0], 1.0)),
    ([-3, 0.97], [3, 0.97], 0.0, [[0, 0, 1.0], [0, 0.95, 1e-12]], one_obstacle_length([-3, 0.97], [3, 0.97], [0, 0], 1.0)),
    ([-3, 0.97], [3, 0.97], 0.0, [[0, 0.95, 0.0], [0, 0, 1.0], [0.2, 0.1, 0.0]], one_obstacle_length([-3, 0.97], [3, 0.97], [0, 0], 1.0)),
]


@pytest.mark.parametrize("case", POINT_INSIDE, ids=[f"point_inside{k}" for k in range(len(POINT_INSIDE))])
def test_point_obstacle_inside_a_disc_changes_nothing(case):
    """In the cases through (0, 0.95): the path S -> (0, 0.95) -> G, through the disc, is
    6.000133, shorter than the true 6.000300 around it, so a point obstacle lying inside
    another disc must not be a free node."""
    start, goal, R, obs, expected = case
    rec = record(start, goal, R, obs)
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    assert feasible and math.isclose(length, expected, rel_tol=1e-9), (length, expected)


def test_padded_slots_block_nothing():
    """A padded slot holds (0, 0) with radius 0; for R > 0 it must not act as a disc of radius R."""
    rec = record([-5, 0], [5, 0], 0.5, [[0, 3, 0.5]])
    alone = solve([rec])
    padded = solve([rec], capacity=6)
    assert math.isclose(alone.length[0], 10.0, rel_tol=1e-12)
    assert padded.length[0] == alone.length[0]


# ----------------------------------------------------------------------------- against the grid


@pytest.mark.parametrize("k", range(len(CONSTRUCTED)), ids=[f"{CONSTRUCTED[k][0]['name']}{k}" for k in range(len(CONSTRUCTED))])
def test_constructed_scenes_against_the_grid(k):
    rec, is_resolved, expected, expected_length = CONSTRUCTED[k]
    if is_resolved:
        assert resolved(rec), "the scene was meant to be resolved"
    feasible, length = check_against_grid(rec, is_resolved)
    assert feasible == expected
    if expected_length is not None:
        assert length == expected_length or math.isclose(length, expected_length, rel_tol=1e-9), (length, expected_length)


@pytest.mark.parametrize("seed", range(12))
def test_random_scenes_against_the_grid(seed):
    check_against_grid(random_scene(seed), True)


@pytest.mark.parametrize("seed", range(12))
def test_random_rings_against_the_grid(seed):
    check_against_grid(random_ring_scene(seed), True)


def test_random_rings_include_both_answers():
    answers = {solve_one(random_ring_scene(seed))[0] for seed in range(12)}
    assert answers == {True, False}


@pytest.mark.parametrize("seed", range(12, 60))
def test_more_random_scenes_against_the_grid(seed):
    check_against_grid(random_scene(seed) if seed % 2 else random_ring_scene(seed), True)


# ----------------------------------------------------------------------------- gaps narrower than a cell


@pytest.mark.parametrize("delta", [1e-3, 1e-6])
@pytest.mark.parametrize("closed", [True, False])
def test_sub_cell_gap_just_above_2R_is_a_passage(delta, closed):
    """Inflated gap delta > 0: the straight line y = 0 clears both gap discs by delta / 2."""
    rec = wall_scene(delta, closed)
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    assert feasible and math.isclose(length, 10.0, rel_tol=1e-12)


@pytest.mark.parametrize("delta", [-1e-3, -1e-6])
def test_sub_cell_gap_just_below_2R_is_closed(delta):
    """Closed box, gap discs overlapping by |delta|: no way through."""
    feasible, length, sp = solve_one(wall_scene(delta, True))
    assert not feasible and length == math.inf


@pytest.mark.parametrize("offset", [100.0, 1000.0])
@pytest.mark.parametrize("delta", [-1e-5, -1e-6])
def test_sub_cell_gap_just_below_2R_is_closed_far_from_the_origin(delta, offset):
    """The same closed box moved by (offset, offset): an overlap of 1e-6 is still seven
    orders of magnitude above float64 rounding at 1e3, so the box stays closed."""
    rec = wall_scene(delta, True)
    moved = {**rec, "start": [v + offset for v in rec["start"]], "goal": [v + offset for v in rec["goal"]],
             "obstacles": [[ob[0] + offset, ob[1] + offset, ob[2]] for ob in rec["obstacles"]]}
    feasible, length, _ = solve_one(moved)
    assert not feasible and length == math.inf


@pytest.mark.parametrize("delta", [-1e-3, -1e-6])
def test_sub_cell_gap_just_below_2R_in_an_open_wall_goes_around(delta):
    """Open wall: the path goes around the wall's end, which the gap discs do not touch, so
    its length is the one with a wide overlap (-0.2), itself checked against the grid."""
    rec = wall_scene(delta, False)
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    wide_feasible, wide = check_against_grid(wall_scene(-0.2, False), True)
    assert feasible and wide_feasible
    assert math.isclose(length, wide, rel_tol=1e-9), (length, wide)
    assert length > 15.0


def test_gap_of_exactly_2R_is_a_passage():
    """Inflated discs touching at (5, 0): the touching point is free (closed free space)."""
    rec = wall_scene(0.0, True)
    c, rho = _xyr(rec)
    assert (np.hypot(*(c[:2] - [5.0, 0.0]).T) == rho[:2]).all()  # touching exactly, in floats
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    assert feasible and math.isclose(length, 10.0, rel_tol=1e-12)


def test_gap_of_exactly_2R_with_a_bend():
    """Start (0, 1), goal (10, -1) through the touching point (5, 0): tangent from the start
    to the upper disc (centre (5, 1), rho 1, start 5 away), its arc down to (5, 0) (sweep
    asin(1/5)), then the mirror image on the lower disc: 2 (sqrt(24) + asin(0.2))."""
    rec = wall_scene(0.0, True, start=(0, 1), goal=(10, -1))
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    assert feasible
    assert math.isclose(length, 2 * (math.sqrt(24) + math.asin(0.2)), rel_tol=1e-9), length
    assert any(np.allclose(p.end, [5, 0], atol=1e-9) for p in sp.pieces[0])


# ----------------------------------------------------------------------------- properties

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

coord = st.floats(-6, 6, allow_nan=False, allow_infinity=False)
obstacle = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.0, 2.0))
robot = st.floats(0.0, 0.6)


def _clear(p, obs, R, margin=1e-6):
    return all(math.hypot(p[0] - x, p[1] - y) - r - R > margin for x, y, r in obs)


@st.composite
def ring_scenes(draw):
    """A ring of discs around the start, whole or with up to three left out: enclosed or not."""
    R = draw(st.floats(0.05, 0.4))
    n = draw(st.integers(10, 16))
    ring_r = draw(st.floats(2.0, 3.0))
    left_out = draw(st.one_of(st.just(set()), st.sets(st.integers(0, n - 1), max_size=3)))
    obs = []
    for k in range(n):
        if k in left_out:
            continue
        t = 2 * math.pi * (k + draw(st.floats(-0.2, 0.2))) / n
        obs.append([ring_r * math.cos(t), ring_r * math.sin(t), draw(st.floats(0.5, 1.1))])
    goal = (draw(st.floats(5, 8)), draw(st.floats(-3, 3)))
    obs = [ob for ob in obs if _clear((0, 0), [ob], R, RESOLVE) and _clear(goal, [ob], R, RESOLVE)]
    return record((0, 0), goal, R, obs)


@st.composite
def open_scenes(draw, max_obstacles=9):
    """Discs anywhere near the origin, start and goal anywhere: mostly straight lines."""
    R = draw(robot)
    start = (draw(coord), draw(coord))
    goal = (draw(coord), draw(coord))
    assume(math.hypot(goal[0] - start[0], goal[1] - start[1]) > 1e-3)
    obs = draw(st.lists(obstacle, max_size=max_obstacles))
    obs = [ob for ob in obs if _clear(start, [ob], R) and _clear(goal, [ob], R)]
    return record(start, goal, R, obs)


@st.composite
def crossing_scenes(draw, max_obstacles=9):
    """Discs in the middle, start on the left and goal on the right: paths wrap discs."""
    R = draw(robot)
    start = (draw(st.floats(-6, -2.5)), draw(st.floats(-4, 4)))
    goal = (draw(st.floats(2.5, 6)), draw(st.floats(-4, 4)))
    obs = draw(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(0.0, 1.8)), min_size=1, max_size=max_obstacles))
    obs = [ob for ob in obs if _clear(start, [ob], R) and _clear(goal, [ob], R)]
    return record(start, goal, R, obs)


def scenes():
    return st.one_of(open_scenes(), crossing_scenes(), ring_scenes())


def nondegenerate(rec, eps=1e-6) -> bool:
    """No two inflated discs within eps of touching (externally): feasibility cannot flip
    under a rounding-sized change."""
    c, rho = _xyr(rec)
    for i in range(len(rho)):
        for j in range(i + 1, len(rho)):
            if abs(math.hypot(*(c[i] - c[j])) - rho[i] - rho[j]) < eps:
                return False
    return True


@SETTINGS
@given(scenes())
def test_property_paths_are_valid(rec):
    sp = solve([rec])
    check_path(sp, 0, rec)


@SETTINGS
@given(scenes(), obstacle)
def test_property_adding_an_obstacle_never_shortens(rec, extra):
    R = rec["robot_radius"]
    assume(_clear(rec["start"], [extra], R) and _clear(rec["goal"], [extra], R))
    more = {**rec, "obstacles": rec["obstacles"] + [list(extra)]}
    sp = solve([rec, more])
    check_path(sp, 1, more)
    if sp.feasible[1]:
        assert sp.feasible[0]
        assert sp.length[1] >= sp.length[0] * (1 - 1e-9)


@SETTINGS
@given(scenes())
def test_property_removing_an_obstacle_never_lengthens(rec):
    n = len(rec["obstacles"])
    assume(n >= 1)
    fewer = [{**rec, "obstacles": rec["obstacles"][:k] + rec["obstacles"][k + 1:]} for k in range(n)]
    sp = solve([rec] + fewer)
    for k in range(n):
        if sp.feasible[0]:
            assert sp.feasible[k + 1]
            assert sp.length[k + 1] <= sp.length[0] * (1 + 1e-9)


@SETTINGS
@given(scenes(), st.floats(-20, 20), st.floats(-20, 20), st.floats(-math.pi, math.pi))
def test_property_translation_and_rotation_keep_the_length(rec, dx, dy, angle):
    assume(nondegenerate(rec))
    cos, sin = math.cos(angle), math.sin(angle)

    def move(p):
        return [cos * p[0] - sin * p[1] + dx, sin * p[0] + cos * p[1] + dy]

    moved = {**rec, "start": move(rec["start"]), "goal": move(rec["goal"]), "obstacles": [move(ob[:2]) + [ob[2]] for ob in rec["obstacles"]]}
    assume(_clear(moved["start"], moved["obstacles"], rec["robot_radius"]) and _clear(moved["goal"], moved["obstacles"], rec["robot_radius"]))
    sp = solve([rec, moved])
    check_path(sp, 1, moved)
    assert sp.feasible[0] == sp.feasible[1]
    if sp.feasible[0]:
        assert math.isclose(sp.length[0], sp.length[1], rel_tol=1e-9), (sp.length[0], sp.length[1])




@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(ring_scenes())
def test_property_resolved_scenes_agree_with_the_fine_grid(rec):
    """Where the grid resolves the scene, infeasible means the fine grid finds no path, and
    feasible means it finds one no shorter than the exact length (less its measured error)."""
    assume(resolved(rec))
    feasible, length, sp = solve_one(rec)
    check_path(sp, 0, rec)
    ok, grid = grid_shortest(rec["start"], rec["goal"], rec["robot_radius"], rec["obstacles"], H[1])
    assert ok == feasible
    if feasible:
        assert length - GRID_BELOW * H[1] <= grid <= length + GRID_ABOVE * H[1]


# ----------------------------------------------------------------------------- pruning


def assert_same_paths(a, b):
    """Two ShortestPaths of the same scenarios agree to rounding."""
    np.testing.assert_array_equal(a.feasible, b.feasible)
    np.testing.assert_allclose(a.length[a.feasible], b.length[b.feasible], rtol=1e-12, atol=0)
    for s in np.nonzero(a.feasible)[0]:
        assert math.isclose(math.fsum(p.length for p in a.pieces[s]), math.fsum(p.length for p in b.pieces[s]), rel_tol=1e-12)


def covered_flags(rec):
    """(M,) which discs of ``rec`` the solver drops before it builds the graph."""
    from apfjax import tangent_graph

    c, rho = _xyr(rec)
    M = len(rho)
    present = np.ones((1, M), bool)
    return tangent_graph._covered(tangent_graph._pairs(c[None], rho[None], present, np.array([1e-12])))[0]


def pocket_scene(goal_inside_ring=False):
    """A disc whose boundary a ring of smaller discs covers, leaving a pocket around its
    centre that the ring does not reach: the large disc is redundant."""
    obs = [[0.0, 0.0, 1.0]] + ring((0.0, 0.0), 1.0, 12, 0.45)
    return record([-5.0, 0.3], [5.0, -0.2], 0.1, obs, "pocket")


def dense_cluster_scene(seed: int) -> dict:
    """Many overlapping discs in a small box (inner discs covered by their neighbours), as in BARN."""
    rng = np.random.default_rng(seed)
    R = 0.2
    obs = [[float(x), float(y), 0.3] for x, y in rng.uniform([-2, -2], [2, 2], size=(int(rng.integers(30, 60)), 2))]
    obs = [ob for ob in obs if _clear((-6, 0.5), [ob], R) and _clear((6, -0.5), [ob], R)]
    return record([-6.0, 0.5], [6.0, -0.5], R, obs, f"cluster{seed}")


def test_a_disc_whose_boundary_others_cover_is_dropped_and_the_path_stays():
    rec = pocket_scene()
    flags = covered_flags(rec)
    assert flags[0] and not flags[1:].any()
    pruned, unpruned = solve([rec]), apfjax.shortest_paths(apfjax.Scenarios.from_records([rec]), prune=False)
    assert pruned.feasible[0]
    assert_same_paths(pruned, unpruned)
    check_path(pruned, 0, rec)
    # dropping the disc by hand gives the same path: it never mattered
    alone = solve([dict(rec, obstacles=rec["obstacles"][1:])])
    assert_same_paths(pruned, alone)


def test_a_ring_with_a_gap_covers_nothing():
    rec = dict(pocket_scene(), obstacles=[[0.0, 0.0, 1.0]] + ring((0.0, 0.0), 1.0, 12, 0.45, skip=(3,)))
    assert not covered_flags(rec).any()


@pytest.mark.parametrize("seed", range(6))
def test_pruned_equals_unpruned_in_dense_clusters(seed):
    rec = dense_cluster_scene(seed)
    assert covered_flags(rec).sum() >= 3  # the construction does cover discs
    sc = apfjax.Scenarios.from_records([rec])
    pruned, unpruned = apfjax.shortest_paths(sc), apfjax.shortest_paths(sc, prune=False)
    assert_same_paths(pruned, unpruned)
    check_path(pruned, 0, rec)


def test_pruned_equals_unpruned_on_barn_worlds():
    from apfjax.worlds import barn

    recs = barn.records([0, 77, 150, 299])
    assert all(covered_flags(rec).sum() > 0 for rec in recs)
    sc = apfjax.Scenarios.from_records(recs)
    assert_same_paths(apfjax.shortest_paths(sc), apfjax.shortest_paths(sc, prune=False))


def test_pruned_equals_unpruned_on_the_constructed_and_ring_scenes():
    recs = [rec for rec, *_ in CONSTRUCTED] + [random_ring_scene(s) for s in range(8)] + [pocket_scene()]
    sc = apfjax.Scenarios.from_records(recs)
    assert_same_paths(apfjax.shortest_paths(sc), apfjax.shortest_paths(sc, prune=False))


# ----------------------------------------------------------------------------- batching


def test_batch_equals_one_by_one():
    """Several scenarios at once (padded to the largest count, and to a larger capacity,
    in another order) give what each gives alone. Straight lines through the origin would
    catch a padded slot at (0, 0) taken for a disc."""
    recs = [
        record([-5, 0], [5, 0], 0.5, []),
        record([-5, -1], [5, 1], 0.3, [[0, 2.5, 0.4]]),
        record([-4, 0], [6, 0.3], 0.2, [[1, 0, 0.8], [3, 1.2, 0.5], [3, -1.4, 0.6]]),
        wall_scene(0.2, False),
        wall_scene(-0.2, True),
        record([0, 0], [8, 1], 0.4, ring((0, 0), 3.0, 16, 0.6, skip=(8,))),
        random_scene(3),
        random_ring_scene(4),
    ]
    alone = [solve([rec]) for rec in recs]
    together = [solve(recs), solve(recs, capacity=max(len(r["obstacles"]) for r in recs) + 5)]
    order = np.random.default_rng(0).permutation(len(recs))
    shuffled = solve([recs[k] for k in order])
    assert len({bool(a.feasible[0]) for a in alone}) == 2
    for sp in together:
        for s, a in enumerate(alone):
            assert sp.feasible[s] == a.feasible[0]
            assert sp.length[s] == a.length[0] or math.isclose(sp.length[s], a.length[0], rel_tol=1e-12)
            np.testing.assert_allclose(sp.paths[s], a.paths[0], rtol=0, atol=1e-12)
            assert [p.kind for p in sp.pieces[s]] == [p.kind for p in a.pieces[0]]
    for s, k in enumerate(order):
        assert shuffled.feasible[s] == alone[k].feasible[0]
        assert shuffled.length[s] == alone[k].length[0] or math.isclose(shuffled.length[s], alone[k].length[0], rel_tol=1e-12)


def test_result_shapes():
    recs = [record([0, 0], [8, 1], 0.4, ring((0, 0), 3.0, 16, 0.6)), record([0, 0], [3, 0], 0.1, [[1.5, 0, 0.3]])]
    sp = solve(recs)
    assert sp.feasible.shape == (2,) and sp.feasible.dtype == bool
    assert sp.length.shape == (2,) and sp.length.dtype == np.float64
    assert len(sp.paths) == 2 and len(sp.pieces) == 2
    assert list(sp.feasible) == [False, True]
    for s, rec in enumerate(recs):
        check_path(sp, s, rec)
