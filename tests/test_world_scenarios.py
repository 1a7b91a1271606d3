"""Scenario files: the built-in worlds are what the paper describes, broken files fail
with errors that name the file and the field."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from actors.route_planner import (cell_of, free_grid, leg_blocked, reachable, shortest_path_m,
                                  shortest_route_m)
from actors.scenario import DESTINATION_CLEARANCE_M, ScenarioError
from actors.scenario_reader import BUILTIN_WORLDS, load_scenario
from actors.robot import BODY_HALF_WIDTH_M

GOOD = """
name = "tiny"
[arena]
size_m = [4.0, 3.0]
[start]
x = -1.5
y = 0.0
[route]
destinations = [[1.5, 0.0]]
[[boxes]]
center = [0.0, 0.0]
size_m = [0.4, 1.0, 0.5]
"""


@pytest.mark.parametrize("name", BUILTIN_WORLDS)
def test_builtin_worlds_load(name):
    scn = load_scenario(name)
    assert scn.name == name and scn.description


def test_training_worlds_are_8_by_8_and_env2_has_4_obstacles_near_the_start():
    env1, env2 = load_scenario("env1"), load_scenario("env2")
    for scn in (env1, env2):
        assert scn.arena_size == (8.0, 8.0) and not scn.is_evaluation
        assert scn.goal_region is not None
    assert len(env1.boxes) == env1.n_perimeter and not env1.cylinders  # empty
    obstacles = [b.center for b in env2.boxes[env2.n_perimeter:]] + \
        [c.center for c in env2.cylinders]
    assert len(obstacles) == 4
    s = env2.start
    assert all(math.dist(o, (s.x, s.y)) < 2.0 for o in obstacles)


@pytest.mark.parametrize("name,length", [("eval1", 13.4), ("eval2", 19.3), ("eval2-long", 19.3)])
def test_evaluation_routes_match_the_papers_straight_line_length(name, length):
    scn = load_scenario(name)
    assert len(scn.route.destinations) == 6
    assert scn.route_length_m == pytest.approx(length, rel=0.03)


@pytest.mark.parametrize("name", ["eval1", "eval2", "eval2-long"])
def test_obstacles_stand_between_consecutive_destinations(name):
    """Driving straight from one destination to the next bumps into something, even
    0.25 m to either side of the line."""
    scn = load_scenario(name)
    pts = [(scn.start.x, scn.start.y), *scn.route.destinations]
    for a, b in zip(pts[:-1], pts[1:]):
        assert leg_blocked(scn, a, b, BODY_HALF_WIDTH_M, side_m=0.25), (a, b)
    # and a clear leg is not called blocked
    assert not leg_blocked(scn, pts[0], (pts[0][0] + 0.3, pts[0][1]), BODY_HALF_WIDTH_M, 0.0)


@pytest.mark.parametrize("name", ["eval1", "eval2", "eval2-long"])
def test_every_destination_is_reachable_with_room_to_spare(name):
    scn = load_scenario(name)
    free, xs, ys = free_grid(scn, DESTINATION_CLEARANCE_M)
    region = reachable(free, cell_of(xs, ys, (scn.start.x, scn.start.y)))
    for d in scn.route.destinations:
        assert scn.clearance(np.array([d]))[0] >= DESTINATION_CLEARANCE_M
        assert region[cell_of(xs, ys, d)], d


@pytest.mark.parametrize("name,shortest,paper", [("eval1", 16.3, 17.08), ("eval2", 22.4, 24.05),
                                                 ("eval2-long", 30.5, None)])
def test_the_shortest_route_is_no_longer_than_the_papers_robots_drove(name, shortest, paper):
    """The paper's robots drove 17.08-17.50 m in scenario 1 and 24.05-25.99 m in
    scenario 2 (its Tables I-II): a reconstruction whose shortest collision-free route
    is longer cannot be the paper's world. eval2-long is such a one, kept as harder."""
    legs = shortest_route_m(load_scenario(name), clearance_m=0.12)
    assert sum(legs) == pytest.approx(shortest, abs=0.1)
    if paper is not None:
        assert sum(legs) < paper
    else:
        assert sum(legs) > 25.99


def test_shortest_path_goes_round_a_wall_and_knows_when_there_is_none(tmp_path):
    scn = load_scenario(write(tmp_path, GOOD))
    # the 1 m box between start and goal: round it (longer than 3 m straight, < 3.6 m)
    assert 3.0 < shortest_path_m(scn, (-1.5, 0.0), (1.5, 0.0)) < 3.6
    assert shortest_path_m(scn, (-1.5, 0.0), (-1.0, 0.0)) == pytest.approx(0.5, abs=0.06)
    walled = write(tmp_path, GOOD.replace("size_m = [0.4, 1.0, 0.5]", "size_m = [0.4, 2.9, 0.5]")
                   .replace("[route]\ndestinations = [[1.5, 0.0]]", "[route]\ndestinations = [[-1.0, 0.0]]"))
    walled = load_scenario(walled)
    assert shortest_path_m(walled, (-1.5, 0.0), (1.5, 0.0), clearance_m=0.12) == math.inf
    with pytest.raises(ValueError, match="training world"):
        shortest_route_m(load_scenario("env1"))


def test_eval2_is_more_cluttered_than_eval1():
    e1, e2 = load_scenario("eval1"), load_scenario("eval2")
    n = lambda s: len(s.boxes) - s.n_perimeter + len(s.cylinders)  # noqa: E731
    assert n(e2) > n(e1)


def test_clearance_is_signed_distance_to_obstacles():
    scn = load_scenario("env2")
    box = scn.boxes[scn.n_perimeter]  # 0.6 x 0.6 m at (1.3, 1.3), not rotated
    cyl = scn.cylinders[0]  # radius 0.3 m
    pts = np.array([box.center, (box.center[0] + 0.5, box.center[1]),
                    (cyl.center[0], cyl.center[1] + 0.5), (3.9, 0.0)])
    assert scn.clearance(pts) == pytest.approx([-0.3, 0.2, 0.2, 0.1])  # last: east wall


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "world.toml"
    p.write_text(text)
    return p


def test_a_good_file_loads(tmp_path):
    scn = load_scenario(write(tmp_path, GOOD))
    assert scn.name == "tiny" and scn.is_evaluation and scn.route_length_m == 3.0
    assert scn.route.time_limit_s is None


@pytest.mark.parametrize("edit,field,problem", [
    (lambda t: t.replace("x = -1.5\n", ""), "start.x", "missing"),
    (lambda t: t.replace("size_m = [4.0, 3.0]", 'size_m = "big"'), "arena.size_m", "2 numbers"),
    (lambda t: t.replace("size_m = [4.0, 3.0]", "size_m = [4.0, -3.0]"), "arena.size_m[1]",
     "positive"),
    (lambda t: t.replace('name = "tiny"', 'name = "tiny"\ncolour = "red"'), "colour",
     "unknown field"),
    (lambda t: t + "radius = 1\n", "boxes[0].radius", "unknown field"),
    (lambda t: t.replace("center = [0.0, 0.0]", "center = [1.9, 0.0]"), "boxes[0]",
     "outside"),
    (lambda t: t.replace("[[1.5, 0.0]]", "[[0.1, 0.2]]"), "route.destinations[0]", "inside"),
    (lambda t: t.replace("[[1.5, 0.0]]", "[[1.5, 0.0], [1.0, 1.3]]"), "route.destinations[1]",
     "clearance"),
    (lambda t: t.replace("[[1.5, 0.0]]", "[[1.5, 0.0], [9.0, 0.0]]"), "route.destinations[1]",
     "outside the arena"),
    (lambda t: t.replace("[route]", "[goal_region]\nx = [-1, 1]\ny = [-1, 1]\n[route]"),
     "goal_region / route", "exactly one"),
    (lambda t: t + 'texture = "marble"\n', "boxes[0].texture", "unknown texture"),
    (lambda t: t.replace("x = -1.5", "x = 0.0"), "start", "inside"),
    (lambda t: t.replace("size_m = [0.4, 1.0, 0.5]", "size_m = [0.4, 3.0, 0.5]"),
     "route.destinations[0]", "cannot be reached"),
    (lambda t: t.replace("[start]", "[start"), "", "not valid TOML"),
])
def test_broken_files_name_the_file_and_the_field(tmp_path, edit, field, problem):
    path = write(tmp_path, edit(GOOD))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and problem in msg, msg


def test_wrong_types_inside_arrays_of_tables(tmp_path):
    text = GOOD + "[[cylinders]]\ncenter = [1.0, 1.0]\nradius_m = true\nheight_m = 0.5\n"
    with pytest.raises(ScenarioError, match=r"cylinders\[0\]\.radius_m: expected a number"):
        load_scenario(write(tmp_path, text))


def test_unknown_world_name_lists_the_builtins():
    with pytest.raises(ScenarioError, match="env1, env2, eval1, eval2"):
        load_scenario("env3")


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)
