"""ScanMemory: a forward camera's hits kept in the odometry frame give a laser-like scan
over 180 degrees, including what left the camera's view, and forget what is old."""

from __future__ import annotations

import math

import numpy as np
import pytest

from actors.env import NavEnv
from actors.scan_memory import ScanMemory
from actors.sensors import laser_angles
from protocol.camera import beam_angles
from deploy.runtime.config import load_config


def memory(memory_s: float = 2.0) -> ScanMemory:
    return ScanMemory(beam_angles(10, 128, 80.0), 80.0, laser_angles(10, 180.0), 0.12, 3.5,
                      memory_s, 0.1)


def test_a_wall_seen_ahead_is_still_there_after_turning_away():
    mem = memory()
    wall = np.full(10, 1.0) / np.cos(beam_angles(10, 128, 80.0))  # a wall 1 m ahead (x = 1)
    first = mem.update(wall, (0.0, 0.0, 0.0))
    # the wall is 1 m from the camera (0.045 m ahead of the base), 1.077 m from the laser
    assert first[4:6] == pytest.approx([1.08] * 2, abs=0.01)
    assert first[0] == first[-1] == 3.5  # the sides were never seen
    # turn 90 degrees left: the camera now looks along the wall and sees nothing
    side = mem.update(np.full(10, 3.5), (0.0, 0.0, math.pi / 2))
    assert side[:3].min() < 1.2  # the wall is now on the right, from memory
    assert side[4:6].min() == 3.5
    for _ in range(20):  # 2 s later it is forgotten
        side = mem.update(np.full(10, 3.5), (0.0, 0.0, math.pi / 2))
    assert side.min() == 3.5 and len(mem) == 0
    # the env builds the same memory from the run config
    assert ScanMemory.from_config(load_config(None, ["camera.memory_s=2.0"])).max_age == mem.max_age


def test_what_the_camera_sees_gone_is_forgotten_at_once():
    mem = memory(memory_s=30.0)
    mem.update(np.full(10, 1.0), (0.0, 0.0, 0.0))
    assert len(mem) == 10
    out = mem.update(np.full(10, 3.5), (0.0, 0.0, 0.0))  # looked again: nothing there
    assert len(mem) == 0 and out.min() == 3.5
    mem.update(np.full(10, 1.0), (0.0, 0.0, 0.0))
    mem.reset()
    assert len(mem) == 0


def test_camera_memory_env_matches_the_laser_after_a_look_around():
    """Turning in place once round, the remembered scan approaches the laser's."""
    cam = NavEnv("eval1", obs="camera", depth_backend="raycast",
                 settings={"camera.memory_s": 5.0, "camera.columns_per_beam": 5})
    laser = NavEnv("eval1", obs="laser", settings={"laser.rays_per_beam": 5})
    try:
        cam.reset(seed=0)
        laser.reset(seed=0)
        assert cam.observation_space.shape == (14,)
        assert cam.beam_angles == pytest.approx(laser.beam_angles)
        for _ in range(32):  # 2 rad/s for 3.2 s: a little more than a full turn
            turn = np.array([-1.0, 1.0], np.float32)
            *_, ci = cam.step(turn)
            *_, li = laser.step(turn)
        # each sector's nearest point: the same within a few cm where both see something
        both = (ci["ranges_m"] < 3.4) & (li["ranges_m"] < 3.4)
        assert both.sum() >= 7
        assert ci["ranges_m"][both] == pytest.approx(li["ranges_m"][both], abs=0.12)
    finally:
        cam.close()
        laser.close()
