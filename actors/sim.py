"""The PyBullet navigation world: floor, walls and obstacles of a :class:`Scenario`, one
Burger robot, its laser and camera.

Each :class:`NavWorld` owns its own physics client (``BulletClient``), so several worlds
can live in one process. Physics runs at ``robot.physics_dt_s``; :meth:`NavWorld.step`
holds one action for ``control_dt_s / physics_dt_s`` physics steps and reports whether the
bumper fired. Everything is deterministic: :meth:`NavWorld.reset` restores the saved
physics state (contact caches included) before placing the robot.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys

import numpy as np
import pybullet as p
from pybullet_utils.bullet_client import BulletClient

from actors.meshes import box_mesh, cylinder_mesh, floor_mesh
from actors.robot import (CAMERA_MOUNT_M, FLOOR, FLOOR_MASK, LASER_MOUNT_M, OBSTACLE,
                          OBSTACLE_MASK, Burger, mount_position)
from actors.scenario import Box, Cylinder, Scenario
from actors.sensors import Camera, Laser, Lighting, cast_rays, laser_angles, sector_ray_angles
from actors.textures import TEXTURE_NAMES, load_texture, make_pattern
from protocol.camera import column_angles, sector_columns
from deploy.runtime.config import ConfigError, RunConfig

GRAVITY = 9.81


class GuiUnavailableError(RuntimeError):
    """PyBullet's GUI was asked for on a machine without a display."""


def control_substeps(cfg: RunConfig) -> int:
    """Physics steps per control step; ``control_dt_s`` must be a multiple of ``physics_dt_s``."""
    n = round(cfg.robot.control_dt_s / cfg.robot.physics_dt_s)
    if n < 1 or abs(n * cfg.robot.physics_dt_s - cfg.robot.control_dt_s) > 1e-9:
        raise ConfigError(f"robot.physics_dt_s={cfg.robot.physics_dt_s} must divide "
                          f"robot.control_dt_s={cfg.robot.control_dt_s} into whole steps")
    return n


@contextlib.contextmanager
def _stdout_silenced():
    """Silence the C-level stdout (PyBullet prints ``argv[0]=`` on every connect, which
    would corrupt the machine-readable output of commands and benchmarks)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _connect(gui: bool) -> BulletClient:
    if not gui:
        with _stdout_silenced():
            return BulletClient(p.DIRECT)
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        raise GuiUnavailableError("the PyBullet GUI needs a display, but DISPLAY is not set; "
                                  "run without --gui (DIRECT mode) or on a desktop session")
    client = BulletClient(p.GUI)
    client.configureDebugVisualizer(p.COV_ENABLE_GUI, 0)
    return client


class NavWorld:
    """A scenario built in PyBullet with one robot.

    Args:
        scenario: the world to build (see ``actors.scenario``).
        cfg: the run configuration (its robot timing, laser and camera).
        gui: open PyBullet's GUI window instead of DIRECT mode.
    """

    def __init__(self, scenario: Scenario, cfg: RunConfig, gui: bool = False):
        self.scenario, self.cfg = scenario, cfg
        self.substeps = control_substeps(cfg)
        self.client = c = _connect(gui)
        c.setGravity(0.0, 0.0, -GRAVITY)
        # Pyramid (not cone) friction: driving distance and heading agree with cone
        # friction within 1-2 % (measured when choosing it), at half the cost of a
        # physics step while the wheels roll.
        c.setPhysicsEngineParameter(fixedTimeStep=cfg.robot.physics_dt_s, numSubSteps=0,
                                    deterministicOverlappingPairs=1, enableConeFriction=0)
        self._textures: dict[str, int] = {}
        self._random_pool: list[int] = []  # texture ids for randomise_appearance
        # (body, scenario colour, scenario texture) of every visible static object.
        self._surfaces: list[tuple[int, tuple, str | None]] = []
        self._build_static(scenario)
        s = scenario.start
        self.robot = Burger(c, s.x, s.y, s.yaw)
        com = c.getDynamicsInfo(self.robot.body, -1)[3]
        angles = laser_angles(cfg.env.n_beams, cfg.laser.fov_deg)
        self.laser = Laser(c, self.robot.body,
                           tuple(m - o for m, o in zip(LASER_MOUNT_M, com)),
                           angles, cfg.laser.range_min_m, cfg.laser.range_max_m, cfg.laser.noise_std_m,
                           sector_ray_angles(angles, cfg.laser.rays_per_beam, cfg.laser.fov_deg))
        self.camera = Camera(c, cfg.camera.width, cfg.camera.height, cfg.camera.hfov_deg)
        self._step = functools.partial(p.stepSimulation, physicsClientId=c._client)
        self.default_appearance()
        # Saved after one physics step, so that the state includes the wheels' contact
        # manifolds: restoring it then also resets the solver's warm-start caches, which
        # makes every episode independent of the ones before it.
        self._step()
        self._saved = c.saveState()

    # ------------------------------------------------------------------ construction
    def _build_static(self, scn: Scenario) -> None:
        c = self.client
        hx, hy = scn.half_extent
        floor = c.createMultiBody(
            0, c.createCollisionShape(p.GEOM_PLANE),
            c.createVisualShape(p.GEOM_MESH, **floor_mesh(hx + 0.5, hy + 0.5)))
        c.setCollisionFilterGroupMask(floor, -1, FLOOR, FLOOR_MASK)
        self.floor = floor
        self._surfaces.append((floor, scn.floor_color, scn.floor_texture))
        for b in scn.boxes:
            self._add_obstacle(b)
        for cyl in scn.cylinders:
            self._add_obstacle(cyl)

    def _add_obstacle(self, o: Box | Cylinder) -> int:
        c = self.client
        if isinstance(o, Box):
            half = (o.size[0] / 2, o.size[1] / 2, o.size[2] / 2)
            col = c.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            vis = c.createVisualShape(p.GEOM_MESH, **box_mesh(half))
            z, yaw = o.size[2] / 2, o.yaw
        else:
            col = c.createCollisionShape(p.GEOM_CYLINDER, radius=o.radius, height=o.height)
            vis = c.createVisualShape(p.GEOM_MESH, **cylinder_mesh(o.radius, o.height))
            z, yaw = o.height / 2, 0.0
        body = c.createMultiBody(0, col, vis, [o.center[0], o.center[1], z],
                                 c.getQuaternionFromEuler([0.0, 0.0, yaw]))
        c.setCollisionFilterGroupMask(body, -1, OBSTACLE, OBSTACLE_MASK)
        self._surfaces.append((body, o.color, o.texture))
        return body

    def _texture(self, name: str, rng: np.random.Generator | None = None) -> int:
        if rng is not None:  # a fresh random variant (domain randomisation)
            return load_texture(self.client, make_pattern(name, rng=rng))
        if name not in self._textures:
            self._textures[name] = load_texture(self.client, make_pattern(name))
        return self._textures[name]

    # ------------------------------------------------------------------ appearance
    def default_appearance(self) -> None:
        """Colours, textures and lighting as the scenario file says."""
        for body, color, texture in self._surfaces:
            kw = {"textureUniqueId": self._texture(texture) if texture else -1}
            self.client.changeVisualShape(body, -1, rgbaColor=list(color), **kw)
        self.camera.lighting = Lighting()

    def randomise_appearance(self, rng: np.random.Generator, texture_prob: float = 0.7,
                             pool_size: int = 12) -> None:
        """Random colours, textures and lighting for every surface (domain randomisation
        for depth-network training on simulator data). Geometry is untouched. Textures come
        from a pool of ``pool_size`` random variants generated on first use (PyBullet never
        frees a texture, so the pool keeps memory bounded)."""
        if not self._random_pool:
            self._random_pool = [self._texture(TEXTURE_NAMES[i % len(TEXTURE_NAMES)], rng)
                                 for i in range(pool_size)]
        for body, _, _ in self._surfaces:
            color = [*rng.uniform(0.15, 1.0, 3), 1.0]
            tex = (self._random_pool[int(rng.integers(len(self._random_pool)))]
                   if rng.random() < texture_prob else -1)
            self.client.changeVisualShape(body, -1, rgbaColor=color, textureUniqueId=tex)
        az, el = rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 1.4)
        self.camera.lighting = Lighting(
            direction=(math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)),
            color=tuple(rng.uniform(0.7, 1.0, 3)), ambient=float(rng.uniform(0.3, 0.8)),
            diffuse=float(rng.uniform(0.2, 0.6)), specular=float(rng.uniform(0.0, 0.3)),
            shadow=bool(rng.random() < 0.5))

    # ------------------------------------------------------------------ dynamics
    def reset(self, x: float, y: float, yaw: float) -> None:
        """Restore the initial physics state and place the robot at rest at (x, y, yaw)."""
        self.client.restoreState(self._saved)
        self.robot.teleport(x, y, yaw)

    def teleport(self, x: float, y: float, yaw: float) -> None:
        """Move the robot to (x, y, yaw) at rest without resetting anything else."""
        self.robot.teleport(x, y, yaw)

    def step(self, v: float, w: float) -> bool:
        """Drive at v (m/s), w (rad/s) for one control period; True if the bumper fired
        (physics stops at the first physics step that touches)."""
        self.robot.drive(v, w)
        bumped = self.robot.bumped
        for _ in range(self.substeps):
            self._step()
            if bumped():
                return True
        return False

    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the robot frame: m, m, rad."""
        return self.robot.pose()

    # ------------------------------------------------------------------ sensing
    def scan(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """The robot's laser: float32 (n_beams,) ranges in m, right to left."""
        return self.laser.scan(rng)

    def camera_eye(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """World position of the camera for a robot at (x, y, yaw)."""
        return mount_position(x, y, yaw, CAMERA_MOUNT_M)

    def camera_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and true z-depth (H, W) float32 (m) from the robot's camera."""
        return self.render_camera(*self.pose())

    def render_camera(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """RGB and true z-depth of the camera of a robot standing at (x, y, yaw); the
        robot itself is not moved (it stays behind the camera, out of view)."""
        return self.camera.render(self.camera_eye(x, y, yaw), yaw)

    def ranges_at(self, x: float, y: float, z: float, yaw: float,
                  angles: np.ndarray) -> np.ndarray:
        """Noise-free ranges (float32, m) from world point (x, y, z) along ``angles``
        (rad, relative to ``yaw``), clipped to the laser's range limits."""
        a = yaw + np.asarray(angles, dtype=np.float64)
        dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
        origins = np.tile([x, y, z], (len(a), 1))
        return cast_rays(self.client, origins, dirs, self.cfg.laser.range_min_m, self.cfg.laser.range_max_m)

    def laser_at(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Noise-free laser scan of a robot standing at (x, y, yaw)."""
        return self.laser.beams(self.ranges_at(*mount_position(x, y, yaw, LASER_MOUNT_M),
                                               yaw, self.laser.ray_angles))

    def camera_beam_ranges(self, x: float, y: float, yaw: float) -> np.ndarray:
        """True ranges along the camera's pseudo-laser beams (``protocol.camera``), cast
        from the camera of a robot at (x, y, yaw): the target a depth backend should hit."""
        cfg = self.cfg
        cols = sector_columns(cfg.env.n_beams, cfg.camera.width, cfg.camera.columns_per_beam)
        rays = self.ranges_at(*self.camera_eye(x, y, yaw), yaw,
                              column_angles(cols.reshape(-1), cfg.camera.width,
                                            cfg.camera.hfov_deg))
        return rays.reshape(cols.shape).min(axis=1)

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if getattr(self.client, "_client", -1) >= 0:
            self.client.disconnect()

    def __enter__(self) -> NavWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
