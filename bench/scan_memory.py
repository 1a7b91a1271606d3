"""How often the camera's scan memory misses a near obstacle, with and without
``env.camera_clear_min_m``, against the true laser, through the depth network.

    python bench/scan_memory.py [--policy camera-env2-sector] [--routes 2]
        [--world offices|eval1|eval2|FILE] [--clear-min 0.5] [--max-steps N] [--json FILE]

A camera policy drives ``--routes`` held-out office validation routes
(``zenav eval --world offices``; the default) or runs of an evaluation world (seeds
0..N-1, as ``zenav eval``: to look into a lost run, not to choose) with the shipped
depth network in this process. Every frame's network ranges and the robot's pose also
feed two more scan memories, one that replaces every point in view (``clear_min_m = 0``)
and one with ``--clear-min``, so both are scored on the same path. Each is compared with
the laser a robot at that pose would have (noise-free), sector by sector:

- ``missed_near_share``: of the sectors with an obstacle nearer than 0.5 m, the share
  whose scan reads it more than 0.2 m farther (what clips a desk corner);
  ``..._in_view``: the same over the sectors inside the camera's view, the ones the rule
  is about (the others miss what the camera never saw or saw too long ago);
- ``phantom_near_share``: of the sectors whose scan reads nearer than 0.5 m, the share
  whose truth is more than 0.3 m farther (what makes a policy slow or detour).

Ends with one JSON object; ``ratio_missed_near`` (and ``..._in_view``) is the plain
memory's missed share over the ``--clear-min`` one's (higher = fewer misses with the rule; null when a share is
zero or there was nothing near).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

# Run as a script, bench/ comes first on sys.path, and bench/depth_service.py would
# shadow the depth_service package.
sys.path[:] = [p for p in sys.path
               if os.path.abspath(p or os.curdir) != os.path.dirname(os.path.abspath(__file__))]

NEAR_M = 0.5  # an obstacle this near is one a glancing turn hits
MISSED_BY_M = 0.2  # the scan reads it at least this much farther
PHANTOM_BY_M = 0.3  # the truth is at least this much farther than a near reading


class _RecordingDepth:
    """The depth network in this process; keeps the last frame's ranges."""

    def __init__(self, cfg):
        from depth_service.monodepth2_io import load_configured_model
        from depth_service.pseudo_laser import PseudoLaser

        self.laser = PseudoLaser.from_config(load_configured_model(cfg.depth), cfg)
        self.last = np.zeros(cfg.env.n_beams, np.float32)

    def ranges(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        self.last = self.laser(rgb)
        return self.last


def _memory(cfg, clear_min_m: float):
    from dataclasses import replace

    from actors.scan_memory import ScanMemory

    return ScanMemory.from_config(replace(cfg.env, camera_clear_min_m=clear_min_m))


def _share(hits: np.ndarray, among: np.ndarray) -> float | None:
    return float(hits[among].mean()) if among.any() else None


def _shares(scans: np.ndarray, truth: np.ndarray, in_view: np.ndarray
            ) -> dict[str, float | None]:
    """The shares over all sectors, and over those inside the camera's view (``in_view``:
    (n,) bool), where the memory is replaced by each reading."""
    missed, near = scans - truth > MISSED_BY_M, truth < NEAR_M
    return {"missed_near_share": _share(missed, near),
            "missed_near_share_in_view": _share(missed, near & in_view),
            "phantom_near_share": _share(truth - scans > PHANTOM_BY_M, scans < NEAR_M)}


def main(argv: list[str] | None = None) -> int:
    from actors.env import NavEnv
    from actors.evaluate import apply_sensor, eval_config, validation_route
    from deploy.commands.eval import load_policy
    from protocol.config import load_config

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="camera-env2-sector",
                        help="a camera policy: shipped name, .npz or checkpoint")
    parser.add_argument("--routes", type=int, default=2,
                        help="office validation routes, or runs of --world")
    parser.add_argument("--world", default="offices",
                        help="offices (validation routes) or an evaluation world")
    parser.add_argument("--clear-min", type=float, default=0.5,
                        help="env.camera_clear_min_m of the memory compared (m)")
    parser.add_argument("--max-steps", type=int, default=0,
                        help="stop each route after this many steps (0: the route's end)")
    parser.add_argument("--json", metavar="FILE", help="also write the result here")
    args = parser.parse_args(argv)
    if args.routes < 1 or args.clear_min <= 0.0:
        parser.error("--routes must be >= 1 and --clear-min > 0")

    policy, path, trained = load_policy(args.policy)
    cfg = eval_config(load_config(None, []))
    apply_sensor(cfg, trained or {})
    if cfg.env.obs != "camera" or cfg.env.camera_memory_s <= 0.0:
        parser.error(f"{args.policy}: not a camera policy with a scan memory "
                     f"(obs {cfg.env.obs}, camera_memory_s {cfg.env.camera_memory_s})")
    cfg.env.depth_backend = "oracle"  # replaced by the network below
    depth = _RecordingDepth(cfg)
    variants = {"clear_min_0": 0.0, f"clear_min_{args.clear_min:g}": args.clear_min}
    scans: dict[str, list[np.ndarray]] = {k: [] for k in variants}
    truth: list[np.ndarray] = []
    update_s, steps, outcomes = 0.0, 0, []
    lo, hi = cfg.env.range_min_m, cfg.env.range_max_m
    for seed in range(args.routes):
        world = validation_route(seed, "offices") if args.world == "offices" else args.world
        env = NavEnv(world=world, obs="camera", config=cfg, depth_backend=depth)
        try:
            obs, _ = env.reset(seed=seed)
            memories = {k: _memory(cfg, c) for k, c in variants.items()}
            for k, m in memories.items():  # the reset's frame
                m.update(np.clip(depth.last, lo, hi), env.world.pose())
            n = 0
            while True:
                obs, _, terminated, truncated, info = env.step(
                    policy.act(obs, deterministic=True))
                pose = env.world.pose()
                t0 = time.perf_counter()
                for k, m in memories.items():
                    scans[k].append(m.update(np.clip(depth.last, lo, hi), pose))
                update_s += time.perf_counter() - t0
                truth.append(env.world.laser_at(*pose))
                n += 1
                if terminated or truncated or n == args.max_steps:
                    break
            steps += n
            outcomes.append(f"route {seed}: {info['goals_reached']} destinations, "
                            f"{info['event']} after {n} steps")
            print(outcomes[-1], flush=True)
        finally:
            env.close()

    true = np.stack(truth)
    half_view = np.radians(cfg.env.camera_hfov_deg) / 2.0
    in_view = np.abs(next(iter(memories.values())).laser_angles) < half_view
    result: dict = {"policy": str(args.policy), "world": args.world, "routes": args.routes,
                    "steps": steps, "near_sectors": int((true < NEAR_M).sum()),
                    "near_m": NEAR_M, "missed_by_m": MISSED_BY_M, "phantom_by_m": PHANTOM_BY_M}
    for k in variants:
        for name, value in _shares(np.stack(scans[k]), true, in_view).items():
            result[f"{name}_{k}"] = value
    result["memory_updates_per_s"] = len(variants) * steps / max(update_s, 1e-9)
    for suffix in ("", "_in_view"):
        plain, rule = (result[f"missed_near_share{suffix}_{k}"] for k in variants)
        result[f"ratio_missed_near{suffix}"] = (plain / rule if plain is not None and rule
                                                else None)
    for k in variants:
        print(f"{k:>14}: missed near {result[f'missed_near_share_{k}']} (in view "
              f"{result[f'missed_near_share_in_view_{k}']}), phantom near "
              f"{result[f'phantom_near_share_{k}']}")
    text = json.dumps(result)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
