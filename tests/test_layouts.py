"""Random training layouts (actors.layouts) and the env's ``random_layouts`` option."""

from __future__ import annotations

import numpy as np
import pytest

from actors.env import NavEnv
from actors.layouts import ROOM_START_CLEARANCE_M, Reachable, room_layout
from actors.scenario import free_grid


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
    from actors.scenario import parse_scenario
    data = {"name": "closed", "arena": {"size_m": [6.0, 4.0]},
            "start": {"x": -2.0, "y": 0.0},
            "goal_region": {"x": [-3.0, 3.0], "y": [-2.0, 2.0]},
            "walls": [{"from": [0.0, -2.0], "to": [0.0, 2.0]}]}  # no door
    scn = parse_scenario(data, "<closed>")
    reach = Reachable(scn, (-2.0, 0.0))
    assert reach(np.array([[-1.0, 1.0], [2.0, 0.0]])).tolist() == [True, False]


def test_env_plays_random_layouts_with_reachable_goals():
    env = NavEnv("env2", random_layouts=1.0)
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
    env = NavEnv("eval1", random_layouts=1.0)  # evaluation routes are never replaced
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
