"""The shortest-path reference: the tangent visibility graph of discs, solved by Dijkstra.

Free space of a scenario: robot centres ``x`` with ``|x - o_i| >= R + r_i`` for every
present obstacle (closed: touching is free; the planner's collision test is the strict
complement), in the unbounded plane. Inflate every obstacle by ``R`` and the robot is a
point. A shortest free path is a chain of straight segments tangent to the inflated discs
and arcs of their boundaries, so it lies in the graph whose nodes are start, goal and the
tangent points on each disc boundary and whose edges are

* the free tangent segments: start-goal, start-disc and goal-disc tangents, the outer
  and inner bitangents of every pair of discs;
* the free arcs between angularly consecutive tangent points of one disc.

"Free" means not entering the open interior of any inflated disc: a segment is free when
every disc centre is at least its radius from it; an arc of disc ``i`` is free when it
meets no open interval of the boundary that lies inside another disc. Overlapping discs
are therefore handled exactly (their outer bitangents bridge the notch where their
boundaries cross; the covered parts of each boundary carry no arc), and a ring of
overlapping discs around the start leaves the goal unreachable. Touching within a
relative ``TOLERANCE`` of the scene's scale counts as touching.

Everything is float64 NumPy, vectorised over a block of scenarios of similar obstacle
count; one ``scipy.sparse.csgraph.dijkstra`` call solves a whole block (its graphs are
disjoint, and ``min_only`` starts from every block's start at once).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from apfjax.scenarios import Scenarios, validate_scenarios

TOLERANCE = 1e-12  # relative to max(1, the scene's largest coordinate or radius)
ARC_STEP = math.radians(2.0)  # the drawn polyline samples arcs at least this finely
BLOCK_ELEMENTS = 4_000_000  # (segments x discs) per vectorised step: bounds temporary memory
NEAR = 8  # nearest discs of each end a segment is tested against first

_TWO_PI = 2.0 * math.pi
_PARTNER = np.array([1, 0, 2, 3])  # bitangent slot on disc j matching slot q on disc i (outer +/-, inner +/-)


class Piece(NamedTuple):
    """One piece of a shortest path, in travel order."""

    kind: str  # "segment" or "arc"
    start: np.ndarray  # (2,)
    end: np.ndarray  # (2,)
    length: float
    center: np.ndarray  # (2,) the arc's disc centre (NaN for a segment)
    radius: float  # the arc's radius, R + r_i (NaN for a segment)
    angle0: float  # where the arc starts, radians (NaN for a segment)
    sweep: float  # signed turn, radians, counter-clockwise > 0 (0 for a segment)


@dataclasses.dataclass(frozen=True, eq=False)
class ShortestPaths:
    """The reference for ``S`` scenarios.

    feasible: (S,) bool, a free path joins start and goal.
    length: (S,) float64, the shortest free path's length (``inf`` when infeasible).
    paths: S arrays (n, 2), the path as a polyline from start to goal with arcs sampled
    every ``ARC_STEP`` or finer ((0, 2) when infeasible).
    pieces: S tuples of :class:`Piece`, the exact path (empty when infeasible).
    """

    feasible: np.ndarray
    length: np.ndarray
    paths: list[np.ndarray]
    pieces: list[tuple[Piece, ...]]

    def __len__(self) -> int:
        return len(self.feasible)


def shortest_paths(scenarios: Scenarios, *, prune: bool = True) -> ShortestPaths:
    """The exact shortest free path of every scenario (see the module docstring).

    scenarios: :class:`~apfjax.scenarios.Scenarios`, ``S`` of them. Returns
    :class:`ShortestPaths`. Scenarios are grouped by obstacle count so that a block's
    padding stays small; results do not depend on the grouping. ``prune``: first drop the
    discs whose whole boundary lies inside other discs (the inner discs of dense clusters);
    the paths are the same either way, ``False`` is slower and there to check that.

    Raises :class:`~apfjax.errors.InputError` (``shortest_paths: scenarios: ...``) for what
    a scenario file may not hold (a non-finite coordinate, a negative radius, a start or
    goal touching an obstacle: :func:`apfjax.scenarios.validate_scenarios`), so that a
    scene the planner would refuse is never called feasible.
    """
    scenarios = validate_scenarios(scenarios, "shortest_paths")
    S = len(scenarios)
    counts = scenarios.obstacle_counts
    feasible = np.zeros(S, dtype=bool)
    length = np.full(S, np.inf)
    paths: list = [None] * S
    pieces: list = [None] * S
    for idx in _blocks(counts):
        for s, (ok, total, path, parts) in zip(idx, _solve_block(scenarios, idx, prune)):
            feasible[s], length[s], paths[s], pieces[s] = ok, total, path, parts
    return ShortestPaths(feasible, length, paths, pieces)


def _blocks(counts: np.ndarray) -> list[np.ndarray]:
    """Scenario indices grouped by obstacle count (ascending), each group small enough
    that its (bitangents x discs) work stays near BLOCK_ELEMENTS."""
    order = np.argsort(counts, kind="stable")
    out, current = [], []
    for s in order:
        m = int(counts[s])
        per = max(1, 4 * m * m * (m + 1) + 8 * m)
        if current and (len(current) + 1) * per > BLOCK_ELEMENTS:
            out.append(np.array(current))
            current = []
        current.append(s)
    if current:
        out.append(np.array(current))
    return out


def _compact(scenarios: Scenarios, idx: np.ndarray):
    """Present obstacles first, padded to the block's largest count: (c (B, M, 2), rho (B, M), present (B, M))."""
    mask = scenarios.obstacle_mask[idx]
    M = int(mask.sum(axis=1).max()) if len(idx) else 0
    order = np.argsort(~mask, axis=1, kind="stable")[:, :M]
    c = np.take_along_axis(scenarios.obstacle_xy[idx], order[..., None], axis=1)
    r = np.take_along_axis(scenarios.obstacle_radius[idx], order, axis=1)
    present = np.take_along_axis(mask, order, axis=1)
    rho = np.where(present, r + scenarios.robot_radius[idx, None], 0.0)
    return c, rho, present


def _segments_free(cb: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, rho: np.ndarray, present: np.ndarray,
                   tol: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """(C,) True where segment a->b ((C, 2) each, in scenario ``cb`` (C,) of the block)
    enters no open inflated disc (centres c (B, M, 2), radii rho (B, M), tol (B,)).

    Both ends must already be known free: then a disc blocks the segment exactly when its
    centre projects inside the segment at a distance below its radius. ``near`` (C, K):
    test only these discs of each segment's scenario (a cheap first pass).
    """
    C, M = len(cb), c.shape[1]
    free = np.ones(C, dtype=bool)
    if M == 0 or C == 0:
        return free
    d = b - a
    L = np.hypot(d[:, 0], d[:, 1])
    n = d / np.maximum(L, np.finfo(float).tiny)[:, None]
    limit = np.where(present, np.maximum(rho - tol[:, None], 0.0) ** 2, -1.0)  # (B, M)
    K = M if near is None else near.shape[1]
    step = max(1, BLOCK_ELEMENTS // (4 * K))
    for e0 in range(0, C, step):
        e = slice(e0, e0 + step)
        k = slice(None) if near is None else near[e]
        rows = cb[e] if near is None else cb[e, None]
        wx = c[rows, k, 0] - a[e, 0:1]  # (e, K)
        wy = c[rows, k, 1] - a[e, 1:2]
        nx, ny = n[e, 0:1], n[e, 1:2]
        along = wx * nx + wy * ny
        perp = wx * ny - wy * nx
        hit = (perp * perp < limit[rows, k]) & (along > 0.0) & (along < L[e, None])
        free[e] = ~hit.any(axis=1)
    return free


def _coverage(theta: np.ndarray, valid: np.ndarray, centre: np.ndarray, half: np.ndarray, covers: np.ndarray):
    """Which tangent points and arcs of each disc lie inside other discs.

    theta, valid: (B, M, P) tangent-point angles in [0, 2 pi) on disc i and which exist.
    centre, half, covers: (B, M, M) disc k covers the open arc of disc i within ``half``
    of angle ``centre`` (where covers; ``half`` < pi). Returns (B, M, P) arrays for each
    slot: ``inside`` (strictly inside a covered arc), ``after`` (the boundary just past it,
    counter-clockwise, is covered), ``starts_le``, ``starts_lt`` (covered arcs starting at
    or before / strictly before it), and (B, M) ``starts`` (covered arcs on the disc).

    The arcs' ends sorted once per disc, then a binary search per tangent point: O(log M)
    per point, not O(M).
    """
    B, M, P = theta.shape
    s = np.mod(centre - half, _TWO_PI)
    e = s + 2.0 * half
    wraps = covers & (e >= _TWO_PI)
    e = np.where(e >= _TWO_PI, e - _TWO_PI, e)
    init = wraps.sum(axis=2)  # (B, M): covered arcs that contain angle 0
    inf = np.inf
    n = covers.sum(axis=2)  # (B, M)
    starts = np.sort(np.where(covers, s, inf), axis=2).reshape(B * M, M)  # covered arcs last (inf)
    ends = np.sort(np.where(covers, e, inf), axis=2).reshape(B * M, M)
    points = np.where(valid, theta, inf).reshape(B * M, P)
    starts_lt, starts_le, ends_le = (np.empty((B * M, P), np.int64) for _ in range(3))
    for row in range(B * M):  # a binary search per point: ties count exactly, with no tolerance
        starts_lt[row] = np.searchsorted(starts[row], points[row], "left")
        starts_le[row] = np.searchsorted(starts[row], points[row], "right")
        ends_le[row] = np.searchsorted(ends[row], points[row], "right")
    starts_lt, starts_le, ends_le = (np.minimum(x.reshape(B, M, P), n[..., None]) for x in (starts_lt, starts_le, ends_le))
    inside = init[..., None] + starts_lt - ends_le > 0
    after = init[..., None] + starts_le - ends_le > 0
    return inside, after, starts_le, starts_lt, n


class _Pairs(NamedTuple):
    """(B, M, M) geometry of every ordered pair of discs (i, j) of a block ((B, M) for ``whole``)."""

    dij: np.ndarray  # centre distance
    gamma: np.ndarray  # direction from c_i to c_j
    safe: np.ndarray  # dij, at least the smallest positive float
    pair: np.ndarray  # both present, i != j
    cos_alpha: np.ndarray  # disc j covers the open arc of disc i within alpha of gamma (law of cosines)
    alpha: np.ndarray  # that half-angle, less the tolerance
    overlap: np.ndarray  # disc j covers a non-empty arc of disc i
    whole: np.ndarray  # (B, M): disc i lies inside another disc
    covers: np.ndarray  # overlap, less the discs j that hold disc i whole
    half: np.ndarray  # alpha below pi: the covered arcs as :func:`_coverage` takes them


def _pairs(c: np.ndarray, rho: np.ndarray, present: np.ndarray, tol: np.ndarray) -> _Pairs:
    """The pair geometry of discs with centres c (B, M, 2), radii rho (B, M), tolerance tol (B,)."""
    tiny = np.finfo(float).tiny
    M = rho.shape[1]
    tol3 = tol[:, None, None]
    dv = c[:, None, :, :] - c[:, :, None, :]  # [b, i, j] = c_j - c_i
    dij = np.hypot(dv[..., 0], dv[..., 1])
    gamma = np.arctan2(dv[..., 1], dv[..., 0])
    ri, rj = rho[:, :, None], rho[:, None, :]
    pair = present[:, :, None] & present[:, None, :] & ~np.eye(M, dtype=bool)
    safe = np.maximum(dij, tiny)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):  # padded slots (radius 0) are masked below
        cos_alpha = (dij ** 2 + ri ** 2 - rj ** 2) / (2.0 * safe * ri)
    cos_alpha = np.where(dij > tol3, cos_alpha, np.where(rj > ri + tol3, -1.0, 1.0))
    alpha = np.arccos(np.clip(cos_alpha, -1.0, 1.0)) - tol3 / np.maximum(ri, tiny)
    overlap = pair & (dij < ri + rj - tol3) & (alpha > 0)
    whole = (overlap & (cos_alpha <= -1.0)).any(axis=2)
    return _Pairs(dij, gamma, safe, pair, cos_alpha, alpha, overlap, whole, overlap & (cos_alpha > -1.0),
                  np.minimum(alpha, math.pi - 1e-12))


def _covered(g: _Pairs) -> np.ndarray:
    """(B, M) the discs whose whole boundary lies in the open union of the other discs.

    Dropping all of them changes no shortest path: a free path never enters one (it would
    cross its boundary, which lies inside another disc), and what they hold beyond the
    other discs is a pocket cut off from free space (a path out of it would leave the
    dropped discs' union through the boundary of one of them, inside a disc that stays).
    Open arcs cover a circle exactly when the first point of each lies strictly inside
    another.
    """
    first = np.mod(g.gamma - g.half, _TWO_PI)
    inside = _coverage(first, g.covers, g.gamma, g.half, g.covers)[0]
    return g.whole | (g.covers.any(axis=2) & ~(g.covers & ~inside).any(axis=2))


def _solve_block(scenarios: Scenarios, idx: np.ndarray, prune: bool = True):
    """Yields (feasible, length, polyline, pieces) for each scenario of ``idx``, in order."""
    from scipy.sparse import csr_array
    from scipy.sparse.csgraph import dijkstra

    tiny = np.finfo(float).tiny
    c, rho, present = _compact(scenarios, idx)
    start, goal = scenarios.start[idx], scenarios.goal[idx]
    B, M = rho.shape
    scale = np.maximum(1.0, np.maximum(np.abs(np.concatenate([start, goal], axis=1)).max(axis=1),
                                       np.abs(c).max(axis=(1, 2), initial=0.0) + rho.max(axis=1, initial=0.0)))
    tol = TOLERANCE * scale  # (B,)
    tol3 = tol[:, None, None]
    present = present & (rho > tol[:, None])  # a disc of radius 0 (point robot, point obstacle) blocks nothing
    rho = np.where(present, rho, 0.0)
    g = _pairs(c, rho, present, tol)
    if prune and M > 1:  # drop the discs that others cover: fewer tangents, the same paths
        kept = present & ~_covered(g)
        if (kept != present).any():
            M = int(kept.sum(axis=1).max())
            order = np.argsort(~kept, axis=1, kind="stable")[:, :M]
            c = np.take_along_axis(c, order[..., None], axis=1)
            present = np.take_along_axis(kept, order, axis=1)
            rho = np.where(present, np.take_along_axis(rho, order, axis=1), 0.0)
            g = _pairs(c, rho, present, tol)

    # Nodes: per scenario [start, goal, then P tangent slots on each of the M discs]:
    # slot 0/1 the start's tangents (+/-), 2/3 the goal's, 4 + 4j + q the bitangents with disc j
    # (q: outer +, outer -, inner +, inner -).
    P = 4 + 4 * M
    N = 2 + M * P
    theta = np.zeros((B, M, P))
    valid = np.zeros((B, M, P), dtype=bool)
    blocked_end = np.zeros(B, dtype=bool)  # start or goal inside a disc (never for validated scenarios)
    for k, p in enumerate((start, goal)):
        v = p[:, None, :] - c  # (B, M, 2)
        d = np.hypot(v[..., 0], v[..., 1])
        beta = np.arctan2(v[..., 1], v[..., 0])
        a = np.arccos(np.clip(rho / np.maximum(d, tiny), -1.0, 1.0))
        theta[:, :, 2 * k], theta[:, :, 2 * k + 1] = beta + a, beta - a
        outside = d >= rho - tol[:, None]
        valid[:, :, 2 * k] = valid[:, :, 2 * k + 1] = present & outside
        blocked_end |= (present & ~outside).any(axis=1)
    dij, gamma, safe, pair = g.dij, g.gamma, g.safe, g.pair
    ri, rj = rho[:, :, None], rho[:, None, :]
    with np.errstate(over="ignore"):  # coincident centres: the ratios overflow to inf, clipped (and masked below)
        a_out = np.arccos(np.clip((ri - rj) / safe, -1.0, 1.0))
        a_in = np.arccos(np.clip((ri + rj) / safe, -1.0, 1.0))
    outer = pair & (dij > np.abs(ri - rj))
    inner = pair & (dij >= ri + rj - tol3)
    bt = np.stack([gamma + a_out, gamma - a_out, gamma + a_in, gamma - a_in], axis=-1)  # (B, M, M, 4)
    theta[:, :, 4:] = bt.reshape(B, M, 4 * M)
    valid[:, :, 4:] = np.stack([outer, outer, inner, inner], axis=-1).reshape(B, M, 4 * M)
    theta = np.mod(theta, _TWO_PI)
    theta = np.where(theta >= _TWO_PI, 0.0, theta)  # mod of a tiny negative angle rounds up to 2 pi

    # Disc k covers the open arc of disc i within alpha of the direction gamma[i, k] (law of cosines).
    whole = g.whole
    inside, after, starts_le, starts_lt, n_starts = _coverage(theta, valid, gamma, g.half, g.covers)
    free_node = valid & ~inside & ~whole[..., None]
    point = c[:, :, None, :] + rho[:, :, None, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)  # (B, M, P, 2)

    def node(i, p):
        return 2 + i * P + p

    # Segments: (u, v) node numbers within a scenario, endpoints (B, E, 2), both ends free (B, E).
    us, vs, a_pts, b_pts, ok = [np.array([0])], [np.array([1])], [start[:, None]], [goal[:, None]], [np.ones((B, 1), bool)]
    disc = np.arange(M)
    for k, p in enumerate((start, goal)):
        for q in (2 * k, 2 * k + 1):
            us.append(np.full(M, k))
            vs.append(node(disc, q))
            a_pts.append(np.broadcast_to(p[:, None], (B, M, 2)))
            b_pts.append(point[:, :, q])
            ok.append(free_node[:, :, q])
    iu, ju = np.triu_indices(M, 1)
    for q in range(4):
        sq, sp = 4 + 4 * ju + q, 4 + 4 * iu + _PARTNER[q]
        us.append(node(iu, sq))
        vs.append(node(ju, sp))
        a_pts.append(point[:, iu, sq])
        b_pts.append(point[:, ju, sp])
        ok.append(free_node[:, iu, sq] & free_node[:, ju, sp])
    seg_u, seg_v = np.concatenate(us), np.concatenate(vs)
    seg_ok = np.concatenate(ok, axis=1) & ~blocked_end[:, None]
    sb, se = np.nonzero(seg_ok)
    seg_a, seg_b = np.concatenate(a_pts, axis=1)[sb, se], np.concatenate(b_pts, axis=1)[sb, se]
    if M > 2 * NEAR:  # most bitangents are blocked next to one of their discs: test those neighbours first
        neighbours = np.argsort(np.where(pair, dij, np.inf), axis=2)[:, :, :NEAR]  # (B, M, NEAR)
        ends = np.concatenate([np.zeros(1 + 4 * M, np.int64), np.tile(disc, 4), np.tile(iu, 4)]), np.concatenate(
            [np.zeros(1, np.int64), np.tile(disc, 4), np.tile(ju, 4)])
        near = np.concatenate([neighbours[sb, ends[0][se]], neighbours[sb, ends[1][se]]], axis=1)
        first = _segments_free(sb, seg_a, seg_b, c, rho, present, tol, near)
        sb, se, seg_a, seg_b = sb[first], se[first], seg_a[first], seg_b[first]
    free = _segments_free(sb, seg_a, seg_b, c, rho, present, tol)
    sb, se, seg_a, seg_b = sb[free], se[free], seg_a[free], seg_b[free]
    seg_w = np.hypot(*(seg_b - seg_a).T)

    # Arcs: angularly consecutive slots of each disc (valid ones, by angle), free of other discs.
    key = np.where(valid, theta, np.inf)
    order = np.argsort(key, axis=2, kind="stable")  # (B, M, P): valid slots first, by angle
    n_valid = valid.sum(axis=2)  # (B, M)
    rank = np.arange(P)
    last = rank + 1 >= n_valid[..., None]
    nxt = np.take_along_axis(order, np.where(last, 0, rank + 1), axis=2)
    th0 = np.take_along_axis(theta, order, axis=2)
    sweep = np.mod(np.take_along_axis(theta, nxt, axis=2) - th0, _TWO_PI)

    def at(x, slots):
        return np.take_along_axis(x, slots, axis=2)

    between = np.where(last, n_starts[..., None] - at(starts_le, order) + at(starts_lt, nxt), at(starts_lt, nxt) - at(starts_le, order))
    arc_ok = ((rank < n_valid[..., None]) & (order != nxt) & ~whole[..., None] & at(free_node, order) & at(free_node, nxt)
              & ~at(after, order) & (between == 0) & ~blocked_end[:, None, None])
    ab, ai, ar = np.nonzero(arc_ok)
    arc_u, arc_v = node(ai, order[ab, ai, ar]), node(ai, nxt[ab, ai, ar])
    arc_w = rho[ab, ai] * sweep[ab, ai, ar]

    # One graph for the block: scenario b's nodes are b * N + (0 .. N-1).
    u = np.concatenate([sb * N + seg_u[se], ab * N + arc_u])
    v = np.concatenate([sb * N + seg_v[se], ab * N + arc_v])
    w = np.concatenate([seg_w, arc_w])
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    best = np.lexsort((w, hi, lo))  # per node pair, the shortest edge first (two arcs can join the same two nodes)
    first = np.ones(len(best), dtype=bool)
    first[1:] = (lo[best][1:] != lo[best][:-1]) | (hi[best][1:] != hi[best][:-1])
    keep = best[first]
    graph = csr_array((np.maximum(w[keep], tiny), (lo[keep], hi[keep])), shape=(B * N, B * N))
    dist, pred, _ = dijkstra(graph, directed=False, indices=np.arange(B) * N, min_only=True, return_predecessors=True)
    pair_key = lo[keep].astype(np.int64) * (B * N) + hi[keep]  # sorted, as keep is

    for b in range(B):
        g = b * N + 1
        if blocked_end[b] or not np.isfinite(dist[g]):
            yield False, math.inf, np.zeros((0, 2)), ()
            continue
        chain = [g]
        while chain[-1] != b * N:
            chain.append(int(pred[chain[-1]]))
        chain.reverse()
        parts = []
        for x, y in zip(chain[:-1], chain[1:]):
            e = int(keep[np.searchsorted(pair_key, min(x, y) * (B * N) + max(x, y))])
            px, py = _node_point(x - b * N, start[b], goal[b], point[b], P), _node_point(y - b * N, start[b], goal[b], point[b], P)
            if e < len(seg_w):
                if np.any(px != py):
                    parts.append(Piece("segment", px, py, float(np.hypot(*(py - px))), np.full(2, np.nan), math.nan, math.nan, 0.0))
                continue
            i, s0 = divmod(int(u[e]) - b * N - 2, P)
            turn = float(w[e] / rho[b, i])
            if turn == 0.0:
                continue
            forward = x == int(u[e])
            a0 = float(theta[b, i, s0]) if forward else float(theta[b, i, s0] + turn)
            parts.append(Piece("arc", px, py, float(w[e]), c[b, i].copy(), float(rho[b, i]), a0, turn if forward else -turn))
        yield True, math.fsum(p.length for p in parts), polyline(start[b], parts), tuple(parts)


def _node_point(n: int, start: np.ndarray, goal: np.ndarray, points: np.ndarray, P: int) -> np.ndarray:
    """(2,) the position of per-scenario node ``n`` (points: (M, P, 2) tangent points)."""
    if n == 0:
        return start.copy()
    if n == 1:
        return goal.copy()
    i, s = divmod(n - 2, P)
    return points[i, s].copy()


def polyline(start: np.ndarray, parts: list[Piece]) -> np.ndarray:
    """(n, 2) the path drawn: segment ends, and arcs sampled every ARC_STEP or finer."""
    out = [start[None, :]]
    for p in parts:
        if p.kind == "arc":
            n = max(1, math.ceil(abs(p.sweep) / ARC_STEP))
            t = p.angle0 + p.sweep * np.arange(1, n) / n
            out.append(p.center + p.radius * np.stack([np.cos(t), np.sin(t)], axis=1))
        out.append(p.end[None, :])
    return np.concatenate(out, axis=0)
