"""The TurtleBot3-Burger-like robot: URDF, differential-drive kinematics, bumper.

The robot frame (ROS ``base_footprint``) sits on the floor midway between the wheels,
x forward, y left. PyBullet reports and resets a body's *centre of mass* frame, so this
module converts between the two (the Burger's centre of mass lies 3.2 cm behind the
axle). Wheels and caster collide with the floor only; the body collides with the floor
and every obstacle, and any contact of the body is a bumper hit.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pybullet as p

URDF_PATH = Path(__file__).resolve().parent / "assets" / "burger.urdf"

WHEEL_RADIUS_M = 0.033
WHEEL_SEPARATION_M = 0.160
MOTOR_MAX_TORQUE_NM = 1.0  # Dynamixel XL430 stall torque is about 1.4 N m
# Body footprint in the robot frame (m): the 0.138 x 0.178 m outline including wheels.
BODY_X_M = (-0.101, 0.037)
BODY_HALF_WIDTH_M = 0.089
# Sensor mounts in the robot frame (x, y, z), metres.
LASER_MOUNT_M = (-0.032, 0.0, 0.172)  # LDS-01 centre on top of the Burger
CAMERA_MOUNT_M = (0.045, 0.0, 0.100)  # just ahead of the front plate, looking forward

# Collision categories (bit masks). Bit 1 is the group Bullet gives ray queries, so a
# body is seen by rays iff its mask has RAY; the robot's masks leave it out, which makes
# rays pass through the robot that carries the sensor.
RAY, FLOOR, OBSTACLE, BODY, WHEEL = 1, 2, 4, 8, 16
FLOOR_MASK = RAY | BODY | WHEEL
OBSTACLE_MASK = RAY | BODY
BODY_MASK = FLOOR | OBSTACLE
WHEEL_MASK = FLOOR
RAY_HIT_MASK = FLOOR | OBSTACLE


def mount_position(x: float, y: float, yaw: float,
                   mount: tuple[float, float, float]) -> tuple[float, float, float]:
    """World position (m) of a sensor fixed at ``mount`` (robot frame, m) on a robot at
    (x, y, yaw): the laser's or the camera's origin."""
    c, s = math.cos(yaw), math.sin(yaw)
    mx, my, mz = mount
    return x + c * mx - s * my, y + s * mx + c * my, mz


def _outline(spacing_m: float) -> np.ndarray:
    """(N, 2) points at most ``spacing_m`` apart on the body footprint, robot frame."""
    (x0, x1), h = BODY_X_M, BODY_HALF_WIDTH_M
    corners = np.array([(x0, -h), (x1, -h), (x1, h), (x0, h), (x0, -h)])
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        n = max(1, math.ceil(np.linalg.norm(b - a) / spacing_m))
        pts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(pts)


_OUTLINE = _outline(0.02)  # built once: the virtual bumper asks for it every step


def body_outline(x, y, yaw) -> np.ndarray:
    """Points (N, 2) on the outline of the body footprint (:data:`BODY_X_M` by twice
    :data:`BODY_HALF_WIDTH_M`) of a robot at (x, y, yaw), at most 2 cm apart, in world
    metres: with :meth:`Scenario.clearance`, how near the body is to obstacles. x, y, yaw
    may be arrays of poses (m, m, rad): the outlines of all of them, concatenated."""
    x, y, yaw = (np.asarray(v, dtype=np.float64).reshape(-1, 1) for v in (x, y, yaw))
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = _OUTLINE[:, 0], _OUTLINE[:, 1]
    return np.stack([(x + c * lx - s * ly).ravel(), (y + s * lx + c * ly).ravel()], axis=1)


def wheel_speeds(v: float, w: float) -> tuple[float, float]:
    """Left and right wheel angular speeds (rad/s) for body speeds v (m/s), w (rad/s)."""
    half = w * WHEEL_SEPARATION_M / 2.0
    return (v - half) / WHEEL_RADIUS_M, (v + half) / WHEEL_RADIUS_M


class Burger:
    """One robot in a PyBullet client: ``drive`` sets wheel speeds, ``pose`` reads the
    planar pose of the robot frame, ``teleport`` places it, ``bumped`` reads the bumper."""

    def __init__(self, client, x: float, y: float, yaw: float):
        self._c = client
        self.body: int = client.loadURDF(str(URDF_PATH), [x, y, 0.0],
                                         client.getQuaternionFromEuler([0.0, 0.0, yaw]))
        joints = {client.getJointInfo(self.body, j)[1].decode(): j
                  for j in range(client.getNumJoints(self.body))}
        self.wheels = [joints["wheel_left_joint"], joints["wheel_right_joint"]]
        # Offset of the centre of mass from the robot frame, in the robot frame.
        self._com = client.getDynamicsInfo(self.body, -1)[3]
        client.setCollisionFilterGroupMask(self.body, -1, BODY, BODY_MASK)
        for j in joints.values():
            client.setCollisionFilterGroupMask(self.body, j, WHEEL, WHEEL_MASK)
        # A resting body must never fall asleep: it would ignore the next motor command.
        client.changeDynamics(self.body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING)
        # Hot-path calls bound once (BulletClient builds a new partial on every access).
        cid = client._client
        self._motor = functools.partial(
            p.setJointMotorControlArray, self.body, self.wheels, p.VELOCITY_CONTROL,
            forces=(MOTOR_MAX_TORQUE_NM, MOTOR_MAX_TORQUE_NM), physicsClientId=cid)
        self._base_pose = functools.partial(p.getBasePositionAndOrientation, self.body,
                                            physicsClientId=cid)
        self._contacts = functools.partial(p.getContactPoints, bodyA=self.body, linkIndexA=-1,
                                           physicsClientId=cid)

    def drive(self, v: float, w: float) -> None:
        """Command body speeds v (m/s) and w (rad/s) through the two wheel motors."""
        self._motor(targetVelocities=wheel_speeds(v, w))

    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the robot frame in the world: metres, metres, rad in (-pi, pi]."""
        (px, py, _), (qx, qy, qz, qw) = self._base_pose()
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = self._com[0], self._com[1]
        return px - (c * ox - s * oy), py - (s * ox + c * oy), yaw

    def teleport(self, x: float, y: float, yaw: float) -> None:
        """Place the robot frame at (x, y, yaw) on the floor, at rest, motors stopped."""
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy, oz = self._com
        self._c.resetBasePositionAndOrientation(
            self.body, [x + c * ox - s * oy, y + s * ox + c * oy, oz],
            self._c.getQuaternionFromEuler([0.0, 0.0, yaw]))
        self._c.resetBaseVelocity(self.body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        for j in self.wheels:
            self._c.resetJointState(self.body, j, 0.0, 0.0)
        self.drive(0.0, 0.0)

    def bumped(self) -> bool:
        """True when the body touches anything (an obstacle, a wall, or the floor when the
        robot tipped over). Wheels and caster only ever touch the floor."""
        for contact in self._contacts():
            if contact[8] <= 0.0:  # contactDistance: <= 0 is touching / penetrating
                return True
        return False
