"""The Gymnasium environment: spaces, reward cases, episode ends, seeding, checkers."""

from __future__ import annotations

import collections
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import actors  # noqa: F401  (registers zenav/Nav-v0)
from actors.env import GOAL_DISTANCE_SCALE_M, NavEnv
from actors.robot import BODY_HALF_WIDTH_M, BODY_X_M, body_outline
from actors.route_planner import cell_of, free_grid
from deploy.runtime.config import ConfigError, load_config

FORWARD, STOP = np.array([1.0, 0.0], np.float32), np.array([-1.0, 0.0], np.float32)


@pytest.fixture(scope="module")
def env1():
    env = NavEnv("env1")
    yield env
    env.close()


@pytest.fixture(scope="module")
def eval1():
    env = NavEnv("eval1")
    yield env
    env.close()


def test_spaces_and_observation_layout(env1):
    assert env1.observation_space.shape == (14,) and env1.observation_space.dtype == np.float32
    assert env1.action_space.shape == (2,)
    assert np.all(env1.action_space.low == -1) and np.all(env1.action_space.high == 1)
    obs, info = env1.reset(seed=0, options={"goal": (0.0, 2.0)})
    assert obs.dtype == np.float32 and obs in env1.observation_space
    assert obs[:10] == pytest.approx(info["ranges_m"] / 3.5)
    assert obs[10] == pytest.approx(2.0 / GOAL_DISTANCE_SCALE_M, abs=1e-3)
    assert obs[11] == pytest.approx(0.5, abs=1e-3)  # goal 90 deg to the left: +pi/2 / pi
    assert tuple(obs[12:]) == (-1.0, 0.0)  # "standing still": v = 0 is action -1
    assert info["ranges_m"].dtype == np.float32 and info["ranges_m"].shape == (10,)
    for key in ("event", "goal_distance", "position", "yaw", "travelled_m", "sim_time_s",
                "goals_reached", "goal"):
        assert key in info
    assert info["event"] == "none" and info["position"] == pytest.approx((0.0, 0.0), abs=1e-6)
    assert env1.beam_angles == pytest.approx(np.linspace(-math.pi / 2, math.pi / 2, 10))


def test_action_maps_linearly_to_speeds():
    env = NavEnv("env1", settings={"robot.v_min": 0.0, "robot.v_max": 0.2, "robot.w_max": 1.0})
    try:
        env.reset(seed=0, options={"goal": (3.0, 0.0)})
        for _ in range(20):
            _, _, _, _, info = env.step([0.0, 0.0])  # mid action: v = 0.1 m/s, w = 0
        assert info["position"][0] == pytest.approx(0.1 * 2.0, rel=0.06)
        assert info["travelled_m"] == pytest.approx(info["position"][0], rel=0.01)
        assert info["sim_time_s"] == pytest.approx(2.0)
        for _ in range(10):
            _, _, _, _, info = env.step([-1.0, -0.5])  # turn clockwise in place
        assert -0.5 < info["yaw"] < -0.4
    finally:
        env.close()


def test_progress_reward_is_c_r_times_distance_gained(env1):
    env1.reset(seed=0, options={"goal": (2.0, 0.0)})
    d_prev = 2.0
    for _ in range(5):
        _, reward, terminated, truncated, info = env1.step(FORWARD)
        assert reward == pytest.approx(500.0 * (d_prev - info["goal_distance"]))
        d_prev = info["goal_distance"]
        assert info["event"] == "none" and not terminated and not truncated
    assert reward > 0


def test_moving_away_is_penalised(env1):
    env1.reset(seed=0, options={"goal": (-2.0, 0.0)})  # goal behind the robot
    for _ in range(3):
        _, reward, _, _, _ = env1.step(FORWARD)
    assert reward < 0


def test_arrival_pays_r_arrive_and_spawns_a_new_goal(env1):
    env1.reset(seed=0, options={"goal": (0.3, 0.0)})
    for _ in range(30):
        _, reward, terminated, truncated, info = env1.step(FORWARD)
        if info["event"] == "arrived":
            break
    assert info["event"] == "arrived" and reward == 150.0
    assert not terminated and not truncated  # training worlds go on
    assert info["goals_reached"] == 1 and info["goal"] != (0.3, 0.0)
    x, y = info["position"]
    assert math.dist(info["goal"], (x, y)) == pytest.approx(info["goal_distance"])
    assert info["goal_distance"] >= 1.0  # goal_region.min_distance_m
    # the next step's progress is measured towards the new goal
    _, reward, _, _, info2 = env1.step(STOP)
    assert reward == pytest.approx(500.0 * (info["goal_distance"] - info2["goal_distance"]))


def test_collision_pays_r_collision_and_terminates(env1):
    env1.reset(seed=0, options={"goal": (-3.0, 0.0)})
    env1.teleport(4.0 - BODY_X_M[1] - 0.15, 0.0, 0.0)  # 15 cm from the east wall, facing it
    for _ in range(20):
        _, reward, terminated, truncated, info = env1.step(FORWARD)
        if terminated:
            break
    assert info["event"] == "collision" and reward == -200.0
    assert terminated and not truncated


def test_body_outline_measures_the_gap_from_the_body_to_a_wall(env1):
    """robot.body_outline: its points lie on the footprint's rectangle, and with
    Scenario.clearance they give the gap from the body to what it faces, whatever the yaw."""
    pts = body_outline(0.0, 0.0, 0.0)
    assert (pts[:, 0].min(), pts[:, 0].max()) == pytest.approx(BODY_X_M)
    assert np.abs(pts[:, 1]).max() == pytest.approx(BODY_HALF_WIDTH_M)
    steps = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    assert steps.max() <= 0.02 + 1e-9  # at most 2 cm apart
    for gap in (0.03, 0.2):
        front = env1.scenario.clearance(body_outline(4.0 - BODY_X_M[1] - gap, 0.0, 0.0))
        side = env1.scenario.clearance(body_outline(0.0, 4.0 - BODY_HALF_WIDTH_M - gap, 0.0))
        back = env1.scenario.clearance(body_outline(4.0 + BODY_X_M[0] - gap, 0.0, math.pi))
        for c in (front, side, back):  # env1: an empty 8 x 8 m room, walls at +-4 m
            assert c.min() == pytest.approx(gap, abs=1e-6)


def test_time_limit_truncates_with_timeout():
    env = NavEnv("env1", settings={"env.max_episode_steps": 5})
    try:
        env.reset(seed=0)
        for k in range(5):
            _, _, terminated, truncated, info = env.step(STOP)
            assert truncated == (k == 4) and not terminated
        assert info["event"] == "timeout"
    finally:
        env.close()


def test_reset_returns_to_the_start(env1):
    env1.reset(seed=0)
    for _ in range(10):
        env1.step([1.0, 0.7])
    _, info = env1.reset()
    assert info["position"] == pytest.approx((0.0, 0.0), abs=1e-6)
    assert info["travelled_m"] == 0.0 and info["sim_time_s"] == 0.0


def test_training_goals_are_free_and_spread(env1):
    scn = env1.scenario
    goals = []
    for seed in range(40):
        _, info = env1.reset(seed=seed)
        goals.append(info["goal"])
    goals = np.array(goals)
    assert (scn.clearance(goals) >= 0.35).all()
    assert (np.hypot(goals[:, 0], goals[:, 1]) >= 1.0).all()
    assert goals.std(axis=0).min() > 1.0  # spread over the arena


def test_start_jitter_stays_free_and_is_seeded():
    env = NavEnv("env2", settings={"randomisation.start_jitter_m": 0.5})
    try:
        starts = [env.reset(seed=s)[1]["position"] for s in (1, 2, 1)]
        assert starts[0] == starts[2] != starts[1]
        assert all(abs(x) <= 0.5 and abs(y) <= 0.5 for x, y in starts)
    finally:
        env.close()


def rollout(env: NavEnv, seed: int, actions: np.ndarray) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    rows = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        rows.append(np.r_[obs, reward, info["position"]])
        if terminated or truncated:
            break
    return np.array(rows[1:])


NOISY = {"laser.noise_std_m": 0.01, "randomisation.start_jitter_m": 0.2}


def test_seeded_resets_reproduce_the_trajectory():
    actions = np.random.default_rng(0).uniform(-1, 1, (80, 2))
    env = NavEnv("env2", settings=NOISY)
    other = NavEnv("env2", settings=NOISY)
    try:
        first = rollout(env, 3, actions)
        rollout(env, 4, actions[::-1])  # something else in between
        assert np.array_equal(rollout(env, 3, actions), first)
        assert np.array_equal(rollout(other, 3, actions), first)  # a fresh env too
        assert not np.array_equal(rollout(env, 5, actions)[:5], first[:5])
    finally:
        env.close()
        other.close()


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf]])
def test_non_finite_action_is_an_error(env1, bad):
    env1.reset(seed=0)
    with pytest.raises(ValueError, match="not finite"):
        env1.step(np.array(bad))


def test_wrong_action_shape_is_an_error(env1):
    env1.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env1.step([0.0, 0.0, 0.0])


def test_out_of_range_actions_are_clipped(env1):
    env1.reset(seed=0, options={"goal": (2.0, 0.0)})
    obs, *_ = env1.step([5.0, -3.0])
    assert tuple(obs[12:]) == (1.0, -1.0)


def test_evaluation_world_visits_destinations_in_order(eval1):
    dests = eval1.scenario.route.destinations
    _, info = eval1.reset(seed=0)
    s = eval1.scenario.start
    assert info["position"] == pytest.approx((s.x, s.y), abs=1e-6)
    assert info["goal"] == dests[0]
    total = 0.0
    for i, (x, y) in enumerate(dests):
        eval1.teleport(x - 0.1, y, 0.0)  # 10 cm short: within the 0.2 m tolerance
        _, reward, terminated, truncated, info = eval1.step(STOP)
        total += reward
        assert info["event"] == "arrived" and reward == 150.0
        assert info["goals_reached"] == i + 1
        assert terminated == (i == len(dests) - 1) and not truncated
        if not terminated:
            assert info["goal"] == dests[i + 1]
    assert total == 6 * 150.0


def grid_path(scn, a, b, clearance: float = 0.3) -> list[tuple[float, float]]:
    """Waypoints from a to b through cells with ``clearance`` (8-connected BFS)."""
    free, xs, ys = free_grid(scn, clearance)
    start, goal = cell_of(xs, ys, a), cell_of(xs, ys, b)
    prev, queue = {start: None}, collections.deque([start])
    while queue and goal not in prev:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] \
                    and n not in prev:
                prev[n] = (r, c)
                queue.append(n)
    path, cell = [], goal
    while cell is not None:
        path.append((xs[cell[1]], ys[cell[0]]))
        cell = prev[cell]
    return path[::-1]


@pytest.mark.parametrize("name", ["eval1", "eval2"])
def test_evaluation_routes_are_drivable(name):
    """A planner on the occupancy grid plus a pure-pursuit controller drives the whole
    route with the real physics: every destination, in order, without a collision. The
    return then tells the straight-line length: (return - 6 r_arrive) / c_r."""
    env = NavEnv(name)
    try:
        _, info = env.reset(seed=0)
        cfg, route = env.cfg.robot, env.scenario.route
        total, terminated = 0.0, False
        for i, dest in enumerate(route.destinations):
            path, k = grid_path(env.scenario, info["position"], dest), 0
            while True:
                (x, y), yaw = info["position"], info["yaw"]
                while k < len(path) - 1 and math.dist(path[k], (x, y)) < 0.3:
                    k += 1
                err = math.remainder(math.atan2(path[k][1] - y, path[k][0] - x) - yaw, math.tau)
                v = cfg.v_max * max(0.0, math.cos(err)) ** 4
                w = max(-cfg.w_max, min(cfg.w_max, 2.5 * err))
                action = [2 * (v - cfg.v_min) / (cfg.v_max - cfg.v_min) - 1, w / cfg.w_max]
                _, reward, terminated, truncated, info = env.step(action)
                total += reward
                if info["event"] != "none":
                    break
            assert info["event"] == "arrived" and info["goals_reached"] == i + 1, info["event"]
        assert terminated and info["sim_time_s"] < route.time_limit_s
        # Each leg's progress is paid but for the last step into the 0.2 m circle, and the
        # next leg starts where the robot arrived, up to 0.2 m off the destination.
        straight = (total - 6 * env.cfg.reward.r_arrive) / env.cfg.reward.c_r
        length = env.scenario.route_length_m
        assert abs(straight - length) < 6 * 2 * env.cfg.env.goal_tolerance_m
        assert info["travelled_m"] > 1.1 * length  # the obstacles force detours
    finally:
        env.close()


def test_evaluation_world_ends_on_a_collision(eval1):
    eval1.reset(seed=0)
    wall = eval1.scenario.boxes[eval1.scenario.n_perimeter]  # the first interior wall
    x = wall.center[0] - wall.size[1] / 2 - BODY_X_M[1] - 0.1  # 10 cm west of it, facing it
    eval1.teleport(x, -2.0, 0.0)
    for _ in range(20):
        _, reward, terminated, _, info = eval1.step(FORWARD)
        if terminated:
            break
    assert info["event"] == "collision" and reward == -200.0 and info["goals_reached"] == 0


def test_evaluation_time_limit_comes_from_the_route(eval1):
    assert eval1.max_steps == round(eval1.scenario.route.time_limit_s / 0.1)


def test_env_overrides_are_validated():
    with pytest.raises(ConfigError, match="env.no_such_key"):
        NavEnv("env1", settings={"env.no_such_key": 1})
    with pytest.raises(ConfigError, match="env.max_episode_steps"):
        NavEnv("env1", settings={"env.max_episode_steps": "many"})
    with pytest.raises(ConfigError, match="env.obs"):
        NavEnv("env1", obs="lidar")
    with pytest.raises(ConfigError, match="physics_dt_s"):
        NavEnv("env1", settings={"robot.physics_dt_s": 0.03})  # does not divide 0.1 s


def test_config_object_and_overrides_combine():
    cfg = load_config(None, ["env.n_beams=6", "env.max_episode_steps=7"])
    env = NavEnv("env1", config=cfg, settings={"env.max_episode_steps": 3})
    try:
        assert env.observation_space.shape == (10,) and env.max_steps == 3
        assert cfg.env.max_episode_steps == 7  # the caller's config is not modified
    finally:
        env.close()


def test_camera_mode_uses_the_oracle_by_default():
    env = NavEnv("env2", obs="camera")
    try:
        obs, info = env.reset(seed=0)
        rgb = info["rgb"]
        assert rgb.shape == (96, 128, 3) and rgb.dtype == np.uint8
        x, y = info["position"]
        truth = env.world.camera_beam_ranges(x, y, info["yaw"])
        assert np.abs(env.beam_angles).max() < math.radians(40)  # within the camera's FOV
        assert info["ranges_m"] == pytest.approx(truth, rel=0.015, abs=0.005)
        assert obs[:10] == pytest.approx(info["ranges_m"] / 3.5)
        obs, *_ = env.step(env.action_space.sample())
        assert obs in env.observation_space
    finally:
        env.close()


class ConstantBackend:
    def __init__(self, value: float, n: int = 10):
        self.value, self.n, self.calls = value, n, 0

    def ranges(self, rgb: np.ndarray, depth_gt: np.ndarray) -> np.ndarray:
        self.calls += 1
        assert rgb.ndim == 3 and depth_gt.ndim == 2
        return np.full(self.n, self.value, np.float32)


def test_camera_mode_takes_a_pluggable_backend():
    backend = ConstantBackend(1.75)
    env = NavEnv("env1", obs="camera", depth_backend=backend)
    try:
        obs, info = env.reset(seed=0)
        assert obs[:10] == pytest.approx(np.full(10, 0.5))
        env.step(STOP)
        assert backend.calls == 2
    finally:
        env.close()


def test_camera_mode_rejects_a_bad_backend_answer():
    env = NavEnv("env1", obs="camera", depth_backend=ConstantBackend(1.0, n=3))
    try:
        with pytest.raises(ValueError, match="ConstantBackend"):
            env.reset(seed=0)
    finally:
        env.close()


def test_service_backend_needs_the_actor_process():
    with pytest.raises(ConfigError, match="actor process"):
        NavEnv("env1", obs="camera", depth_backend="service")  # the [env] key's value
    cfg = load_config(None, ["camera.depth_backend=service"])
    with pytest.raises(ConfigError, match="actor process"):
        NavEnv("env1", obs="camera", config=cfg)


def test_gymnasium_make_and_render():
    env = gym.make("zenav/Nav-v0", world="env1", obs="laser", render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (96, 128, 3) and frame.dtype == np.uint8
    finally:
        env.close()


@pytest.mark.parametrize("obs", ["laser", "camera"])
def test_gymnasium_env_checker(obs):
    from gymnasium.utils.env_checker import check_env

    env = NavEnv("env2", obs=obs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the checker reports problems as warnings
            check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_stable_baselines3_env_checker():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = NavEnv("env2")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            sb3_checker.check_env(env, warn=True)
    finally:
        env.close()


def test_observations_stay_in_the_space_on_a_random_rollout():
    env = NavEnv("env2", settings={"laser.noise_std_m": 0.05})
    try:
        env.reset(seed=1)
        rng = np.random.default_rng(1)
        for _ in range(300):
            obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
            assert obs in env.observation_space
            if terminated or truncated:
                env.reset()
    finally:
        env.close()


def test_camera_raycast_backend_gives_the_oracle_ranges_without_rendering():
    """depth_backend='raycast' casts the camera's beams: the oracle's ranges (same
    beams, same camera eye) without an image, for fast camera-geometry training."""
    oracle = NavEnv("env2", obs="camera")
    fast = NavEnv("env2", obs="camera", depth_backend="raycast")
    try:
        o1, i1 = oracle.reset(seed=3)
        o2, i2 = fast.reset(seed=3)
        assert i2["rgb"] is None and fast.depth_backend is None
        assert i2["ranges_m"] == pytest.approx(i1["ranges_m"], rel=0.015, abs=0.005)
        close = []
        for _ in range(15):
            a = np.array([0.6, 0.4], dtype=np.float32)
            o1, *_, i1 = oracle.step(a)
            o2, *_, i2 = fast.step(a)
            assert o2 in fast.observation_space and i2["position"] == i1["position"]
            close.append(np.isclose(i2["ranges_m"], i1["ranges_m"], rtol=0.015, atol=0.005))
        # a beam that grazes an obstacle's edge may hit in the image's pixel column and
        # miss as an ideal ray (or back): at most one beam a step, rarely
        close = np.array(close)
        assert close.sum(axis=1).min() >= 9 and close.mean() > 0.97
        assert np.abs(fast.beam_angles).max() < math.radians(40)
    finally:
        oracle.close()
        fast.close()
