"""Range sensors of the simulated robot: the laser scanner, the RGB-D camera, and the
pluggable depth backends that turn camera frames into pseudo-laser ranges.

Beam order everywhere (laser, camera pseudo-laser, ``protocol.camera``): from right
(negative angle, clockwise from straight ahead) to left (positive angle), like a ROS
LaserScan from ``angle_min`` to ``angle_max``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import pybullet as p

from actors.robot import RAY_HIT_MASK
from protocol.camera import depth_to_ranges

CAMERA_NEAR_M = 0.02
CAMERA_FAR_M = 30.0


def laser_angles(n: int, fov_deg: float) -> np.ndarray:
    """Beam angles (rad, shape (n,)) spread evenly over ``fov_deg``, right to left. A
    full circle (360 deg) does not repeat the first beam at the end."""
    half = math.radians(fov_deg) / 2.0
    if n == 1:
        return np.zeros(1)
    if fov_deg >= 360.0:
        return np.linspace(-math.pi, math.pi, n, endpoint=False)
    return np.linspace(-half, half, n)


def sector_ray_angles(angles: np.ndarray, rays_per_beam: int, fov_deg: float) -> np.ndarray:
    """Ray angles (rad, shape (n * k,), beam by beam) for beams that each report the
    minimum over ``k = rays_per_beam`` rays spread evenly across the beam's sector: half
    the spacing to either neighbour, kept inside the field of view. ``k = 1``: the beam
    angles themselves. Thin obstacles (a door jamb's end) between 20-degree beams are
    then seen by the beam whose sector they fall in."""
    angles = np.asarray(angles, dtype=np.float64)
    if rays_per_beam == 1 or len(angles) < 2:
        return angles.copy()
    half_gap = (angles[1] - angles[0]) / 2.0
    offsets = np.linspace(-half_gap, half_gap, rays_per_beam)
    rays = angles[:, None] + offsets[None, :]
    if fov_deg < 360.0:
        half = math.radians(fov_deg) / 2.0
        rays = np.clip(rays, -half, half)
    return rays.reshape(-1)


def cast_rays(client, origins: np.ndarray, directions: np.ndarray, range_min: float,
              range_max: float, parent: int = -1) -> np.ndarray:
    """Ranges (float32, metres, shape (n,)) along rays from ``origins`` (n, 3) in unit
    ``directions`` (n, 3), clipped to [range_min, range_max]. With ``parent`` a body id,
    origins and directions are in that body's centre-of-mass frame. The robot is
    invisible to the rays (collision masks, see ``actors.robot``)."""
    ends = origins + directions * range_max
    hits = client.rayTestBatch(origins, ends, parentObjectUniqueId=parent,
                               collisionFilterMask=RAY_HIT_MASK)
    frac = np.fromiter((h[2] for h in hits), dtype=np.float32, count=len(hits))
    return np.clip(frac * np.float32(range_max), range_min, range_max)


class Laser:
    """A planar laser scanner fixed to a body (like the Burger's LDS-01).

    The rays are given once, in the body's centre-of-mass frame, so that a scan costs a
    single ``rayTestBatch`` call and no per-step geometry in Python. ``ray_angles``
    (default: ``angles``, one ray per beam) holds ``k`` rays per beam, beam by beam
    (:func:`sector_ray_angles`); each beam then reports the minimum of its rays.
    """

    def __init__(self, client, body: int, mount_com: tuple[float, float, float],
                 angles: np.ndarray, range_min: float, range_max: float, noise_std: float = 0.0,
                 ray_angles: np.ndarray | None = None):
        self.angles = np.asarray(angles, dtype=np.float64)
        self.ray_angles = (self.angles.copy() if ray_angles is None
                           else np.asarray(ray_angles, dtype=np.float64))
        self.range_min, self.range_max, self.noise_std = range_min, range_max, noise_std
        n, m = len(self.angles), len(self.ray_angles)
        if m % n:
            raise ValueError(f"{m} ray angles do not divide into {n} beams")
        self.rays_per_beam = m // n
        origins = np.tile(np.asarray(mount_com, dtype=np.float64), (m, 1))
        dirs = np.stack([np.cos(self.ray_angles), np.sin(self.ray_angles), np.zeros(m)], axis=1)
        self._from = origins.tolist()
        self._to = (origins + dirs * range_max).tolist()
        self._body, self._n, self._m = body, n, m
        self._ray = functools.partial(p.rayTestBatch, self._from, self._to,
                                      parentObjectUniqueId=body, parentLinkIndex=-1,
                                      collisionFilterMask=RAY_HIT_MASK,
                                      physicsClientId=client._client)
        self._lo, self._hi = np.float32(range_min), np.float32(range_max)

    def beams(self, rays: np.ndarray) -> np.ndarray:
        """Per-beam values (n,) of per-ray values (n * k,): each beam's minimum (the
        nearest hit of its sector's rays); the rays themselves when k = 1."""
        if self.rays_per_beam == 1:
            return rays
        return rays.reshape(self._n, self.rays_per_beam).min(axis=1)

    def scan(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """One scan: float32 ranges (n,), metres, right to left, clipped to
        [range_min, range_max]; Gaussian noise of ``noise_std`` added when rng is given."""
        r = self.beams(np.fromiter((h[2] for h in self._ray()), dtype=np.float32,
                                   count=self._m))
        r *= self._hi  # hit fraction of a ray range_max long: already <= range_max
        if self.noise_std > 0.0 and rng is not None:
            r += rng.normal(0.0, self.noise_std, self._n).astype(np.float32)
            np.minimum(r, self._hi, out=r)
        # ufuncs with out=: np.clip's Python wrapper costs more than the ray test here
        return np.maximum(r, self._lo, out=r)


@dataclass
class Lighting:
    """Parameters of PyBullet's tiny renderer light (see ``getCameraImage``)."""

    direction: tuple[float, float, float] = (0.3, 0.2, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05
    shadow: bool = False

    def kwargs(self) -> dict:
        return dict(lightDirection=list(self.direction), lightColor=list(self.color),
                    lightAmbientCoeff=self.ambient, lightDiffuseCoeff=self.diffuse,
                    lightSpecularCoeff=self.specular, shadow=int(self.shadow))


@dataclass
class Camera:
    """A forward-looking pinhole RGB-D camera rendered with ER_TINY_RENDERER (CPU, works
    in DIRECT mode). ``hfov_deg`` is the horizontal field of view; square pixels."""

    client: object
    width: int
    height: int
    hfov_deg: float
    near: float = CAMERA_NEAR_M
    far: float = CAMERA_FAR_M
    lighting: Lighting = field(default_factory=Lighting)

    def __post_init__(self) -> None:
        aspect = self.width / self.height
        vfov = 2.0 * math.degrees(math.atan(math.tan(math.radians(self.hfov_deg) / 2) / aspect))
        self._proj = self.client.computeProjectionMatrixFOV(vfov, aspect, self.near, self.far)
        self._cid = self.client._client

    def render(self, eye: tuple[float, float, float], yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """Render from ``eye`` (world, m) looking horizontally along ``yaw`` (rad).

        Returns:
            rgb: (H, W, 3) uint8, column 0 is the left edge of the image; a view into
                the renderer's RGBA buffer (``np.ascontiguousarray`` it to serialise).
            depth: (H, W) float32 metric z-depth (distance along the optical axis), m,
                linearised from the OpenGL depth buffer with the near / far planes.
        """
        c, s = math.cos(yaw), math.sin(yaw)
        view = p.computeViewMatrix(eye, (eye[0] + c, eye[1] + s, eye[2]), (0.0, 0.0, 1.0),
                                   physicsClientId=self._cid)
        _, _, rgba, zbuf, _ = p.getCameraImage(
            self.width, self.height, view, self._proj, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self._cid, **self.lighting.kwargs())
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[..., :3]
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(self.height, self.width)
        depth = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        return rgb, depth.astype(np.float32, copy=False)


@runtime_checkable
class DepthBackend(Protocol):
    """Turns one camera frame into pseudo-laser ranges.

    ``ranges(rgb, depth_gt)`` gets the (H, W, 3) uint8 frame and the simulator's
    ground-truth (H, W) float32 z-depth (m; a real backend ignores it) and returns n
    float32 ranges in metres, ordered right to left like the laser.
    """

    def ranges(self, rgb: np.ndarray, depth_gt: np.ndarray) -> np.ndarray: ...


class OracleDepth:
    """The *oracle* pseudo-laser: the ground-truth depth row converted to ranges with
    ``protocol.camera.depth_to_ranges``, i.e. what a perfect depth network would give.
    A stand-in until the depth service answers, and the upper bound to compare it with."""

    def __init__(self, n_beams: int, hfov_deg: float, range_min: float, range_max: float,
                 band: int = 1, columns_per_beam: int = 1):
        self.n_beams, self.hfov_deg, self.band = n_beams, hfov_deg, band
        self.columns_per_beam = columns_per_beam
        self.range_min, self.range_max = range_min, range_max

    def ranges(self, rgb: np.ndarray, depth_gt: np.ndarray) -> np.ndarray:
        return depth_to_ranges(depth_gt, self.n_beams, self.hfov_deg, self.range_min,
                               self.range_max, self.band, self.columns_per_beam)
