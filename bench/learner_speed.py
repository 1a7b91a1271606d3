"""Gradient updates/s of zenav's SAC backends vs Stable-Baselines3's SAC, plus replay rates.

Every learner gets the same network sizes (256x256 and 512x512x512), batch 128,
observation / action sizes 14 / 2 (the paper's MDP), the same torch thread count and a
replay buffer filled with the same random transitions; a step is one minibatch sample
plus one gradient update, for all of them. zenav runs each ``learner.backend``
(compiled, autograd). After a warm-up (the compiled backend's first update
compiles its graph: ``compile_s_<size>``, by default into an empty inductor cache, so it
is a first run's compile) they take turns in short chunks of updates (0.1-0.2 s), the
order rotating every round, so load from other work on a shared machine hits all alike;
a figure is the median over the rounds of a learner's chunk rate. Also: replay insert /
sample rates and the batch-1 numpy policy latency. Prints one JSON object.

    python bench/learner_speed.py               # CPU, 1 torch thread, both sizes
    python bench/learner_speed.py --threads 2 --rounds 40 --sizes 256 --warm-cache
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from torch._inductor.utils import fresh_cache

from learner import make_agent
from learner.replay import ReplayBuffer
from learner.sac import SAC
from deploy.runtime.config import LearnerSection, SACSection, load_config
from protocol.policy import ExportedPolicy

OBS_DIM, ACT_DIM, BATCH, FILL = 14, 2, 128, 20_000
BACKENDS = ("compiled", "autograd")
SIZES = {"256": [256, 256], "512": [512, 512, 512]}
CHUNK = {"256": 25, "512": 6}  # updates per timed chunk: 0.1-0.2 s each


def random_transitions(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"obs": rng.standard_normal((n, OBS_DIM), dtype=np.float32),
            "action": rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
            "reward": rng.standard_normal(n, dtype=np.float32),
            "next_obs": rng.standard_normal((n, OBS_DIM), dtype=np.float32),
            "terminated": rng.random(n) < 0.05}


class ZenavLearner:
    """zenav SAC with ``backend`` on its replay buffer; a step is ``sample_torch`` +
    ``update``. ``first_s``: the first update's time (the compiled backend compiles)."""

    def __init__(self, hidden: list[int], data: dict[str, np.ndarray], device: str,
                 backend: str) -> None:
        self.buffer = ReplayBuffer(FILL, OBS_DIM, ACT_DIM, seed=0)
        self.buffer.add_batch(**data, actor_id=0, policy_version=0)
        cfg = load_config(None, [f"sac.hidden={hidden}", f"learner.backend={backend}",
                                 f"learner.batch_size={BATCH}"])
        self.agent = make_agent(cfg, OBS_DIM, ACT_DIM, device)
        self.device = device
        t0 = time.perf_counter()
        self.run(1)
        self.first_s = time.perf_counter() - t0

    def run(self, updates: int) -> None:
        for _ in range(updates):
            self.agent.update(self.buffer.sample_torch(BATCH, self.device))
        self.agent.metrics()  # the one host sync belongs to the timed region


class _SpecEnv(gym.Env):
    """Only the spaces matter: SB3 needs them to build its networks; never stepped."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)


class SB3Learner:
    """SB3 SAC with the same data in its replay buffer; a step is one gradient step of
    ``model.train(gradient_steps, batch_size)`` (its sampling included, as for zenav)."""

    def __init__(self, hidden: list[int], data: dict[str, np.ndarray], device: str) -> None:
        from stable_baselines3 import SAC as SB3SAC
        from stable_baselines3.common.logger import configure

        self.model = SB3SAC("MlpPolicy", _SpecEnv(), buffer_size=FILL, batch_size=BATCH,
                            learning_rate=1e-4, policy_kwargs={"net_arch": hidden},
                            device=device, seed=0, verbose=0)
        self.model.set_logger(configure(None, []))
        rb = self.model.replay_buffer
        rb.observations[:, 0] = data["obs"]
        rb.next_observations[:, 0] = data["next_obs"]
        rb.actions[:, 0] = data["action"]
        rb.rewards[:, 0] = data["reward"]
        rb.dones[:, 0] = data["terminated"]
        rb.full, rb.pos = True, 0

    def run(self, updates: int) -> None:
        self.model.train(gradient_steps=updates, batch_size=BATCH)


def compare(hidden: list[int], data: dict[str, np.ndarray], chunk: int, rounds: int,
            device: str, backends: list[str]) -> tuple[dict[str, float], float | None]:
    """Median updates/s of each zenav backend and SB3 over ``rounds`` rounds in which
    they take turns (order rotating) in chunks of ``chunk`` updates, and the compiled
    backend's first-update (compile) time."""
    learners: dict[str, ZenavLearner | SB3Learner] = {
        b: ZenavLearner(hidden, data, device, b) for b in backends}
    learners["sb3"] = SB3Learner(hidden, data, device)
    for learner in learners.values():
        learner.run(max(10, 2 * chunk))  # warm-up: allocations, lazy init, caches
    rates: dict[str, list[float]] = {name: [] for name in learners}
    names = list(learners)
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            t0 = time.perf_counter()
            learners[name].run(chunk)
            rates[name].append(chunk / (time.perf_counter() - t0))
    compiled = learners.get("compiled")
    return ({k: statistics.median(v) for k, v in rates.items()},
            compiled.first_s if isinstance(compiled, ZenavLearner) else None)


def replay_rates(rng: np.random.Generator) -> dict[str, float]:
    """Insert in actor-sized batches of 64 (the default publish batch); sample batch 128."""
    cap, chunk = 100_000, 64
    buf = ReplayBuffer(cap, OBS_DIM, ACT_DIM, seed=0)
    data = random_transitions(chunk, rng)
    n_insert = 3 * cap // chunk
    t0 = time.perf_counter()
    for _ in range(n_insert):
        buf.add_batch(**data, actor_id=1, policy_version=7)
    insert = n_insert * chunk / (time.perf_counter() - t0)
    n_sample = 5000
    t0 = time.perf_counter()
    for _ in range(n_sample):
        buf.sample_torch(BATCH)
    sample = n_sample * BATCH / (time.perf_counter() - t0)
    return {"insert_transitions_per_s": insert, "sample_transitions_per_s": sample}


def policy_act_us(rng: np.random.Generator) -> float:
    """Median wall time of one batch-1 numpy ``ExportedPolicy.act`` (256x256 SAC actor)."""
    policy: ExportedPolicy = SAC(OBS_DIM, ACT_DIM, SACSection(hidden=[256, 256])).export_policy()
    obs = rng.standard_normal(OBS_DIM, dtype=np.float32)
    times = []
    for _ in range(2000):
        t0 = time.perf_counter()
        policy.act(obs, deterministic=False, rng=rng)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads for all learners")
    ap.add_argument("--rounds", type=int, default=15, help="timed rounds per size")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply the chunk sizes")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--sizes", default="256,512", help="comma list of: 256, 512")
    ap.add_argument("--backends", default=",".join(BACKENDS),
                    help=f"comma list of zenav backends: {', '.join(BACKENDS)}")
    ap.add_argument("--warm-cache", action="store_true",
                    help="compile into inductor's usual on-disk cache (a later run's compile)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    data = random_transitions(FILL, rng)
    backends = args.backends.split(",")
    default = LearnerSection().backend
    out: dict[str, float | int | str | None] = {
        "threads": args.threads, "batch_size": BATCH, "device": args.device,
        "rounds": args.rounds, "default_backend": default, "cold_compile": not args.warm_cache}
    for size in args.sizes.split(","):
        chunk = max(1, round(CHUNK[size] * args.scale))
        # a first run's compile: inductor's on-disk cache starts empty (and is deleted)
        with contextlib.nullcontext() if args.warm_cache else fresh_cache():
            rates, compile_s = compare(SIZES[size], data, chunk, args.rounds, args.device,
                                       backends)
        for name, rate in rates.items():
            out[f"sac_{size}_{name}_updates_per_s"] = round(rate, 1)
        for name in backends:
            out[f"ratio_{name}_vs_sb3_{size}"] = round(rates[name] / rates["sb3"], 3)
        if "compiled" in rates and "autograd" in rates:
            out[f"ratio_compiled_vs_autograd_{size}"] = round(
                rates["compiled"] / rates["autograd"], 3)
        if compile_s is not None:
            out[f"compile_s_{size}"] = round(compile_s, 1)
    out.update({k: round(v) for k, v in replay_rates(rng).items()})
    out["policy_act_batch1_us"] = round(policy_act_us(rng), 1)
    out["loadavg_1min"] = os.getloadavg()[0]  # other work on a shared machine
    print(json.dumps(out))


if __name__ == "__main__":
    main()
