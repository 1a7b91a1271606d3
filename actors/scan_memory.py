"""A 180-degree pseudo-laser from a forward camera and odometry.

The camera sees 80 degrees; a policy that turns round a desk loses the desk's corner
from view and clips it. :class:`ScanMemory` keeps the camera's recent hits as points in
the odometry frame (the robot knows its pose: the goal's distance and angle in the state
need it too), forgets those older than ``memory_s`` and those in the camera's current
view (seen again, or seen gone), and reports per laser sector the nearest point: the scan a laser at ``LASER_MOUNT_M`` would
give, as far as the camera has seen. This is a local obstacle memory in the spirit of a
costmap fed by a depth camera.

Angles: beams and sectors right to left, as everywhere (``actors.sensors``).
"""

from __future__ import annotations

import math

import numpy as np

from actors.robot import CAMERA_MOUNT_M, LASER_MOUNT_M, mount_position
from actors.sensors import laser_angles
from protocol.camera import beam_angles
from deploy.runtime.config import RunConfig


def _bearings(points: np.ndarray, origin: tuple[float, ...], yaw: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) and bearing (rad in [-pi, pi), relative to ``yaw``) of (P, 2) points
    seen from ``origin`` (its x, y)."""
    rel = points - np.asarray(origin[:2])
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
    return np.hypot(rel[:, 0], rel[:, 1]), (bearing + math.pi) % (2 * math.pi) - math.pi


class ScanMemory:
    """Camera pseudo-laser ranges in, laser-like scan out.

    Args:
        camera_angles: (m,) rad, the camera beams' angles from the optical axis.
        camera_hfov_deg: the camera's horizontal field of view: points inside it are
            replaced by each new reading.
        laser_angles: (n,) rad, the output beams' angles (the laser's); each reports the
            nearest remembered point inside its sector (half the spacing either side).
        range_min, range_max: clip limits (m); a camera range >= range_max is no hit.
        memory_s: how long a point outside the view is kept, s.
        dt_s: seconds between two :meth:`update` calls (the control period).
    """

    def __init__(self, camera_angles: np.ndarray, camera_hfov_deg: float,
                 laser_angles: np.ndarray, range_min: float, range_max: float,
                 memory_s: float, dt_s: float):
        self.camera_angles = np.asarray(camera_angles, dtype=np.float64)
        self.half_view = math.radians(camera_hfov_deg) / 2.0
        self.laser_angles = np.asarray(laser_angles, dtype=np.float64)
        n = len(self.laser_angles)
        half = (abs(self.laser_angles[1] - self.laser_angles[0]) / 2.0 if n > 1 else math.pi)
        self._lo, self._hi = self.laser_angles - half, self.laser_angles + half
        self.range_min, self.range_max = float(range_min), float(range_max)
        self.max_age = max(1, round(memory_s / dt_s))
        self.reset()

    @classmethod
    def from_config(cls, cfg: RunConfig) -> ScanMemory:
        """The memory the config describes: its camera beams in, its laser's sectors out."""
        cam, laser = cfg.camera, cfg.laser
        return cls(beam_angles(cfg.env.n_beams, cam.width, cam.hfov_deg), cam.hfov_deg,
                   laser_angles(cfg.env.n_beams, laser.fov_deg), laser.range_min_m,
                   laser.range_max_m, cam.memory_s, cfg.robot.control_dt_s)

    def reset(self) -> None:
        """Forget everything (a new episode, or the robot was moved)."""
        self._points = np.zeros((0, 2))  # odometry frame, m
        self._age = np.zeros(0, dtype=np.int64)  # in updates

    def update(self, ranges: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
        """Take one camera reading at robot ``pose`` (x, y, yaw: m, m, rad); return the
        float32 (n,) scan in metres, right to left."""
        x, y, yaw = pose
        eye = np.array(mount_position(x, y, yaw, CAMERA_MOUNT_M)[:2])
        # forget the old and what the camera sees now
        keep = self._age < self.max_age
        if len(self._points):
            _, bearing = _bearings(self._points, eye, yaw)
            keep &= np.abs(bearing) > self.half_view
        r = np.asarray(ranges, dtype=np.float64)
        hit = r < self.range_max - 1e-6
        a = yaw + self.camera_angles[hit]
        new = eye + r[hit, None] * np.stack([np.cos(a), np.sin(a)], axis=1)
        self._points = np.concatenate([self._points[keep], new])
        self._age = np.concatenate([self._age[keep] + 1, np.zeros(len(new), np.int64)])
        return self._scan(x, y, yaw)

    def _scan(self, x: float, y: float, yaw: float) -> np.ndarray:
        out = np.full(len(self.laser_angles), self.range_max)
        if len(self._points):
            dist, bearing = _bearings(self._points, mount_position(x, y, yaw, LASER_MOUNT_M),
                                      yaw)
            inside = (bearing[None, :] >= self._lo[:, None]) & (bearing[None, :] <= self._hi[:, None])
            out = np.minimum(out, np.where(inside, dist[None, :], np.inf).min(axis=1))
        return np.clip(out, self.range_min, self.range_max).astype(np.float32)

    def __len__(self) -> int:
        """Points remembered now."""
        return len(self._points)
