"""Environment speed against the raw PyBullet floor, in one process and one thread.

For each observation mode (laser, camera) this measures:
- ``*_env_steps_per_s``: ``NavEnv.step`` with random actions (resets included, as a
  training loop would do them);
- ``*_raw_floor_steps_per_s``: what one env step cannot avoid, on the same world and
  client: ``control_dt_s / physics_dt_s`` bare ``stepSimulation`` calls plus one
  ``rayTestBatch`` of the laser's rays (laser) or one ``getCameraImage`` (camera);
- ``ratio_*_env_to_floor`` = env / floor (target: >= 0.75).

Env and floor run in alternating rounds; each figure is the median over rounds, which
keeps the ratio fair on a machine shared with other work.

    python bench/env_speed.py [--world env2] [--steps 2000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time

import numpy as np
import pybullet as p

from actors.env import NavEnv
from actors.robot import RAY_HIT_MASK


def env_rate(env: NavEnv, actions: np.ndarray) -> float:
    """Env steps per second over ``actions`` (resetting when an episode ends)."""
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def floor_rate(env: NavEnv, steps: int, mode: str) -> float:
    """Raw PyBullet calls per env step, as steps per second (same client and world)."""
    w = env.world
    cid, n_sub, body = w.client._client, w.substeps, w.robot.body
    laser, cam = w.laser, w.camera
    light = cam.lighting.kwargs()
    # The robot drives a small circle: a rolling robot costs the physics more than a
    # resting one, the camera sweeps through varied views (render cost depends on the
    # view), and the circle keeps the robot clear of obstacles.
    w.robot.drive(0.1, 1.0)
    t0 = time.perf_counter()
    for _ in range(steps):
        for _ in range(n_sub):
            p.stepSimulation(physicsClientId=cid)
        if mode == "laser":
            p.rayTestBatch(laser._from, laser._to, parentObjectUniqueId=body, parentLinkIndex=-1,
                           collisionFilterMask=RAY_HIT_MASK, physicsClientId=cid)
        else:
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            yaw = p.getEulerFromQuaternion(orn)[2]
            eye = (pos[0], pos[1], 0.1)
            view = p.computeViewMatrix(eye, (eye[0] + math.cos(yaw), eye[1] + math.sin(yaw),
                                             0.1), (0, 0, 1), physicsClientId=cid)
            p.getCameraImage(cam.width, cam.height, view, cam._proj, renderer=p.ER_TINY_RENDERER,
                             flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=cid, **light)
    return steps / (time.perf_counter() - t0)


def measure(mode: str, world: str, steps: int, rounds: int, seed: int) -> dict[str, float]:
    env = NavEnv(world, obs=mode)
    rng = np.random.default_rng(seed)
    try:
        env.reset(seed=seed)
        env_rate(env, rng.uniform(-1, 1, (steps // 10, 2)).astype(np.float32))  # warm-up
        envs, floors = [], []
        for _ in range(rounds):
            envs.append(env_rate(env, rng.uniform(-1, 1, (steps, 2)).astype(np.float32)))
            env.reset()
            floors.append(floor_rate(env, steps, mode))
    finally:
        env.close()
    e, f = statistics.median(envs), statistics.median(floors)
    return {f"{mode}_env_steps_per_s": round(e, 1), f"{mode}_raw_floor_steps_per_s": round(f, 1),
            f"ratio_{mode}_env_to_floor": round(e / f, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="env2")
    ap.add_argument("--steps", type=int, default=2000, help="laser steps per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out: dict[str, object] = {"world": args.world, "rounds": args.rounds,
                              "cpu_count": os.cpu_count()}
    out.update(measure("laser", args.world, args.steps, args.rounds, args.seed))
    # A camera step is about 10x dearer; a tenth of the steps gives similar wall time.
    out.update(measure("camera", args.world, max(args.steps // 10, 20), args.rounds, args.seed))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
