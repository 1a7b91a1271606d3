"""DAgger distillation: a camera policy learns to act as a laser policy would.

The teacher is a trained laser policy (it sees the simulator's exact laser). The student
sees only what the camera gives it (the depth network's pseudo-laser plus the scan
memory) and is trained by regression onto the teacher's actions, on the states the
*student* visits (DAgger, Ross et al. 2011): each iteration drives the current student
in the training world, lets the teacher act instead with probability ``beta`` (halved
every iteration), labels every visited state with the teacher's action on the laser the
robot would have seen there, adds those pairs to the dataset and refits the student.
That labels the states a camera policy reaches by its own mistakes, which plain
behaviour cloning on the teacher's own paths never sees.

Both policies share the observation layout (10 ranges, goal distance and bearing, last
action; ``actors.env.NavEnv``), so the teacher's label for a student state is the
teacher's action on the same observation with the ranges replaced by the laser's: the
world's laser as the run configuration sets it, which must be the teacher's (its spec),
as must the action mapping (:func:`check_teacher`). Every round's student carries the
configuration's spec and the lineage ``DAgger from <teacher> into <student>``.

Readable top to bottom: :func:`collect` (one worker's rollouts), :func:`fit` (the
regression), :func:`distill` (the loop).
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from actors.env import NavEnv
from deploy.runtime.config import RunConfig
from deploy.runtime.policy_spec import spec_from_config, spec_settings
from depth_service.monodepth2_io import load_configured_model
from depth_service.pseudo_laser import PseudoLaser
from protocol.policy import ExportedPolicy


@dataclass
class DistillSettings:
    """Knobs of :func:`distill`.

    Attributes:
        iterations: DAgger rounds (collect, then refit).
        steps: env steps collected per round, over all workers.
        beta: probability that the teacher drives a step in round 0; halved each round.
        action_noise: std of the Gaussian noise added to the driven action (in [-1, 1]
            units) so that the data covers recoveries from small errors.
        epochs: passes over the aggregated dataset per refit.
        batch: regression minibatch.
        lr: Adam learning rate of the refit.
        jobs: worker processes (spawned) that collect in parallel.
        seed: seeds the workers' envs and noise, and the refit's shuffling.
        history: filled by :func:`distill`, one statistics dict per round.
    """

    iterations: int = 8
    steps: int = 8000
    beta: float = 0.5
    action_noise: float = 0.1
    epochs: int = 8
    batch: int = 256
    lr: float = 3e-4
    jobs: int = 2
    seed: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)


class LocalDepth:
    """The depth network in this process (``actors.sensors.DepthBackend``): the same
    pseudo-laser the depth service computes, without a router, for one env."""

    def __init__(self, cfg: RunConfig) -> None:
        self.laser = PseudoLaser.from_config(load_configured_model(cfg.depth), cfg)

    def ranges(self, rgb: np.ndarray, depth_gt: np.ndarray | None = None) -> np.ndarray:
        return self.laser(rgb)


def teacher_observation(env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``obs`` with its ranges replaced by the laser's at the robot's pose (what a
    laser policy would see in the student's place)."""
    n = env.cfg.env.n_beams
    out = obs.copy()
    out[:n] = env.world.scan(rng) / env.cfg.laser.range_max_m
    return out


def collect(job: dict[str, Any]) -> dict[str, Any]:
    """One worker's rollouts: ``job["steps"]`` env steps driven by the student (the
    teacher with probability ``beta``), each labelled with the teacher's action.

    Returns ``obs`` float32 (N, obs_dim) student observations, ``target`` float32
    (N, act_dim) teacher actions, and the ``events`` counts (arrivals, collisions, time-outs).
    """
    torch.set_num_threads(1)
    cfg: RunConfig = job["config"]
    student = ExportedPolicy.from_arrays(*job["student"])
    teacher = ExportedPolicy.from_arrays(*job["teacher"])
    # "service" here means the depth network, run in this process
    depth = cfg.camera.depth_backend
    env = NavEnv(world=cfg.env.world, obs="camera", config=cfg,
                 depth_backend=LocalDepth(cfg) if depth == "service" else depth)
    rng = np.random.default_rng(job["seed"])
    obs_rows, targets = [], []
    events: Counter[str] = Counter()
    obs, _ = env.reset(seed=job["seed"])
    try:
        for _ in range(job["steps"]):
            target = teacher.act(teacher_observation(env, obs, rng))
            obs_rows.append(obs)
            targets.append(target)
            a = target if rng.random() < job["beta"] else student.act(obs)
            if job["action_noise"] > 0.0:
                a = np.clip(a + rng.normal(0.0, job["action_noise"], a.shape), -1.0, 1.0)
            obs, _, terminated, truncated, info = env.step(a)
            if info["event"] != "none":
                events[info["event"]] += 1
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    return {"obs": np.asarray(obs_rows, np.float32), "target": np.asarray(targets, np.float32),
            "events": events}


class _Actor(torch.nn.Module):
    """The exported policy's MLP in torch (same names), deterministic head only: plain
    autograd for a regression (``learner.networks``' actors back-propagate their trunk by
    hand, for SAC's update)."""

    def __init__(self, policy: ExportedPolicy) -> None:
        super().__init__()
        self.template = policy
        self.params = torch.nn.ParameterDict({
            k.replace(".", "_"): torch.nn.Parameter(torch.from_numpy(v.copy()))
            for k, v in policy.weights.items()})
        self.act_fn = {"relu": torch.relu, "elu": torch.nn.functional.elu,
                       "tanh": torch.tanh}[policy.activation]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.params
        for i in range(len(self.template.hidden)):
            x = self.act_fn(x @ p[f"hidden_{i}_weight"].T + p[f"hidden_{i}_bias"])
        return torch.tanh(x @ p["mu_weight"].T + p["mu_bias"])

    def export(self, version: int) -> ExportedPolicy:
        weights = {k: self.params[k.replace(".", "_")].detach().numpy().copy()
                   for k in self.template.weights}
        meta = {**self.template.meta(), "version": version}
        return ExportedPolicy.from_arrays(weights, meta)


def fit(student: ExportedPolicy, obs: np.ndarray, target: np.ndarray, settings: DistillSettings,
        rng: np.random.Generator) -> tuple[ExportedPolicy, float]:
    """Refit ``student`` to ``target`` actions by mean squared error; returns the new
    policy and the last epoch's mean loss."""
    net = _Actor(student)
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr)
    x, y = torch.from_numpy(obs), torch.from_numpy(target)
    loss_mean = math.nan
    for _ in range(settings.epochs):
        order = torch.from_numpy(rng.permutation(len(x)))
        total = 0.0
        for start in range(0, len(x), settings.batch):
            idx = order[start:start + settings.batch]
            loss = torch.mean((net(x[idx]) - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        loss_mean = total / len(x)
    return net.export(student.version + 1), loss_mean


def check_teacher(teacher: ExportedPolicy, student: ExportedPolicy, config: RunConfig) -> None:
    """ValueError unless ``teacher`` can label ``student``'s states in the run ``config``
    sets up: the same observation and action sizes, and a laser teacher whose laser
    (beams, field of view, rays, range limits) and action mapping are the configured ones."""
    if teacher.obs_dim != student.obs_dim or teacher.act_dim != student.act_dim:
        raise ValueError(f"teacher ({teacher.obs_dim} obs, {teacher.act_dim} actions) and "
                         f"student ({student.obs_dim}, {student.act_dim}) differ in shape")
    if teacher.observation is None or teacher.action is None:
        raise ValueError("the teacher has no observation / action spec (a zenav-policy/1 "
                         "policy); zenav upgrade-policy writes one")
    if teacher.observation.source != "laser":
        raise ValueError(f"the teacher is a {teacher.observation.source} policy; its "
                         "labels are actions on the laser, so it must be a laser policy")
    laser = _shared(spec_settings(teacher.observation, teacher.action))
    configured = _shared(spec_settings(*spec_from_config(config)))
    differ = [f"{k}: teacher {v!r}, run {configured[k]!r}" for k, v in laser.items()
              if configured[k] != v]
    if differ:
        raise ValueError("the teacher's laser or action mapping is not the run's (the "
                         "student's spec and --set): " + "; ".join(differ))


def _shared(settings: dict[str, Any]) -> dict[str, Any]:
    """The settings a teacher and its camera student must share: all but the source and
    the camera."""
    return {k: v for k, v in settings.items() if k != "env.obs" and not k.startswith("camera.")}


def distill(teacher: ExportedPolicy, student: ExportedPolicy, config: RunConfig,
            settings: DistillSettings,
            on_round: Callable[[dict[str, Any], ExportedPolicy], None] | None = None,
            lineage: str = "") -> ExportedPolicy:
    """Run DAgger; returns the final student. ``config`` is the student's camera run
    configuration (its world, random layouts and sensor); ``on_round(stats, student)``
    is called after every refit (progress, checkpoints). ``stats``: ``round``, ``beta``,
    ``samples`` (aggregated so far), ``events`` (this round's arrivals, collisions,
    time-outs), ``mse_before`` (the last round's student on every state so far),
    ``mse_after`` (the refit's last epoch) and ``minibatches``. The rounds' students
    carry ``config``'s spec and ``lineage`` (default: ``DAgger from <the teacher's
    lineage>``). ValueError from :func:`check_teacher`."""
    check_teacher(teacher, student, config)
    student = student.with_spec(*spec_from_config(config),
                                lineage=lineage or f"DAgger from {teacher.lineage}")
    rng = np.random.default_rng(settings.seed)
    obs_all, target_all = [], []
    ctx = mp.get_context("spawn")
    with ctx.Pool(settings.jobs) as pool:
        for it in range(settings.iterations):
            beta = settings.beta * 0.5 ** it
            per_job = math.ceil(settings.steps / settings.jobs)
            jobs = [{"config": config, "student": student.to_arrays(),
                     "teacher": teacher.to_arrays(), "steps": per_job, "beta": beta,
                     "action_noise": settings.action_noise,
                     "seed": settings.seed * 1000 + it * settings.jobs + j}
                    for j in range(settings.jobs)]
            parts = pool.map(collect, jobs)
            events: Counter[str] = Counter()
            for part in parts:
                obs_all.append(part["obs"])
                target_all.append(part["target"])
                events.update(part["events"])
            obs, target = np.concatenate(obs_all), np.concatenate(target_all)
            before = float(np.mean((student.act(obs) - target) ** 2))
            student, loss = fit(student, obs, target, settings, rng)
            stats = {"round": it, "beta": beta, "samples": len(obs), "events": dict(events),
                     "mse_before": before, "mse_after": loss,
                     "minibatches": settings.epochs * math.ceil(len(obs) / settings.batch)}
            settings.history.append(stats)
            if on_round is not None:
                on_round(stats, student)
    return student
