"""Scenario generators. Each returns a validated :class:`~apfjax.scenarios.Scenarios`."""

from __future__ import annotations

from apfjax.scenarios import Scenarios

PAPER_RADIUS = 0.5  # the paper gives no radii; SPEC section 2 fixes R = r = 0.5


def paper_cases() -> Scenarios:
    """The three cases of the paper (SPEC section 2), named case1, case2, case3.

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
