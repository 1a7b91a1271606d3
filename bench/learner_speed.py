"""Gradient updates/s of zenav's SAC vs Stable-Baselines3's SAC, plus replay rates.

Both learners get the same network sizes (256x256 and 512x512x512), batch 128,
observation / action sizes 14 / 2 (the paper's MDP), the same torch thread count and
a replay buffer filled with the same random transitions. After a warm-up they
alternate in short chunks of updates (minibatch sampling included for both), so load
from other work on a shared machine hits both alike; a rate is total updates / total
time. Also: replay insert / sample rates and the batch-1 numpy policy latency.
Prints one JSON object.

    python bench/learner_speed.py               # CPU, 1 torch thread, both sizes
    python bench/learner_speed.py --threads 2 --rounds 40 --sizes 256
"""

from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium as gym
import numpy as np
import torch

from learner.replay import ReplayBuffer
from learner.sac import SAC
from deploy.runtime.config import SACSection
from protocol.policy import ExportedPolicy

OBS_DIM, ACT_DIM, BATCH, FILL = 14, 2, 128, 20_000
SIZES = {"256": [256, 256], "512": [512, 512, 512]}
CHUNK = {"256": 25, "512": 6}  # updates per timed chunk: 0.1-0.2 s each


def random_transitions(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"obs": rng.standard_normal((n, OBS_DIM), dtype=np.float32),
            "action": rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
            "reward": rng.standard_normal(n, dtype=np.float32),
            "next_obs": rng.standard_normal((n, OBS_DIM), dtype=np.float32),
            "terminated": rng.random(n) < 0.05}


class ZenavLearner:
    """zenav SAC on its replay buffer; a step is ``sample_torch`` + ``update``."""

    def __init__(self, hidden: list[int], data: dict[str, np.ndarray], device: str) -> None:
        self.buffer = ReplayBuffer(FILL, OBS_DIM, ACT_DIM, seed=0)
        self.buffer.add_batch(**data, actor_id=0, policy_version=0)
        self.agent = SAC(OBS_DIM, ACT_DIM, SACSection(hidden=hidden), device)
        self.device = device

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
            device: str) -> tuple[float, float]:
    """Updates/s of zenav and SB3: total updates / total time over ``rounds`` rounds in
    which the two alternate in chunks of ``chunk`` updates (a fraction of a second), so
    load changes on a shared machine hit both alike."""
    learners = {"zenav": ZenavLearner(hidden, data, device),
                "sb3": SB3Learner(hidden, data, device)}
    for learner in learners.values():
        learner.run(max(10, 2 * chunk))  # warm-up: allocations, lazy init, caches
    seconds = dict.fromkeys(learners, 0.0)
    for _ in range(rounds):
        for name, learner in learners.items():
            t0 = time.perf_counter()
            learner.run(chunk)
            seconds[name] += time.perf_counter() - t0
    return rounds * chunk / seconds["zenav"], rounds * chunk / seconds["sb3"]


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
    ap.add_argument("--threads", type=int, default=1, help="torch threads for both learners")
    ap.add_argument("--rounds", type=int, default=24, help="alternating timed rounds per size")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply the chunk sizes")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--sizes", default="256,512", help="comma list of: 256, 512")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    data = random_transitions(FILL, rng)
    out: dict[str, float | int | str] = {"threads": args.threads, "batch_size": BATCH,
                                         "device": args.device, "rounds": args.rounds}
    for size in args.sizes.split(","):
        chunk = max(1, round(CHUNK[size] * args.scale))
        zen, sb3 = compare(SIZES[size], data, chunk, args.rounds, args.device)
        out[f"zenav_sac_{size}_updates_per_s"] = round(zen, 1)
        out[f"sb3_sac_{size}_updates_per_s"] = round(sb3, 1)
        out[f"ratio_sac_{size}_zenav_to_sb3"] = round(zen / sb3, 3)
    out.update({k: round(v) for k, v in replay_rates(rng).items()})
    out["policy_act_batch1_us"] = round(policy_act_us(rng), 1)
    out["loadavg_1min"] = os.getloadavg()[0]  # other work on a shared machine
    print(json.dumps(out))


if __name__ == "__main__":
    main()
