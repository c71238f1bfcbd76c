"""An independent plain-NumPy float64 implementation of the method (docs/method.md), one run at a time.

Written straight from the method's text (docs/method.md), without importing apfjax, so that the tests compare
two implementations rather than one with itself. Direct forms throughout: candidates
``c = p + lam u``, ``|c - o|`` from coordinates, the max over obstacles of the ``exp``
values (not the one-``exp`` shortcut), a step's cut from the closest point of its segment
(the projection clamped to [0, 1]; the planner takes the larger of its ends' and its
interior's instead).
"""

from __future__ import annotations

import math

import numpy as np

DEFAULTS = dict(
    w_a=1.0, w2=300.0, sigma=0.75, lam=0.2, K=120, kappa=0.5, stall_ratio=1.5, goal_ratio=1.0,
    w2_floor_ratio=1e-3, restore="reset", budget_ratio=10.0, speed=1.0, time_limit=math.inf, eta=10.0, rho0=2.0,
    variant="adaptive", collision_check="positions",
)


def headings(K: int) -> np.ndarray:
    """(K, 2) float64 table, mirror-symmetric by construction when K % 4 == 0."""
    if K % 4:
        t = 2 * math.pi * np.arange(K) / K
        return np.column_stack([np.cos(t), np.sin(t)])
    q = K // 4
    table = np.zeros((K, 2))
    for k in range(q + 1):
        if k == 0:
            table[k] = (1.0, 0.0)
        elif k == q:
            table[k] = (0.0, 1.0)
        else:
            a = 2 * math.pi * k / K
            table[k] = (math.cos(a), math.sin(a))
    for k in range(q + 1, 2 * q + 1):
        table[k] = (-table[2 * q - k][0], table[2 * q - k][1])
    for k in range(2 * q + 1, K):
        table[k] = (table[K - k][0], -table[K - k][1])
    return table


def potential(p, w2cur, scenario, prm, table):
    """(K,) total potential at the K candidates of position p."""
    c = p[None, :] + prm["lam"] * table
    total = prm["w_a"] * np.sum((scenario["goal"][None, :] - c) ** 2, axis=1)
    obs = scenario["obstacles"]
    R = scenario["robot_radius"]
    if prm["variant"] == "adaptive":
        if len(obs):
            best = np.zeros(len(c))
            for ox, oy, r, s in obs:
                d2 = (c[:, 0] - ox) ** 2 + (c[:, 1] - oy) ** 2
                best = np.maximum(best, np.exp(-(d2 - R * R - r * r) / (prm["sigma"] * s) ** 2))
            total = total + w2cur * best
    else:
        for ox, oy, r, s in obs:
            dist = np.sqrt((c[:, 0] - ox) ** 2 + (c[:, 1] - oy) ** 2)
            rho = np.maximum(dist - r - R, 1e-9)
            rho0 = prm["rho0"] * s
            total = total + np.where(rho <= rho0, 0.5 * prm["eta"] * (1.0 / rho - 1.0 / rho0) ** 2, 0.0)
    return total


def collided_at(p, scenario):
    R = scenario["robot_radius"]
    return any(math.hypot(p[0] - ox, p[1] - oy) < R + r for ox, oy, r, _ in scenario["obstacles"])


def clearance_at(p, scenario):
    R = scenario["robot_radius"]
    return min((math.hypot(p[0] - ox, p[1] - oy) - r - R for ox, oy, r, _ in scenario["obstacles"]), default=math.inf)


def segment_cut(p, q, scenario):
    """max(0, max over obstacles of R + r - dist(o, [p, q])): the deepest penetration of the
    step from p to q, from the closest point of the segment (projection clamped to [0, 1])."""
    R = scenario["robot_radius"]
    d = q - p
    deepest = 0.0
    for ox, oy, r, _ in scenario["obstacles"]:
        o = np.array([ox, oy])
        t = min(max(float(np.dot(o - p, d)) / float(np.dot(d, d)), 0.0), 1.0)
        closest = p + t * d
        deepest = max(deepest, R + r - math.hypot(*(o - closest)))
    return deepest


def next_w2(w2cur, stall, prm):
    if prm["variant"] != "adaptive":
        return w2cur
    if stall:
        return max(prm["kappa"] * w2cur, prm["w2_floor_ratio"] * prm["w2"])
    if prm["restore"] == "reset":
        return prm["w2"]
    return min(w2cur / prm["kappa"], prm["w2"])


def plan(scenario: dict, params: dict, max_steps: int) -> dict:
    """Run one scenario. scenario: {"start", "goal", "robot_radius", "obstacles": [(x, y, r, s)]}."""
    prm = {**DEFAULTS, **params}
    table = headings(prm["K"])
    start = np.asarray(scenario["start"], float)
    goal = np.asarray(scenario["goal"], float)
    scenario = {**scenario, "start": start, "goal": goal}
    lam = prm["lam"]
    dt = lam / prm["speed"]  # seconds a step
    budget = min(max_steps, math.ceil(prm["budget_ratio"] * math.hypot(*(goal - start)) / lam))
    if math.isfinite(prm["time_limit"] / dt):
        budget = min(budget, max(math.floor(prm["time_limit"] / dt), 1))
    p, p_prev = start.copy(), None
    w2cur = prm["w2"]
    status = "timeout"
    chosen, w2_used, positions = [], [], [start.copy()]
    stalls, length, turning = 0, 0.0, 0.0
    max_cut, cut_steps = 0.0, 0
    clearance = clearance_at(start, scenario)
    for _ in range(budget):
        u = potential(p, w2cur, scenario, prm, table)
        k = int(np.argmin(u))
        p_next = p + lam * table[k]
        chosen.append(k)
        w2_used.append(w2cur)
        stall = p_prev is not None and math.hypot(*(p_next - p_prev)) < prm["stall_ratio"] * lam
        stalls += int(stall)
        length += math.hypot(*(p_next - p))
        if len(chosen) > 1:
            dk = abs(k - chosen[-2]) % prm["K"]
            turning += min(dk, prm["K"] - dk) * 2 * math.pi / prm["K"]
        clearance = min(clearance, clearance_at(p_next, scenario))
        cut = segment_cut(p, p_next, scenario)
        max_cut = max(max_cut, cut)
        cut_steps += int(cut > 0)
        w2cur = next_w2(w2cur, stall, prm)
        p_prev, p = p, p_next
        positions.append(p.copy())
        if cut > 0 if prm["collision_check"] == "swept" else collided_at(p, scenario):
            status = "collided"
            break
        if math.hypot(*(p - goal)) <= prm["goal_ratio"] * lam:
            status = "reached"
            break
    straight = math.hypot(*(goal - start))
    return dict(
        status=status,
        steps=len(chosen),
        time=len(chosen) * dt,
        headings=np.array(chosen, dtype=int),
        w2cur=np.array(w2_used),
        positions=np.array(positions),
        stall_events=stalls,
        path_length=length,
        path_ratio=length / straight,
        min_clearance=clearance,
        final_distance=math.hypot(*(p - goal)),
        turning=turning,
        max_cut=max_cut,
        cut_steps=cut_steps,
    )


def scenario_dicts(scenarios) -> list[dict]:
    """An apfjax ``Scenarios`` as plain dicts (reads its public arrays only)."""
    out = []
    for i in range(len(scenarios.names)):
        m = scenarios.obstacle_mask[i]
        obs = [
            (float(x), float(y), float(r), float(s))
            for (x, y), r, s in zip(scenarios.obstacle_xy[i][m], scenarios.obstacle_radius[i][m], scenarios.obstacle_influence[i][m])
        ]
        out.append(dict(start=scenarios.start[i], goal=scenarios.goal[i], robot_radius=float(scenarios.robot_radius[i]), obstacles=obs))
    return out
