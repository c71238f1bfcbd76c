"""The heading table and the potentials of docs/method.md, for one robot position.

Pure functions of one scenario (a :class:`~apfjax.scenarios.ScenarioBatch` without its
batch axis: start, goal (2,), robot_radius (), obstacle fields (M, ...)) and one parameter
point (:class:`~apfjax.params.Params` with scalar leaves); ``vmap`` batches them. ``K``
headings, ``M`` obstacle slots. The obstacle reductions are unrolled elementwise
expressions over the slots (a balanced tree of compare-select mins for the adaptive term,
an ordered sum for the traditional one), not ``jnp.min`` / ``jnp.sum`` over an obstacle
axis: XLA:CPU fuses them into one vectorised loop over headings, several times faster
than its reduction kernels.
Capacities above ``GROUP`` slots are folded over groups (:func:`fold_obstacles`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from apfjax.params import check_heading_count

if TYPE_CHECKING:
    from apfjax.params import Params
    from apfjax.scenarios import ScenarioBatch

RHO_MIN = 1e-9  # traditional variant: distances are clamped here (docs/method.md)


def heading_table(K: int = 120) -> np.ndarray:
    """(K, 2) float64 unit headings ``u_k = (cos 2πk/K, sin 2πk/K)``.

    When ``K % 4 == 0`` the table is exactly mirror-symmetric: the first quadrant is
    computed (axis vectors exact) and the rest filled by sign flips, so that
    ``u[K/2-k] == (-x_k, y_k)`` and ``u[K-k] == (x_k, -y_k)`` hold bit for bit and
    symmetric scenes tie exactly. Cast to the working dtype after building it.

    ``K``: an integer in ``[3, MAX_HEADINGS]`` (:mod:`apfjax.limits`), as ``Params.K``;
    anything else raises :class:`~apfjax.errors.InputError`.
    """
    check_heading_count(K, source="heading_table")
    K = int(K)
    if K % 4:
        theta = 2.0 * math.pi * np.arange(K) / K
        return np.stack([np.cos(theta), np.sin(theta)], axis=1)
    q = K // 4
    u = np.empty((K, 2))
    theta = 2.0 * math.pi * np.arange(q + 1) / K
    u[: q + 1, 0] = np.cos(theta)
    u[: q + 1, 1] = np.sin(theta)
    u[0] = (1.0, 0.0)
    u[q] = (0.0, 1.0)
    for k in range(q + 1, 2 * q + 1):  # second quadrant: mirror of the first in x
        u[k] = (-u[2 * q - k, 0], u[2 * q - k, 1])
    for k in range(2 * q + 1, K):  # lower half: mirror of the upper in y
        u[k] = (u[K - k, 0], -u[K - k, 1])
    return u


def attractive(p, scenario: ScenarioBatch, params: Params, headings):
    """(K,) ``w_a * |goal - c_k|^2`` at the candidates ``c_k = p + lam u_k``.

    Expanded as ``w_a (|g - p|^2 + lam^2) - 2 w_a lam u_k.(g - p)``: two multiply-adds
    per heading instead of forming the (K, 2) candidates. p: (2,), headings: (K, 2).
    """
    lam, w_a = params.lam, params.w_a
    d = scenario.goal - p
    offset = w_a * (d[0] * d[0] + d[1] * d[1] + lam * lam)
    slope = (-2.0 * w_a * lam) * d
    return offset + slope[0] * headings[:, 0] + slope[1] * headings[:, 1]


def adaptive_exponent(p, scenario: ScenarioBatch, params: Params, headings):
    """(K,) ``min_i (|c_k - o_i|^2 - R^2 - r_i^2) / (sigma s_i)^2`` over present obstacles.

    ``+inf`` where no obstacle is present, so ``exp(-x)`` is then 0. Uses
    ``|c_k - o_i|^2 = |p - o_i|^2 + 2 lam u_k.(p - o_i) + lam^2`` so that each
    (heading, obstacle) pair costs two multiply-adds and a min (docs/method.md, numerics):
    :func:`exponent_min` of :func:`exponent_terms`.

    p: (2,), headings: (K, 2); the scenario's obstacle_xy: (M, 2), its other obstacle
    fields: (M,).
    """
    return exponent_min(*exponent_terms(p, scenario, params), headings)


def exponent_terms(p, scenario: ScenarioBatch, params: Params):
    """((M,), (M,), (M,)): each obstacle slot's exponent at heading ``u`` is
    ``base + slope_x u_x + slope_y u_y``; ``+inf``, 0, 0 for an absent slot. p: (2,)."""
    d = p - scenario.obstacle_xy  # (M, 2)
    return exponent_columns(d[:, 0], d[:, 1], scenario.obstacle_radius, scenario.obstacle_influence, scenario.obstacle_mask,
                            scenario.robot_radius, params.lam, params.sigma)


def exponent_columns(dx, dy, radius, influence, mask, robot_radius, lam, sigma):
    """(base, slope_x, slope_y) of :func:`exponent_terms` from ``p - o`` per slot (dx, dy),
    elementwise in any layout (the slots of one lane, or slot-major rows of lanes): the one
    expression of the exponent's terms, so every caller gets the same bits."""
    inv_width2 = 1.0 / (sigma * influence) ** 2
    base = (dx * dx + dy * dy + lam * lam - robot_radius * robot_radius - radius * radius) * inv_width2
    two_lam = 2.0 * lam
    # Padded slots: +inf offset and zero slope, so they never win the min and never
    # make NaNs from whatever coordinates the padding holds.
    return (jnp.where(mask, base, jnp.inf), jnp.where(mask, two_lam * dx * inv_width2, 0.0),
            jnp.where(mask, two_lam * dy * inv_width2, 0.0))


def exponent_min(base, slope_x, slope_y, headings):
    """(K,) ``min_i base_i + slope_x_i u_x + slope_y_i u_y`` over the slots (M,) of the
    columns, ``+inf`` with none; headings: (K, 2)."""
    K = headings.shape[0]
    dtype = headings.dtype
    if base.shape[0] == 0:
        return jnp.full((K,), jnp.inf, dtype=dtype)
    ux, uy = headings[:, 0], headings[:, 1]

    def group_min(x, base, slope_x, slope_y):  # one group's (G,) columns
        terms = [b + sx * ux + sy * uy for b, sx, sy in zip(rows(base), rows(slope_x), rows(slope_y))]
        return select_min(x, tree_min(terms))

    return fold_obstacles(group_min, jnp.full((K,), jnp.inf, dtype=dtype), (base, slope_x, slope_y), (jnp.inf, 0.0, 0.0))


GROUP = 32  # obstacle slots unrolled per step of the obstacle fold


def fold_obstacles(fn, init, columns, padding):
    """``fn(carry, *columns)`` folded over the obstacle slots; columns: a tuple of (M,)
    arrays, one value per slot.

    Up to ``GROUP`` slots are unrolled in one call of ``fn``. More are cut into equal
    groups of at most ``GROUP`` (the last padded with ``padding``, one value per column
    that makes a slot change nothing) and folded in slot order by a ``fori_loop``, so
    that the compiled program, and its compile time, stays the size of one group
    whatever the capacity.
    """
    M = columns[0].shape[0]
    if M <= GROUP:
        return fn(init, *columns)
    n = -(-M // GROUP)
    size = -(-M // n)
    columns = [jnp.concatenate([c, jnp.full((n * size - M,), v, c.dtype)]) for c, v in zip(columns, padding)]
    # Groups are sliced in place (a scan over stacked groups would, under vmap,
    # transpose the whole (batch, M) block every step).
    return jax.lax.fori_loop(
        0, n, lambda g, carry: fn(carry, *(jax.lax.dynamic_slice_in_dim(c, g * size, size) for c in columns)), init)


def rows(a):
    """The ``a.shape[0]`` rows of ``a`` as a list (one split: cheap to trace)."""
    return [r[0] for r in jnp.split(a, a.shape[0])] if a.shape[0] > 1 else [a[0]]


def tree_min(terms):
    """Elementwise min of a list of equal-shape arrays as a balanced tree of
    :func:`select_min`: XLA fuses it into one loop, and the tree's dependency chains
    are ``log2(len)`` long instead of ``len``, so the CPU overlaps the links."""
    return tree_reduce(terms, select_min)


def tree_reduce(terms, combine):
    """``combine`` folded over a list as a balanced tree, neighbours first (so an
    order-sensitive combine sees the terms in order): see :func:`tree_min`."""
    while len(terms) > 1:
        pairs = [combine(terms[j], terms[j + 1]) for j in range(0, len(terms) - 1, 2)]
        terms = pairs + ([terms[-1]] if len(terms) % 2 else [])
    return terms[0]


def select_min(a, b):
    """Elementwise ``min(a, b)`` for NaN-free inputs, as a compare and a select.

    ``jnp.minimum`` must propagate NaNs, which XLA:CPU compiles to four vector
    instructions (min, compare-unordered, two blends); a compare and a select become
    one (LLVM emits a plain ``vminps``).
    The inputs here are finite or ``+inf`` (scenarios are validated), where both give
    the same value.
    """
    return jax.lax.select(a < b, a, b)


def adaptive_obstacle(exponent, w2cur):
    """(K,) ``w2cur * exp(-exponent)``; exactly 0 when ``w2cur == 0`` (no 0 * inf)."""
    return jnp.where(w2cur > 0, w2cur * jnp.exp(-exponent), 0.0)


def traditional_obstacle(p, scenario: ScenarioBatch, params: Params, headings):
    """(K,) Khatib potential ``sum_i 1/2 eta (1/rho_i - 1/rho0_i)^2`` where ``rho_i <= rho0_i``.

    ``rho_i = max(|c_k - o_i| - r_i - R, 1e-9)``, ``rho0_i = rho0 * s_i``. Shapes as
    :func:`adaptive_exponent`.
    """
    lam, eta, rho0 = params.lam, params.eta, params.rho0
    robot_radius, obstacle_xy, obstacle_radius = scenario.robot_radius, scenario.obstacle_xy, scenario.obstacle_radius
    obstacle_influence, obstacle_mask = scenario.obstacle_influence, scenario.obstacle_mask
    K = headings.shape[0]
    M = obstacle_xy.shape[0]
    dtype = headings.dtype
    total = jnp.zeros((K,), dtype=dtype)
    if M == 0:
        return total
    d = p - obstacle_xy  # (M, 2)
    base = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + lam * lam  # (M,)
    slope = (2.0 * lam) * d  # (M, 2)
    reach = rho0 * obstacle_influence  # (M,)
    gap = obstacle_radius + robot_radius  # (M,)
    ux = headings[:, 0]
    uy = headings[:, 1]

    def group_sum(total, *columns):  # one group's (G,) columns
        for b, sx, sy, g, rc, present in zip(*(rows(c) for c in columns)):
            dist2 = jnp.maximum(b + sx * ux + sy * uy, 0.0)
            rho = jnp.maximum(jnp.sqrt(dist2) - g, RHO_MIN)
            term = 0.5 * eta * (1.0 / rho - 1.0 / rc) ** 2
            total = total + jnp.where(present & (rho <= rc), term, 0.0)
        return total

    columns = (base, slope[:, 0], slope[:, 1], gap, reach, obstacle_mask)
    return fold_obstacles(group_sum, total, columns, (0.0, 0.0, 0.0, 0.0, 1.0, False))


def obstacle_distances(p, scenario: ScenarioBatch):
    """(M,) ``|p - o_i|`` to the scenario's obstacle slots (present or not). p: (2,)."""
    d = p - scenario.obstacle_xy
    return jnp.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


def field(points, scenario: ScenarioBatch, params: Params, w2cur):
    """(N,) the total potential at arbitrary ``points`` (N, 2) of one scenario at one
    parameter point (``params.variant`` picks the obstacle term), with obstacle scale
    ``w2cur`` (), for pictures of the field. Direct forms (no heading expansion)."""
    w_a, sigma, eta, rho0 = params.w_a, params.sigma, params.eta, params.rho0
    robot_radius, obstacle_xy, obstacle_radius = scenario.robot_radius, scenario.obstacle_xy, scenario.obstacle_radius
    obstacle_influence, obstacle_mask = scenario.obstacle_influence, scenario.obstacle_mask
    d = scenario.goal - points
    total = w_a * (d[:, 0] ** 2 + d[:, 1] ** 2)
    rel = points[:, None, :] - obstacle_xy[None]  # (N, M, 2)
    dist2 = rel[..., 0] ** 2 + rel[..., 1] ** 2
    if params.variant == "adaptive":
        x = (dist2 - robot_radius**2 - obstacle_radius**2) / (sigma * obstacle_influence) ** 2
        x = jnp.where(obstacle_mask, x, jnp.inf)
        best = jnp.min(x, axis=1, initial=jnp.inf)
        return total + adaptive_obstacle(best, w2cur)
    rho = jnp.maximum(jnp.sqrt(dist2) - obstacle_radius - robot_radius, RHO_MIN)
    reach = rho0 * obstacle_influence
    term = jnp.where(obstacle_mask & (rho <= reach), 0.5 * eta * (1.0 / rho - 1.0 / reach) ** 2, 0.0)
    return total + term.sum(axis=1)
