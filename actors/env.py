"""The Gymnasium environment ``zenav/Nav-v0``: mapless navigation of a Burger to goals.

Observation, ``Box(n + 4,)`` float32 (n = ``env.n_beams``, 10 by default, so 14 floats):

====================  ==========================================================  =======
index                 value                                                        range
====================  ==========================================================  =======
0 .. n-1              ranges / ``range_max_m``, beams right (-fov/2) to left        [0, 1]
n                     goal distance / 10 m (GOAL_DISTANCE_SCALE_M; saturates)      [0, 1]
n+1                   goal angle / pi, relative to the heading, CCW positive       [-1, 1]
n+2, n+3              previous action (v, w) in action units                       [-1, 1]
====================  ==========================================================  =======

The ranges come from the laser (``obs="laser"``) or, with ``obs="camera"``, from a
:class:`~actors.sensors.DepthBackend` fed with the camera frame; camera beams span the
camera's horizontal FOV (``protocol.camera.beam_angles``). After a reset the previous
action is the one that means "standing still" (v = 0 clipped to [v_min, v_max], w = 0).

Action, ``Box([-1, -1], [1, 1])``: linear speed ``v = v_min + (a0 + 1) / 2 (v_max - v_min)``
m/s and angular speed ``w = a1 w_max`` rad/s (CCW positive), held for ``control_dt_s``.

Reward (Tran & Ly), checked in the paper's order: ``r_arrive`` when the goal distance
``d_{t+1} <= goal_tolerance_m``; else ``r_collision`` when the bumper fired during the
step; else ``c_r (d_t - d_{t+1})``.

Episodes. Training worlds (a ``[goal_region]``): on arrival a new random goal is drawn and
the episode goes on; a collision terminates; ``max_episode_steps`` truncates; reset puts
the robot at its start (plus uniform ``start_jitter_m``). With ``randomisation.random_layouts = p``
a share p of the episodes is played in a freshly generated office-like layout
(:func:`actors.layouts.room_layout`: random start, goals only where the robot can drive)
instead of the training world, the obstacle randomisation that makes policies transfer
to the evaluation offices. Evaluation worlds (a
``[route]``): destinations in order; the run terminates after the last one or on a
collision and is truncated at the time limit (``route.time_limit_s`` if the scenario sets
it, else ``max_episode_steps``). The limit counts control steps since the reset.

``info``: ``event`` ("none" | "arrived" | "collision" | "timeout"), ``goal_distance`` (m,
to the current goal), ``position`` (x, y) m, ``yaw`` rad, ``travelled_m``, ``sim_time_s``,
``goals_reached``, ``goal`` (x, y) m (after an arrival: the next goal), ``ranges_m``
(float32 (n,), the metric ranges behind the observation, at ``NavEnv.beam_angles``)
and, in camera mode, ``rgb``
(the (H, W, 3) uint8 frame they came from).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from actors.layouts import Reachable, room_layout
from actors.scenario import START_CLEARANCE_M, Scenario
from actors.scenario_reader import load_scenario
from actors.scan_memory import ScanMemory
from actors.sensors import DepthBackend, OracleDepth
from actors.sim import NavWorld
from protocol.camera import beam_angles
from deploy.runtime.config import ConfigError, RunConfig, apply_table

EVENTS = ("none", "arrived", "collision", "timeout")
# Goal distance that maps to observation 1.0; farther goals saturate. A fixed scale (not
# the arena's size) keeps observations comparable between training and evaluation worlds.
GOAL_DISTANCE_SCALE_M = 10.0
_GOAL_TRIES = 64  # candidates drawn per batch when sampling a goal or a start position


def env_config(config: RunConfig | None, settings: Mapping[str, Any]) -> RunConfig:
    """A copy of ``config`` (defaults when None) with ``settings`` (``{"section.key":
    value}``) applied, checked exactly like a config file (unknown key, wrong type or
    out-of-range value -> ConfigError naming the key)."""
    cfg = copy.deepcopy(config) if config is not None else RunConfig()
    tables: dict[str, dict[str, Any]] = {}
    for dotted, value in settings.items():
        section, _, key = dotted.partition(".")
        if not key:
            raise ConfigError(f"NavEnv(settings=...): {dotted!r} is not 'section.key'")
        tables.setdefault(section, {})[key] = value
    apply_table(cfg, tables, "NavEnv(settings=...)")
    return cfg


class NavEnv(gym.Env):
    """Mapless navigation of a TurtleBot3-Burger-like robot in a PyBullet world.

    Args:
        world: built-in world (``env1``, ``env2``, ``eval1``, ``eval2``), scenario path,
            or a :class:`~actors.scenario.Scenario` (e.g. a generated layout).
        obs: ``"laser"`` or ``"camera"`` (overrides ``config.env.obs``).
        config: the run configuration (defaults if None).
        depth_backend: the camera-mode range source; when None, ``camera.depth_backend``
            decides (``"oracle"`` builds :class:`OracleDepth`; ``"service"`` needs the
            actor process to pass its depth-service client here). A string here sets
            that ``camera.depth_backend`` key.
        render_mode: ``"rgb_array"`` makes :meth:`render` return the camera frame.
        gui: show PyBullet's GUI (needs a display).
        settings: configuration keys on top of ``config``, e.g.
            ``{"env.max_episode_steps": 200, "laser.noise_std_m": 0.01}``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, world: str | Scenario = "env2", obs: str = "laser",
                 config: RunConfig | None = None,
                 depth_backend: DepthBackend | str | None = None, render_mode: str | None = None,
                 gui: bool = False, settings: Mapping[str, Any] | None = None):
        settings = dict(settings or {})
        if isinstance(depth_backend, str):
            settings["camera.depth_backend"], depth_backend = depth_backend, None
        name = world.name if isinstance(world, Scenario) else str(world)
        self.config = env_config(config, {**settings, "env.world": name, "env.obs": obs})
        cfg = self.cfg = self.config
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not one of "
                             f"{self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.scenario: Scenario = world if isinstance(world, Scenario) else load_scenario(world)
        self.depth_backend = self._make_backend(depth_backend)
        self.world = NavWorld(self.scenario, cfg, gui=gui)
        # The configured world, and the random layout of the current episode (if any).
        self._base = (self.scenario, self.world)
        self._layout_world: NavWorld | None = None
        self._reachable: Reachable | None = None

        n = cfg.env.n_beams
        low = np.concatenate([np.zeros(n + 1), [-1.0, -1.0, -1.0]]).astype(np.float32)
        self.observation_space = spaces.Box(low, np.ones(n + 4, dtype=np.float32),
                                            dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

        route = self.scenario.route
        if route is not None and route.time_limit_s is not None:
            self.max_steps = max(1, math.ceil(route.time_limit_s / cfg.robot.control_dt_s))
        else:
            self.max_steps = cfg.env.max_episode_steps
        # Affine action map a -> (v, w), and the action meaning "stopped".
        self._v_mid, self._v_half = (cfg.robot.v_max + cfg.robot.v_min) / 2, (cfg.robot.v_max - cfg.robot.v_min) / 2
        v_stop = min(max(0.0, cfg.robot.v_min), cfg.robot.v_max)
        self._stop_action = ((v_stop - self._v_mid) / self._v_half if self._v_half > 0 else 0.0,
                             0.0)
        self._inv_range = np.float32(1.0 / cfg.laser.range_max_m)
        self._camera = cfg.env.obs == "camera"
        self._memory: ScanMemory | None = None  # camera + odometry -> a laser-like scan
        if self._camera and cfg.camera.memory_s > 0.0:
            self._memory = ScanMemory.from_config(cfg)
        self._obs = np.zeros(n + 4, dtype=np.float32)
        self._last_rgb: np.ndarray | None = None
        self._goal = (0.0, 0.0)
        self._steps = 0

    def _make_backend(self, backend: DepthBackend | None) -> DepthBackend | None:
        cfg = self.cfg
        if cfg.env.obs != "camera":
            return backend
        if backend is not None:
            if not isinstance(backend, DepthBackend):
                raise TypeError(f"depth_backend {backend!r} has no ranges(rgb, depth_gt) method")
            return backend
        if cfg.camera.depth_backend == "raycast":
            return None  # _ranges casts the camera's beams itself
        if cfg.camera.depth_backend == "service":
            raise ConfigError("camera.depth_backend='service': the depth service client is "
                              "provided by the actor process; pass it as NavEnv(depth_backend=...) "
                              "or use camera.depth_backend='oracle'")
        return OracleDepth(cfg.env.n_beams, cfg.camera.hfov_deg, cfg.laser.range_min_m, cfg.laser.range_max_m,
                           band=self.config.depth.row_band,
                           columns_per_beam=cfg.camera.columns_per_beam)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Put the robot at its start (plus jitter) and pick the first goal.
        ``options={"goal": (x, y)}`` fixes the first goal of a training world."""
        super().reset(seed=seed)
        self._pick_world()
        s = self.scenario.start
        x, y = self._sample_start(s.x, s.y)
        self.world.reset(x, y, s.yaw)
        self._steps = 0
        self._goals_reached = 0
        self._travelled = 0.0
        self._pose = (x, y, s.yaw)
        if options and options.get("goal") is not None:
            gx, gy = options["goal"]
            self._goal = (float(gx), float(gy))
        else:
            self._goal = self._next_goal()
        self._prev_action = self._stop_action
        self._dist = math.hypot(self._goal[0] - x, self._goal[1] - y)
        if self._memory is not None:
            self._memory.reset()
        ranges = self._ranges()
        return self._observe(ranges), self._info("none", ranges)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}: {action!r}")
        a0, a1 = float(a[0]), float(a[1])
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise ValueError(f"action {action!r} is not finite")
        a0, a1 = min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)
        cfg = self.cfg
        collided = self.world.step(self._v_mid + self._v_half * a0, cfg.robot.w_max * a1)
        x, y, yaw = self.world.pose()
        self._travelled += math.hypot(x - self._pose[0], y - self._pose[1])
        self._pose = (x, y, yaw)
        self._steps += 1
        self._prev_action = (a0, a1)

        d0, d1 = self._dist, math.hypot(self._goal[0] - x, self._goal[1] - y)
        terminated = False
        if d1 <= cfg.env.goal_tolerance_m:
            reward, event = cfg.reward.r_arrive, "arrived"
            self._goals_reached += 1
            if self.scenario.is_evaluation and self._goals_reached >= len(
                    self.scenario.route.destinations):
                terminated = True
            else:
                self._goal = self._next_goal()
                d1 = math.hypot(self._goal[0] - x, self._goal[1] - y)
        elif collided:
            reward, event, terminated = cfg.reward.r_collision, "collision", True
        else:
            reward, event = cfg.reward.c_r * (d0 - d1), "none"
        ranges = self._ranges()
        self._dist = d1
        truncated = not terminated and self._steps >= self.max_steps
        if truncated and event == "none":
            event = "timeout"
        info = self._info(event, ranges)
        return self._observe(ranges), float(reward), terminated, truncated, info

    def render(self):
        """The robot's camera frame (H, W, 3) uint8 in ``rgb_array`` mode."""
        if self.render_mode != "rgb_array":
            return None
        if self._camera and self._last_rgb is not None:
            return self._last_rgb
        return self.world.camera_frame()[0]

    def close(self) -> None:
        self._base[1].close()
        if self._layout_world is not None:
            self._layout_world.close()

    # ------------------------------------------------------------------ helpers
    def _ranges(self) -> np.ndarray:
        if not self._camera:
            return self.world.scan(self.np_random)
        r = np.clip(self._camera_ranges(), self.cfg.laser.range_min_m, self.cfg.laser.range_max_m)
        if self._memory is not None:  # the camera's view plus what it saw recently
            return self._memory.update(r, self.world.pose())
        return r.astype(np.float32, copy=False)

    def _camera_ranges(self) -> np.ndarray:
        if self.depth_backend is None:  # raycast: the oracle's ranges without an image
            r = self.world.camera_beam_ranges(*self.world.pose())
            if self.cfg.laser.noise_std_m > 0.0:
                r = r + self.np_random.normal(0.0, self.cfg.laser.noise_std_m, len(r))
            return r
        rgb, depth = self.world.camera_frame()
        self._last_rgb = rgb
        r = np.asarray(self.depth_backend.ranges(rgb, depth), dtype=np.float32)
        if r.shape != (self.cfg.env.n_beams,) or not np.isfinite(r).all():
            raise ValueError(f"depth backend {type(self.depth_backend).__name__} returned "
                             f"{r!r}; expected {self.cfg.env.n_beams} finite ranges")
        return r

    def _observe(self, ranges: np.ndarray) -> np.ndarray:
        n, o = self.cfg.env.n_beams, self._obs
        x, y, yaw = self._pose
        np.multiply(ranges, self._inv_range, out=o[:n])
        o[n] = min(self._dist / GOAL_DISTANCE_SCALE_M, 1.0)
        bearing = math.atan2(self._goal[1] - y, self._goal[0] - x) - yaw
        o[n + 1] = math.remainder(bearing, math.tau) / math.pi
        o[n + 2], o[n + 3] = self._prev_action
        return o.copy()

    def _info(self, event: str, ranges: np.ndarray) -> dict[str, Any]:
        x, y, yaw = self._pose
        info = {"event": event, "goal_distance": self._dist, "position": (x, y), "yaw": yaw,
                "travelled_m": self._travelled,
                "sim_time_s": self._steps * self.cfg.robot.control_dt_s,
                "goals_reached": self._goals_reached, "goal": self._goal, "ranges_m": ranges}
        if self._camera:
            info["rgb"] = self._last_rgb
        return info

    def _next_goal(self) -> tuple[float, float]:
        scn = self.scenario
        if scn.route is not None:
            i = min(self._goals_reached, len(scn.route.destinations) - 1)
            return scn.route.destinations[i]
        g = scn.goal_region
        x, y, _ = self._pose
        for _ in range(100):
            cand = np.stack([self.np_random.uniform(*g.x, _GOAL_TRIES),
                             self.np_random.uniform(*g.y, _GOAL_TRIES)], axis=1)
            ok = ((scn.clearance(cand) >= g.clearance)
                  & (np.hypot(cand[:, 0] - x, cand[:, 1] - y) >= g.min_distance))
            if self._reachable is not None:
                ok &= self._reachable(cand)
            if ok.any():
                gx, gy = cand[int(np.argmax(ok))]
                return float(gx), float(gy)
        raise RuntimeError(f"{scn.source}: found no goal in the goal region with "
                           f"{g.clearance} m clearance and {g.min_distance} m from the robot")

    def _pick_world(self) -> None:
        """Play this episode in the configured world or, with probability
        ``random_layouts`` (training worlds only), in a new random layout (~20 ms)."""
        base = self._base[0]
        if (base.goal_region is None or self.cfg.randomisation.random_layouts <= 0.0
                or self.np_random.random() >= self.cfg.randomisation.random_layouts):
            self.scenario, self.world = self._base
            self._reachable = None
            return
        scn = room_layout(self.np_random)
        if self._layout_world is not None:
            self._layout_world.close()
        self._layout_world = NavWorld(scn, self.cfg)
        self.scenario, self.world = scn, self._layout_world
        self._reachable = Reachable(scn, (scn.start.x, scn.start.y))

    def _sample_start(self, x: float, y: float) -> tuple[float, float]:
        j = self.cfg.randomisation.start_jitter_m
        if j <= 0.0:
            return x, y
        cand = np.array([x, y]) + self.np_random.uniform(-j, j, (_GOAL_TRIES, 2))
        ok = self.scenario.clearance(cand) >= START_CLEARANCE_M + 0.05
        if not ok.any():
            return x, y
        sx, sy = cand[int(np.argmax(ok))]
        return float(sx), float(sy)

    # ------------------------------------------------------------------ test / eval helpers
    def teleport(self, x: float, y: float, yaw: float) -> None:
        """Move the robot to (x, y, yaw) at rest mid-episode; the goal distance is
        re-measured so that the move itself earns no progress reward."""
        self.world.teleport(x, y, yaw)
        self._pose = (x, y, yaw)
        if self._memory is not None:  # odometry does not follow a teleport
            self._memory.reset()
        self._dist = math.hypot(self._goal[0] - x, self._goal[1] - y)

    @property
    def beam_angles(self) -> np.ndarray:
        """Angles (rad, float64 (n,), right to left, relative to the heading) of the
        ranges in the observation: the laser's, or the camera beams' in camera mode."""
        if self._memory is not None:
            return self._memory.laser_angles.copy()
        if self._camera:
            c = self.cfg
            return beam_angles(c.env.n_beams, c.camera.width, c.camera.hfov_deg)
        return self.world.laser.angles.copy()

    @property
    def goal(self) -> tuple[float, float]:
        """The current goal (x, y), m."""
        return self._goal
