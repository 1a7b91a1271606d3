"""Single-process training: the navigation env and the learner core in one loop, no Zenoh.

The same pieces as the distributed system (replay buffer, agent, warm-up, update-to-data
ratio from the config) in the simplest arrangement, for tests, debugging and a learning
curve on one machine. ``world`` / ``obs`` pick the env (``zenav/Nav-v0``).

    python -m deploy.train_local --steps 30000 --world env1 --set sac.lr_actor=3e-4

prints one line per curve point on stderr and the whole result as JSON on stdout.

Success rate = goals reached / goal attempts, where an attempt ends with the goal
("arrived"), a collision or a time-out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import actors  # noqa: F401  (registers the env id)
from deploy.runtime.config import RunConfig, load_config
from learner import make_agent
from learner.replay import ReplayBuffer

ENV_ID = "zenav/Nav-v0"


def make_env(cfg: RunConfig, world: str, obs: str):
    """``zenav/Nav-v0`` (``import actors`` registers it; imported here only, so that
    importing the learner package never pulls in the simulator)."""
    return gym.make(ENV_ID, world=world, obs=obs, config=cfg)


def _attempt_stats(events: Counter) -> dict[str, float | int]:
    arrived, collided, timed_out = events["arrived"], events["collision"], events["timeout"]
    attempts = arrived + collided + timed_out
    return {"goals_reached": arrived, "collisions": collided, "timeouts": timed_out,
            "success_rate": arrived / attempts if attempts else 0.0}


def evaluate(env, act: Callable[[np.ndarray], np.ndarray], steps: int,
             seed: int) -> dict[str, float | int]:
    """Run ``act`` (obs -> action) for ``steps`` env steps from ``env.reset(seed)``,
    resetting after each episode; counts goals, collisions, time-outs, episodes."""
    obs, _ = env.reset(seed=seed)
    events: Counter = Counter()
    episodes = 0
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(act(obs))
        events[info["event"]] += 1
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset()
    return {**_attempt_stats(events), "episodes": episodes, "steps": steps}


def train_local(cfg: RunConfig, steps: int, progress: bool = False, *, world: str = "env1",
                obs: str = "laser", curve_every: int = 2000, eval_steps: int = 0) -> dict[str, Any]:
    """Train ``cfg.learner.algo`` for ``steps`` env steps; returns the learning curve.

    Uses ``learner.threads`` torch threads while it runs. Acting: uniform random actions
    for the first ``actors.random_steps`` steps, then the stochastic policy. Learning:
    updates start once the buffer holds ``learner.warmup_steps`` transitions,
    ``learner.utd_ratio`` updates per env step, minibatches of ``learner.batch_size``.
    With ``eval_steps > 0`` the final deterministic policy and a uniform random policy
    are each run for ``eval_steps`` steps on a fresh env with the same seed.

    Returns ``{"curve": [per-window dicts: step, goals_reached, collisions, timeouts,
    success_rate, episodes, mean_return, updates, learner metrics], "train": totals,
    "eval": {"trained", "random"} (if asked), "steps", "updates", "wall_s",
    "env_steps_per_s", "policy": the final ExportedPolicy}``.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.learner.threads)  # more threads than cores thrash at batch 128
    try:
        return _train(cfg, steps, progress, world, obs, curve_every, eval_steps)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: RunConfig, steps: int, progress: bool, world: str, obs: str,
           curve_every: int, eval_steps: int) -> dict[str, Any]:
    seed = cfg.run.seed
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = make_env(cfg, world, obs)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = make_agent(cfg, obs_dim, act_dim)
    buffer = ReplayBuffer(cfg.learner.replay_capacity, obs_dim, act_dim, seed=seed)
    lc = cfg.learner

    curve: list[dict[str, Any]] = []
    window: Counter = Counter()
    total: Counter = Counter()
    returns: list[float] = []
    episode_return, owed, window_episodes, episodes = 0.0, 0.0, 0, 0
    t0 = time.perf_counter()
    o, _ = env.reset(seed=seed)
    for step in range(1, steps + 1):
        if step <= cfg.actors.random_steps:
            a = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            a = agent.act(o, deterministic=False)
        o2, r, terminated, truncated, info = env.step(a)
        buffer.add_batch(o[None], a[None], np.array([r], np.float32), o2[None],
                         np.array([terminated]), actor_id=0, policy_version=agent.updates)
        window[info["event"]] += 1
        episode_return += r
        o = o2
        if terminated or truncated:
            returns.append(episode_return)
            episode_return, episodes, window_episodes = 0.0, episodes + 1, window_episodes + 1
            agent.reset_noise()
            o, _ = env.reset()
        if buffer.size >= max(lc.warmup_steps, lc.batch_size):
            owed += lc.utd_ratio
            while owed >= 1.0:
                agent.update(buffer.sample_torch(lc.batch_size, agent.device))
                owed -= 1.0
        if step % curve_every == 0 or step == steps:
            point = {"step": step, **_attempt_stats(window), "episodes": window_episodes,
                     "mean_return": float(np.mean(returns)) if returns else None,
                     "updates": agent.updates, **agent.metrics()}
            curve.append(point)
            if progress:
                print(_progress_line(point, time.perf_counter() - t0), file=sys.stderr,
                      flush=True)
            total += window
            window, returns, window_episodes = Counter(), [], 0
    wall = time.perf_counter() - t0
    result: dict[str, Any] = {
        "curve": curve, "train": {**_attempt_stats(total), "episodes": episodes},
        "steps": steps, "updates": agent.updates, "wall_s": wall,
        "env_steps_per_s": steps / wall, "policy": agent.export_for(cfg)}
    if eval_steps > 0:
        eval_rng = np.random.default_rng(seed + 1)
        result["eval"] = {
            "trained": evaluate(env, lambda x: agent.act(x, deterministic=True), eval_steps,
                                seed + 1),
            "random": evaluate(env, lambda x: eval_rng.uniform(-1, 1, act_dim).astype(
                np.float32), eval_steps, seed + 1)}
    env.close()
    return result


def _progress_line(p: dict[str, Any], elapsed: float) -> str:
    ret = "-" if p["mean_return"] is None else f"{p['mean_return']:.0f}"
    learner = "".join(f" {k}={p[k]:.3g}" for k in ("critic_loss", "alpha", "entropy",
                                                   "q_mean") if k in p)
    return (f"step {p['step']:>7} goals {p['goals_reached']:>3} collisions "
            f"{p['collisions']:>3} timeouts {p['timeouts']:>2} success "
            f"{p['success_rate']:.2f} return {ret} updates {p['updates']}{learner} "
            f"[{elapsed:.0f} s]")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Train in one process and print the curve.")
    ap.add_argument("--config", help="run configuration TOML")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="SECTION.KEY=VALUE", help="override a config key (repeatable)")
    ap.add_argument("--steps", type=int, default=50_000, help="env steps")
    ap.add_argument("--world", default="env1", help="env1, env2 or a scenario file")
    ap.add_argument("--obs", default="laser", choices=("laser", "camera"))
    ap.add_argument("--curve-every", type=int, default=2000, help="env steps per curve point")
    ap.add_argument("--eval-steps", type=int, default=3000,
                    help="final deterministic-policy and random-policy evaluation steps")
    ap.add_argument("--save-policy", help="write the final ExportedPolicy (.npz) here")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    result = train_local(cfg, args.steps, progress=True, world=args.world, obs=args.obs,
                         curve_every=args.curve_every, eval_steps=args.eval_steps)
    policy = result.pop("policy")
    if args.save_policy:
        policy.save(args.save_policy)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
