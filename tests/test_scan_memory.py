"""ScanMemory: a forward camera's hits kept in the odometry frame give a laser-like scan
over 180 degrees, including what left the camera's view, and forget what is old."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actors.env import NavEnv
from actors.scan_memory import ScanMemory
from actors.sensors import laser_angles
from protocol.camera import beam_angles
from protocol.config import EnvSection


def memory(memory_s: float = 2.0, clear_min_m: float = 0.0) -> ScanMemory:
    return ScanMemory(beam_angles(10, 128, 80.0), 80.0, laser_angles(10, 180.0), 0.12, 3.5,
                      memory_s, 0.1, clear_min_m=clear_min_m)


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


def test_what_the_camera_sees_gone_is_forgotten_at_once():
    mem = memory(memory_s=30.0)
    mem.update(np.full(10, 1.0), (0.0, 0.0, 0.0))
    assert len(mem) == 10
    out = mem.update(np.full(10, 3.5), (0.0, 0.0, 0.0))  # looked again: nothing there
    assert len(mem) == 0 and out.min() == 3.5
    mem.update(np.full(10, 1.0), (0.0, 0.0, 0.0))
    mem.reset()
    assert len(mem) == 0


def test_a_near_point_survives_a_far_misreading_until_it_is_old():
    """With clear_min_m, a desk side 0.3 m away stays through frames that read it as far
    (the network's flicker at close range); a far point is still replaced at once."""
    mem = memory(memory_s=1.0, clear_min_m=0.5)
    near = np.full(10, 3.5)
    near[2] = 0.3  # a desk side 0.3 m away, right of the axis
    seen = mem.update(near, (0.0, 0.0, 0.0))
    flicker = mem.update(np.full(10, 3.5), (0.0, 0.0, 0.0))  # this frame misreads it
    assert seen.min() < 0.45 and flicker.min() == pytest.approx(seen.min(), abs=1e-6)
    far = np.full(10, 3.5)
    far[2] = 1.0
    mem.update(far, (0.0, 0.0, 0.0))
    gone = mem.update(np.full(10, 3.5), (0.0, 0.0, 0.0))
    assert 0.25 < gone.min() < 0.45  # the 1 m point is gone, the near one is still there
    for _ in range(10):  # forgotten by age (1 s)
        gone = mem.update(np.full(10, 3.5), (0.0, 0.0, 0.0))
    assert gone.min() == 3.5 and len(mem) == 0
    # the env builds the same memory from its [env] table
    built = ScanMemory.from_config(EnvSection(camera_memory_s=1.0, camera_clear_min_m=0.5))
    assert built.clear_min_m == 0.5 and built.max_age == mem.max_age
    assert built.update(near, (0.0, 0.0, 0.0)) == pytest.approx(seen)
    # without clear_min_m (the default) the misreading erases it, as before
    plain = memory(memory_s=1.0)
    plain.update(near, (0.0, 0.0, 0.0))
    assert plain.update(np.full(10, 3.5), (0.0, 0.0, 0.0)).min() == 3.5


def test_camera_memory_env_matches_the_laser_after_a_look_around():
    """Turning in place once round, the remembered scan approaches the laser's."""
    cam = NavEnv("eval1", obs="camera", depth_backend="raycast", camera_memory_s=5.0,
                 camera_columns_per_beam=5)
    laser = NavEnv("eval1", obs="laser", laser_rays_per_beam=5)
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


def test_scan_memory_bench_scores_both_memories_on_one_path(tmp_path):
    """``bench/scan_memory.py`` drives the shipped camera policy through the depth network
    and scores the plain memory and the clear_min one against the true laser."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "scan.json"
    proc = subprocess.run(
        [sys.executable, "bench/scan_memory.py", "--routes", "1", "--world", "eval1",
         "--max-steps", "150", "--json", str(out)],
        cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result == json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["steps"] == 150 and result["memory_updates_per_s"] > 0
    assert result["near_sectors"] > 0  # the first desk, 1 m from the start, is passed close
    for key in ("clear_min_0", "clear_min_0.5"):
        share = result[f"missed_near_share_{key}"]
        assert share is not None and 0.0 <= share <= 1.0
    bad = subprocess.run([sys.executable, "bench/scan_memory.py", "--policy", "laser-env2"],
                         cwd=root, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "not a camera policy" in bad.stderr
