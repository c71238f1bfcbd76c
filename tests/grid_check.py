"""An independent grid check of the exact shortest paths (apfjax.shortest_paths).

Fast marching (scikit-fmm) on a uniform grid, float64, one scenario at a time. It shares
nothing with the tangent visibility graph: no tangents, no arcs, only free grid nodes and
the eikonal equation ``|grad d| = 1`` solved on them.

What it can and cannot see: a passage narrower than about one cell may be lost (or, at an
overlap of two inflated discs thinner than a cell, a false one may open), so the grid is a
check of the exact method, never a reference for sub-cell geometry. Tests compare the two
only where the geometry is resolved (see tests/test_shortest_paths.py).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.ndimage
import skfmm

# 4-connectivity: the cross-shaped structuring element. It is the stencil of the fast
# marching update (each node is updated from its axis neighbours only), so "same
# component" and "finite arrival time" are one relation, and it never links two free nodes
# diagonally across the corner of an obstacle (8-connectivity would, and leak through a
# wall one cell thick).
CONNECTIVITY = scipy.ndimage.generate_binary_structure(2, 1)
MARGIN_CELLS = 4  # free cells around the bounding box, so the path can hug the outermost discs
SEED_CELLS = 1.5  # radius, in cells, of the little disc around start (and goal) that ties the point to grid nodes


def _segment_clearance(p: np.ndarray, q: np.ndarray, centres: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """For segments p[k] -> q (p: (K, 2), q: (2,)), the least of |x - c_i| - rho_i over
    the segment and the obstacles, (K,). Empty obstacle list: +inf."""
    if len(rho) == 0:
        return np.full(len(p), np.inf)
    d = q[None, :] - p  # (K, 2)
    dd = np.maximum((d * d).sum(axis=1), 1e-300)
    rel = centres[None, :, :] - p[:, None, :]  # (K, M, 2)
    t = np.clip((rel * d[:, None, :]).sum(axis=2) / dd[:, None], 0.0, 1.0)
    near = p[:, None, :] + t[..., None] * d[:, None, :]
    return (np.hypot(*(near - centres[None]).transpose(2, 0, 1)) - rho[None]).min(axis=1)


def _seeds(point: np.ndarray, x: np.ndarray, y: np.ndarray, h: float, free: np.ndarray, centres, rho) -> tuple[np.ndarray, np.ndarray]:
    """Free nodes within SEED_CELLS * h of ``point`` that see it along a free segment:
    (index array (K, 2), their coordinates (K, 2))."""
    r0 = SEED_CELLS * h
    i0 = int(np.floor((point[0] - x[0]) / h))
    j0 = int(np.floor((point[1] - y[0]) / h))
    ii, jj = np.meshgrid(np.arange(i0 - 2, i0 + 4), np.arange(j0 - 2, j0 + 4), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    xy = np.stack([x[ii], y[jj]], axis=1)
    keep = (np.hypot(*(xy - point).T) < r0) & free[ii, jj]
    ii, jj, xy = ii[keep], jj[keep], xy[keep]
    keep = _segment_clearance(xy, point, centres, rho) >= 0.0
    return np.stack([ii[keep], jj[keep]], axis=1), xy[keep]


def grid_shortest(start, goal, R: float, obstacles_xyr, h: float) -> tuple[bool, float]:
    """Shortest free path from ``start`` to ``goal`` for a disc robot of radius ``R`` among
    discs ``obstacles_xyr`` (rows ``[x, y, r, ...]``; extra columns ignored), on a grid of
    step ``h``: ``(feasible, length)``, length ``inf`` when not connected.

    Box: the bounding box of start, goal and the inflated discs (radius R + r_i), plus
    MARGIN_CELLS cells. That box suffices: a shortest path lies in the convex hull K of
    start, goal and the inflated discs, because the nearest-point projection onto a convex
    set is 1-Lipschitz (it never lengthens a path) and sends every point outside K onto the
    boundary of K, which no open inflated disc reaches (each lies in K's interior), so the
    projected path is still free.

    Free nodes: node (cell centre) at distance >= R + r_i from every centre (closed, as in
    the exact definition). Nodes within SEED_CELLS cells of start (of goal) that do not see
    start (goal) along a free segment are blocked too, so the seeding below cannot jump a
    thin wall.

    Feasibility: some start seed and some goal seed (the free nodes that see the point,
    within SEED_CELLS cells) lie in one 4-connected component of free nodes (CONNECTIVITY).

    Length: ``skfmm.distance`` (order 2 in the open, first order next to masked nodes) from
    the zero contour of ``|x - start| - r0``, r0 = SEED_CELLS * h, so that d(x) + r0 is the
    distance from start. At the goal: bilinear interpolation of d over the 4 surrounding
    nodes when all four are goal seeds, else the least d(c) + |goal - c| over the goal
    seeds c; plus r0.

    Expected error: O(h), from two sources. Free nodes are the free space eroded by up to
    h / sqrt(2) at the obstacle boundaries (the staircase), and the front marches along
    that staircase with the first-order error of the scheme next to masked nodes: together
    about +1.8 h per radian a path wraps. In the open the error is within about 0.25 h
    either way (still first order: the point source at start). The grid length is therefore
    mostly an over-estimate. Measured errors: tests/test_shortest_paths.py (the ``GRID_*``
    constants and the tests that check them against closed forms).
    """
    start = np.asarray(start, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    obs = np.array([list(ob)[:3] for ob in obstacles_xyr], dtype=np.float64).reshape(-1, 3)
    centres = obs[:, :2]
    rho = R + obs[:, 2]
    lo = np.vstack([start, goal, centres - rho[:, None]]).min(axis=0) - MARGIN_CELLS * h
    hi = np.vstack([start, goal, centres + rho[:, None]]).max(axis=0) + MARGIN_CELLS * h
    nx, ny = (np.ceil((hi - lo) / h).astype(int) + 1).tolist()
    x = lo[0] + h * np.arange(nx)
    y = lo[1] + h * np.arange(ny)
    X, Y = np.meshgrid(x, y, indexing="ij")
    free = np.ones((nx, ny), dtype=bool)
    for (cx, cy), rr in zip(centres, rho):  # each disc only over the nodes of its bounding box
        i = slice(max(int((cx - rr - x[0]) / h) - 1, 0), int((cx + rr - x[0]) / h) + 2)
        j = slice(max(int((cy - rr - y[0]) / h) - 1, 0), int((cy + rr - y[0]) / h) + 2)
        free[i, j] &= np.hypot(X[i, j] - cx, Y[i, j] - cy) >= rr

    r0 = SEED_CELLS * h
    s_idx, _ = _seeds(start, x, y, h, free, centres, rho)
    g_idx, _ = _seeds(goal, x, y, h, free, centres, rho)
    for point in (start, goal):  # block the nodes near the point that do not see it
        near = np.hypot(X - point[0], Y - point[1]) < r0
        seen = np.zeros_like(free)
        idx, _ = _seeds(point, x, y, h, free, centres, rho)
        seen[tuple(idx.T)] = True
        free &= ~near | seen
    if len(s_idx) == 0 or len(g_idx) == 0:
        return False, math.inf
    labels, _ = scipy.ndimage.label(free, structure=CONNECTIVITY)
    s_lab = set(labels[tuple(s_idx.T)].tolist())
    g_lab = set(labels[tuple(g_idx.T)].tolist())
    if not s_lab & g_lab:
        return False, math.inf

    phi = np.hypot(X - start[0], Y - start[1]) - r0
    d = skfmm.distance(np.ma.MaskedArray(phi, ~free), dx=h, order=2)
    dmask = np.ma.getmaskarray(d)
    dval = np.ma.getdata(d)
    g_set = {tuple(c) for c in g_idx.tolist()}
    i0 = int(np.floor((goal[0] - x[0]) / h))
    j0 = int(np.floor((goal[1] - y[0]) / h))
    corners = [(i0, j0), (i0 + 1, j0), (i0, j0 + 1), (i0 + 1, j0 + 1)]
    if all(c in g_set and not dmask[c] for c in corners):
        tx = (goal[0] - x[i0]) / h
        ty = (goal[1] - y[j0]) / h
        v = (dval[i0, j0] * (1 - tx) * (1 - ty) + dval[i0 + 1, j0] * tx * (1 - ty)
             + dval[i0, j0 + 1] * (1 - tx) * ty + dval[i0 + 1, j0 + 1] * tx * ty)
    else:
        cand = [dval[i, j] + math.hypot(goal[0] - x[i], goal[1] - y[j]) for i, j in g_set if not dmask[i, j]]
        if not cand:  # cannot happen: a goal seed shares the start's component
            raise AssertionError("goal seeds connected but not reached by fast marching")
        v = min(cand)
    return True, float(v + r0)


def one_obstacle_length(start, goal, centre, rho: float) -> float:
    """Closed form: the shortest path from start to goal around one disc of radius rho
    (start and goal outside it): two tangent segments and an arc, or the straight segment
    when that misses the open disc."""
    start, goal, centre = (np.asarray(v, dtype=np.float64) for v in (start, goal, centre))
    a = float(np.hypot(*(start - centre)))
    b = float(np.hypot(*(goal - centre)))
    u, v = start - centre, goal - centre
    phi = math.atan2(abs(u[0] * v[1] - u[1] * v[0]), float(u @ v))
    bracket = phi - math.acos(rho / a) - math.acos(rho / b)
    if bracket <= 0:
        return float(np.hypot(*(goal - start)))
    return math.sqrt(a * a - rho * rho) + math.sqrt(b * b - rho * rho) + rho * bracket
