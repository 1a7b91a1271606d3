"""Random training layouts (actors.layouts) and the env's ``random_layouts`` option."""

from __future__ import annotations

import numpy as np
import pytest

from actors.env import NavEnv
from actors.layouts import ROOM_START_CLEARANCE_M, Reachable, room_layout
from actors.route_planner import free_grid


@pytest.mark.parametrize("seed", range(5))
def test_room_layouts_are_valid_and_connected(seed):
    rng = np.random.default_rng(seed)
    shares = []
    for _ in range(20):
        scn = room_layout(rng)  # parse_scenario validates it like a file
        start = np.array([[scn.start.x, scn.start.y]])
        assert scn.clearance(start)[0] >= ROOM_START_CLEARANCE_M - 1e-9
        reach = Reachable(scn, (scn.start.x, scn.start.y))
        free, _, _ = free_grid(scn, 0.15, res=Reachable.RES_M)
        shares.append(reach.mask.sum() / free.sum())
    # Doors keep the rooms joined: the start reaches most of the free floor (furniture
    # may close off a corner or, rarely, a doorway; goals are drawn only where reachable).
    assert min(shares) >= 0.5 and np.mean(np.array(shares) >= 0.95) >= 0.8


def test_reachable_excludes_a_closed_room():
    from actors.scenario_reader import parse_scenario
    data = {"name": "closed", "arena": {"size_m": [6.0, 4.0]},
            "start": {"x": -2.0, "y": 0.0},
            "goal_region": {"x": [-3.0, 3.0], "y": [-2.0, 2.0]},
            "walls": [{"from": [0.0, -2.0], "to": [0.0, 2.0]}]}  # no door
    scn = parse_scenario(data, "<closed>")
    reach = Reachable(scn, (-2.0, 0.0))
    assert reach(np.array([[-1.0, 1.0], [2.0, 0.0]])).tolist() == [True, False]


def test_env_plays_random_layouts_with_reachable_goals():
    env = NavEnv("env2", settings={"randomisation.random_layouts": 1.0})
    try:
        names = set()
        for seed in range(4):
            env.reset(seed=seed)
            names.add(env.scenario.name)
            assert env._reachable(np.array([env.goal]))[0]
            for _ in range(30):
                obs, _, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
                assert np.isfinite(obs).all()
                if info["event"] == "arrived":
                    assert env._reachable(np.array([env.goal]))[0]
                if term or trunc:
                    break
        assert names == {"rooms"}
        # Same seed, same layout and the same first observation.
        o1, _ = env.reset(seed=7)
        layout = env.scenario
        o2, _ = env.reset(seed=7)
        assert env.scenario == layout and np.array_equal(o1, o2)
    finally:
        env.close()


def test_random_layouts_off_and_in_evaluation_worlds():
    env = NavEnv("env2")  # default 0.0: always the configured world
    try:
        for seed in range(3):
            env.reset(seed=seed)
            assert env.scenario.name == "env2"
    finally:
        env.close()
    env = NavEnv("eval1", settings={"randomisation.random_layouts": 1.0})  # evaluation routes are never replaced
    try:
        env.reset(seed=0)
        assert env.scenario.name == "eval1"
    finally:
        env.close()


def test_validation_routes_are_seeded_reachable_and_new():
    from actors.evaluate import validation_route
    from actors.scenario import DESTINATION_CLEARANCE_M

    a, b, c = validation_route(0), validation_route(0), validation_route(1)
    assert a == b and a != c
    for scn in (a, c):
        assert scn.is_evaluation and len(scn.route.destinations) == 6
        assert scn.route.time_limit_s == 360.0
        dests = np.array(scn.route.destinations)
        assert (scn.clearance(dests) >= DESTINATION_CLEARANCE_M).all()
        legs = np.linalg.norm(np.diff(np.vstack([[scn.start.x, scn.start.y], dests]), axis=0), axis=1)
        assert (legs >= 1.5 - 1e-9).all()
        # parse_scenario itself checks that every destination is reachable from the start


def test_office_validation_routes_are_built_like_the_evaluation_offices():
    """``--world offices``: three rooms, every leg 1.5-4.5 m, blocked straight ahead
    (as tests/test_world_scenarios.py asks of eval1 and eval2) yet a short detour."""
    from actors.evaluate import validation_route
    from actors.layouts import OFFICE_DETOUR_MAX, OFFICE_LEG_M
    from actors.robot import BODY_HALF_WIDTH_M
    from actors.route_planner import leg_blocked, shortest_path_m

    assert validation_route(3, "offices") == validation_route(3, "offices")
    assert validation_route(3, "offices") != validation_route(3, "rooms")
    for seed in range(3):
        scn = validation_route(seed, "offices")
        assert scn.is_evaluation and len(scn.route.destinations) == 6
        assert scn.n_walls >= 4  # both partitions, each cut in two or more by its doors
        pts = [(scn.start.x, scn.start.y), *map(tuple, scn.route.destinations)]
        for a, b in zip(pts[:-1], pts[1:]):
            straight = float(np.hypot(b[0] - a[0], b[1] - a[1]))
            assert OFFICE_LEG_M[0] - 1e-9 <= straight <= OFFICE_LEG_M[1] + 1e-9
            assert leg_blocked(scn, a, b, BODY_HALF_WIDTH_M)
            # the 0.1 m grid of the generator against the 0.05 m grid here: 5 % slack
            assert shortest_path_m(scn, a, b) <= 1.05 * OFFICE_DETOUR_MAX * straight
    with pytest.raises(ValueError, match="not a validation world"):
        validation_route(0, "eval1")
