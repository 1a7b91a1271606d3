"""Environment speed against the raw PyBullet floor, in one process and one thread.

For each observation mode (laser, camera), on the same world, ``NavEnv.step`` runs with
uniformly random actions, resets included (as a training loop does them), and the
PyBullet calls an env step cannot avoid are timed inside that very run: the
``control_dt_s / physics_dt_s`` ``stepSimulation`` calls plus the one ``rayTestBatch``
(laser) or ``getCameraImage`` (camera). So the floor sees exactly the contacts, motions
and views the env saw, and machine load hits both figures alike.

- ``*_env_steps_per_s``: env steps / wall time of the run (the timers' own cost, about
  1 % of a laser step, counts against the env);
- ``*_raw_floor_steps_per_s``: env steps / time inside the unavoidable calls;
- ``ratio_*_env_to_floor`` = env / floor, the share of env time that is raw simulation
  (target >= 0.75).

Figures are medians over rounds. Usage::

    python bench/env_speed.py [--world env2] [--steps 2000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import pybullet

from actors.env import NavEnv


def timed_run(env: NavEnv, seed: int, actions: np.ndarray) -> tuple[float, float]:
    """(wall seconds, seconds inside the unavoidable PyBullet calls) for ``len(actions)``
    env steps from a reset with ``seed``."""
    spent = [0.0]

    def timed(fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - t0
        return wrapper

    world = env.world
    step, ray, render = world._step, world.laser._ray, pybullet.getCameraImage
    world._step, world.laser._ray = timed(step), timed(ray)
    pybullet.getCameraImage = timed(render)  # actors.sensors calls it through the module
    try:
        env.reset(seed=seed)
        spent[0] = 0.0
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        wall = time.perf_counter() - t0
    finally:
        world._step, world.laser._ray, pybullet.getCameraImage = step, ray, render
    return wall, spent[0]


def measure(mode: str, world: str, steps: int, rounds: int, seed: int) -> dict[str, float]:
    env = NavEnv(world, obs=mode)
    rng = np.random.default_rng(seed)
    try:
        timed_run(env, seed, rng.uniform(-1, 1, (max(steps // 10, 10), 2)))  # warm-up
        runs = [timed_run(env, seed + r, rng.uniform(-1, 1, (steps, 2)).astype(np.float32))
                for r in range(rounds)]
    finally:
        env.close()
    env_rate = statistics.median(steps / wall for wall, _ in runs)
    floor_rate = statistics.median(steps / raw for _, raw in runs)
    ratio = statistics.median(raw / wall for wall, raw in runs)
    return {f"{mode}_env_steps_per_s": round(env_rate, 1),
            f"{mode}_raw_floor_steps_per_s": round(floor_rate, 1),
            f"ratio_{mode}_env_to_floor": round(ratio, 3)}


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
    # A camera step costs about 10x a laser step: a tenth of the steps, similar wall time.
    out.update(measure("camera", args.world, max(args.steps // 10, 20), args.rounds, args.seed))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
