"""Scenario generators: deterministic for their seed, and keeping their promises."""


import numpy as np
import pytest

import apfjax
from apfjax.errors import InputError
from apfjax.generators import GENERATORS, generate


def _same(a, b):
    assert a.names == b.names
    for f in ("start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius", "obstacle_influence", "obstacle_mask"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


@pytest.mark.parametrize("name", [n for n in GENERATORS if "seed" in GENERATORS[n].args])  # the random ones
def test_same_seed_same_scenarios_other_seed_others(name):
    a = generate(name, {"count": 30, "seed": 5})
    _same(a, generate(name, {"count": 30, "seed": 5}))
    b = generate(name, {"count": 30, "seed": 6})
    assert not np.array_equal(a.start, b.start)


@pytest.mark.parametrize("name", [n for n in GENERATORS if "seed" in GENERATORS[n].args])  # the random ones
def test_no_start_or_goal_touches_an_obstacle(name):
    sc = generate(name, {"count": 200, "seed": 3})
    for i in range(len(sc)):
        m = sc.obstacle_mask[i]
        for p in (sc.start[i], sc.goal[i]):
            gap = np.hypot(*(sc.obstacle_xy[i][m] - p).T) - sc.obstacle_radius[i][m] - sc.robot_radius[i]
            assert (gap > 0.1 - 1e-12).all()


def _ray_hits(p, direction, sc, i, length):
    """Does the robot's disc swept from p along direction for ``length`` hit an obstacle?"""
    m = sc.obstacle_mask[i]
    d = direction / np.linalg.norm(direction)
    rel = sc.obstacle_xy[i][m] - p
    along = np.clip(rel @ d, 0, length)
    closest = p + along[:, None] * d
    dist = np.hypot(*(sc.obstacle_xy[i][m] - closest).T)
    return bool((dist < sc.obstacle_radius[i][m] + sc.robot_radius[i]).any())


def test_trap_opening_faces_away_from_the_goal():
    sc = generate("trap", {"count": 100, "seed": 9})
    for i in range(len(sc)):
        to_goal = sc.goal[i] - sc.start[i]
        far = float(np.linalg.norm(to_goal))
        # The closed bottom blocks the straight way to the goal ...
        assert _ray_hits(sc.start[i], to_goal, sc, i, far)
        # ... and the way out of the opening (away from the goal) is free.
        assert not _ray_hits(sc.start[i], -to_goal, sc, i, 20.0)
        # The discs of the U lie on the goal's side of the start.
        centre = sc.obstacle_xy[i][sc.obstacle_mask[i]].mean(axis=0)
        assert (centre - sc.start[i]) @ to_goal > 0


def test_corridor_gap_is_in_range():
    lo, hi = 1.3, 2.2
    sc = generate("corridor", {"count": 100, "seed": 4, "gap": [lo, hi]})
    for i in range(len(sc)):
        m = sc.obstacle_mask[i]
        xy = sc.obstacle_xy[i][m]
        r = sc.obstacle_radius[i][m]
        axis = xy[-1] - xy[0]
        order = np.argsort(xy @ axis)
        xy, r = xy[order], r[order]
        gaps = np.hypot(*np.diff(xy, axis=0).T) - r[1:] - r[:-1]
        widest = gaps.max()
        assert lo - 1e-9 <= widest <= hi + 1e-9
        assert (np.sort(gaps)[-2] < 0).all()  # every other neighbour pair overlaps: one way through
        # start and goal on opposite sides of the wall
        normal = np.array([-axis[1], axis[0]])
        assert np.sign((sc.start[i] - xy[0]) @ normal) != np.sign((sc.goal[i] - xy[0]) @ normal)


def test_goal_near_obstacle_lies_in_its_field():
    sc = generate("goal_near_obstacle", {"count": 100, "seed": 2, "clearance": [0.2, 0.6]})
    for i in range(len(sc)):
        gap = np.hypot(*(sc.obstacle_xy[i, 0] - sc.goal[i])) - sc.obstacle_radius[i, 0] - sc.robot_radius[i]
        assert 0.2 - 1e-9 <= gap <= 0.6 + 1e-9
        approach = sc.goal[i] - sc.start[i]
        assert (sc.obstacle_xy[i, 0] - sc.goal[i]) @ approach >= -1e-9  # beyond the goal


def test_random_respects_counts_and_distance():
    sc = generate("random", {"count": 50, "seed": 1, "obstacles": [2, 6], "min_distance": 8.0})
    assert set(sc.obstacle_counts) <= set(range(2, 7)) and len(set(sc.obstacle_counts)) > 1
    assert (np.hypot(*(sc.goal - sc.start).T) >= 8.0).all()


def test_paper_generator_is_the_paper_cases():
    _same(generate("paper"), apfjax.paper_cases())


@pytest.mark.parametrize(
    "name,args,field",
    [
        ("random", {"count": 0}, "count"),
        ("random", {"obstacles": [5, 2]}, "obstacles"),
        ("random", {"radius": "big"}, "radius"),
        ("random", {"arena": [0, 0, -1, 5]}, "arena"),
        ("random", {"min_distance": 100.0}, "min_distance"),
        ("random", {"colour": 1}, "colour"),
        ("trap", {"width": [0.1, 0.2]}, "width"),
        ("corridor", {"gap": [11.5, 12.0]}, "wall_length"),
        ("nope", {}, "generator"),
    ],
)
def test_bad_generator_arguments(name, args, field):
    with pytest.raises(InputError) as info:
        generate(name, args, source="x.toml")
    assert info.value.field == field and "x.toml" in str(info.value)


@pytest.mark.parametrize("name", ["trap", "corridor"])
def test_every_generated_point_lies_inside_the_arena(name):
    arena = [0.0, 0.0, 20.0, 20.0]
    sc = generate(name, {"count": 300, "seed": 5, "arena": arena})
    for i in range(len(sc)):
        m = sc.obstacle_mask[i]
        xy, r, R = sc.obstacle_xy[i][m], sc.obstacle_radius[i][m], sc.robot_radius[i]
        for p, extra in ((xy, r[:, None]), (sc.start[i][None], R), (sc.goal[i][None], R)):
            assert (p - extra >= np.array(arena[:2]) - 1e-9).all() and (p + extra <= np.array(arena[2:]) + 1e-9).all(), i


def test_a_scene_larger_than_the_arena_is_refused():
    with pytest.raises(InputError, match="does not fit in the arena"):
        generate("corridor", {"count": 2, "arena": [0, 0, 5, 5]})
