"""Evaluation as in the paper: drive an evaluation world's destinations in order.

One run = reset, then act deterministically with the policy until the last destination
is reached, a collision, or the route's time limit. Per run: finished destinations,
final return (sum of rewards), travelling time (simulated seconds), travelling distance
(metres), the closest approach of the body to an obstacle (metres) and the outcome
(``done``, ``collision at destination k``, ``time-out at destination k``), plus the path
for the plot. Runs differ by seed: the seed drives the laser noise
(``laser.noise_std_m``, 1 cm unless set) and the start jitter
(``randomisation.start_jitter_m``, 5 cm unless set).

``world = "rooms"`` is validation: run i drives a route of 6 destinations in a new random
office-like layout (:func:`actors.layouts.room_route`, seeded by VALIDATION_SEED and
seed + i), drawn from the training distribution but never trained on. Use it to compare
checkpoints without touching the evaluation offices. ``world = "offices"`` is validation
built like the offices themselves: three rooms, every leg 1.5-4.5 m with its straight
line blocked and a detour of at most 1.4 times it (``room_route(offices=True)``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from actors.env import NavEnv
from actors.layouts import room_route
from actors.robot import body_outline
from actors.route_planner import shortest_route_m
from actors.scenario_reader import load_scenario
from actors.world_cli import draw_map
from deploy.runtime.config import RunConfig
from protocol.policy import ExportedPolicy, PolicyError

SHIPPED = Path(__file__).parent / "policies"
"""Shipped policies: ``actors/policies/<name>.npz`` (+ ``<name>.json``, how it was made)."""

EVAL_NOISE_STD_M = 0.01  # laser noise of the evaluation runs (1 cm, LDS-01 class)
EVAL_START_JITTER_M = 0.05  # start position jitter between runs
VALIDATION_WORLDS = ("rooms", "offices")  # a new random layout per run
VALIDATION_SEED = 20261213  # keeps validation layouts apart from the actors' training draws


def shipped_policies() -> list[str]:
    return sorted(p.stem for p in SHIPPED.glob("*.npz"))


def resolve_policy(policy: str | Path) -> Path:
    """A policy file path, or the name of a shipped policy (``laser-env2``, ...)."""
    p = Path(policy)
    if p.suffix == ".npz" and p.exists():
        return p
    shipped = SHIPPED / f"{policy}.npz"
    if shipped.exists():
        return shipped
    raise PolicyError(f"policy {str(policy)!r}: no such file and no shipped policy of that "
                      f"name (shipped: {', '.join(shipped_policies()) or 'none'})")


@dataclass
class RunResult:
    """One evaluation run."""

    seed: int
    finished_destinations: int
    destinations: int
    final_return: float
    travel_time_s: float
    travel_distance_m: float
    outcome: str
    # closest approach of the body's outline (robot.body_outline) to an obstacle or wall
    # over the whole path, m; 0 = touching: the margin a policy keeps
    min_clearance_m: float
    path: list[tuple[float, float]] = field(repr=False)

    @property
    def all_finished(self) -> bool:
        return self.finished_destinations == self.destinations


def run_once(env, policy: ExportedPolicy, seed: int) -> RunResult:
    """Drive one run of ``env`` (a NavEnv on an evaluation world) with ``policy``."""
    obs, info = env.reset(seed=seed)
    destinations = len(env.scenario.route.destinations)
    path, yaws = [tuple(info["position"])], [info["yaw"]]
    total = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs, deterministic=True))
        total += reward
        path.append(tuple(info["position"]))
        yaws.append(info["yaw"])
        if terminated or truncated:
            break
    done = info["goals_reached"]
    if done >= destinations:
        outcome = "done"
    elif info["event"] == "collision":
        outcome = f"collision at destination {done + 1}"
    else:
        outcome = f"time-out at destination {done + 1}"
    return RunResult(seed=seed, finished_destinations=done, destinations=destinations,
                     final_return=total, travel_time_s=info["sim_time_s"],
                     travel_distance_m=info["travelled_m"], outcome=outcome,
                     min_clearance_m=body_clearance(env.scenario, path, yaws),
                     path=path)


def body_clearance(scenario, path: list[tuple[float, float]], yaws: list[float]) -> float:
    """Closest approach (m) of the body's outline to the scenario's obstacles over the
    poses ``path`` (x, y in m) and ``yaws`` (rad)."""
    xy = np.asarray(path, dtype=np.float64)
    return float(scenario.clearance(body_outline(xy[:, 0], xy[:, 1], yaws)).min())


def evaluate(policy: ExportedPolicy, world: str, runs: int, cfg: RunConfig,
             depth_backend: Any = None, seed: int = 0, progress: bool = False
             ) -> tuple[dict[str, Any], list[RunResult]]:
    """``runs`` runs of ``policy`` on ``world`` (``"rooms"`` or ``"offices"``: a new
    validation layout per run, :func:`validation_route`); returns the JSON report and
    the runs."""
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")

    def make_env(w: Any) -> NavEnv:
        return NavEnv(world=w, obs=cfg.env.obs, config=cfg, depth_backend=depth_backend)

    fixed = None if world in VALIDATION_WORLDS else make_env(world)
    try:
        if fixed is not None and not fixed.scenario.is_evaluation:
            raise ValueError(f"world {world!r} has no destination route; evaluation needs "
                             f"an evaluation world (eval1, eval2 or a file with [route])")
        results = []
        for i in range(runs):
            env = fixed if fixed is not None else make_env(validation_route(seed + i, world))
            try:
                if policy.obs_dim != env.observation_space.shape[0]:
                    raise PolicyError(f"policy expects {policy.obs_dim} observations, the "
                                      f"env gives {env.observation_space.shape[0]}")
                results.append(run_once(env, policy, seed + i))
            finally:
                if env is not fixed:
                    env.close()
            if progress:
                _print_run(results[-1], i, runs)
    finally:
        if fixed is not None:
            fixed.close()
    return report(results, world, policy, cfg), results


def _print_run(r: RunResult, i: int, runs: int) -> None:
    print(f"run {i + 1}/{runs}: {r.finished_destinations}/{r.destinations} "
          f"destinations, return {r.final_return:.1f}, {r.travel_time_s:.1f} s, "
          f"{r.travel_distance_m:.2f} m, closest {r.min_clearance_m:.2f} m, {r.outcome}",
          flush=True)


def validation_route(seed: int, world: str = "rooms"):
    """The validation scenario of run seed ``seed`` on ``world`` (one of
    VALIDATION_WORLDS)."""
    if world not in VALIDATION_WORLDS:
        raise ValueError(f"{world!r} is not a validation world ({', '.join(VALIDATION_WORLDS)})")
    offices = world == "offices"
    return room_route(np.random.default_rng([VALIDATION_SEED + offices, seed]),
                      name=f"{world}-route", offices=offices)


def report(results: list[RunResult], world: str, policy: ExportedPolicy,
           cfg: RunConfig) -> dict[str, Any]:
    def mean(key: str) -> float:
        return float(np.mean([getattr(r, key) for r in results]))

    shortest = None  # the grid planner's route (a fixed world only)
    if world not in VALIDATION_WORLDS:
        shortest = float(sum(shortest_route_m(load_scenario(world))))
    return {
        "world": world, "obs": cfg.env.obs, "algo": policy.algo,
        "lineage": policy.lineage, "policy_version": policy.version,
        "config_hash": policy.config_hash,
        "runs": [{k: v for k, v in asdict(r).items() if k != "path"} for r in results],
        "n_runs": len(results),
        "finished_destinations_mean": mean("finished_destinations"),
        "all_finished_runs": sum(r.all_finished for r in results),
        "final_return_mean": mean("final_return"),
        "travel_time_s_mean": mean("travel_time_s"),
        "travel_distance_m_mean": mean("travel_distance_m"),
        "min_clearance_m_mean": mean("min_clearance_m"),
        "shortest_route_m": shortest,
        "seeds": "run i uses seed + i: laser noise "
                 f"{cfg.laser.noise_std_m} m and start jitter {cfg.randomisation.start_jitter_m} m",
    }


def plot_runs(results: list[RunResult], world: str, out: str | Path, title: str = "") -> None:
    """Top-down map with each run's path (one colour per run), collisions marked."""
    import matplotlib  # lazy: only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: only when plotting


    colours = plt.cm.tab10(np.arange(len(results)) % 10)
    if world in VALIDATION_WORLDS:  # one layout per run: a grid of maps
        cols = min(len(results), 4)
        rows = -(-len(results) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
        for ax in axes.ravel()[len(results):]:
            ax.set_visible(False)
        panels = [(ax, validation_route(r.seed, world), [r], [c])
                  for ax, r, c in zip(axes.ravel(), results, colours)]
        fig.suptitle(title or f"{world}: {len(results)} validation routes")
    else:
        fig, ax = plt.subplots(figsize=(7, 6))
        panels = [(ax, load_scenario(world), results, colours)]
        ax.set_title(title or f"{world}: {len(results)} runs")
    for ax, scn, rs, cs in panels:
        draw_map(ax, scn)
        for r, c in zip(rs, cs):
            xy = np.asarray(r.path)
            ax.plot(xy[:, 0], xy[:, 1], color=c, lw=1.4,
                    label=f"run {r.seed}: {r.finished_destinations}/{r.destinations}, {r.outcome}")
            if r.outcome.startswith("collision"):
                ax.plot(*xy[-1], marker="X", color="red", ms=12, mec="black")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=8, ncol=1)
    fig.tight_layout()
    fig.savefig(out, dpi=110, bbox_inches="tight")  # the legend below the map
    plt.close(fig)


def eval_config(cfg: RunConfig) -> RunConfig:
    """The evaluation settings on top of a run config: sensor noise and start jitter
    (so runs differ by seed) unless the config already sets them."""
    if cfg.laser.noise_std_m == 0.0:
        cfg.laser.noise_std_m = EVAL_NOISE_STD_M
    if cfg.randomisation.start_jitter_m == 0.0:
        cfg.randomisation.start_jitter_m = EVAL_START_JITTER_M
    return cfg


__all__ = [
    "RunResult",
    "eval_config",
    "evaluate",
    "plot_runs",
    "report",
    "resolve_policy",
    "run_once",
    "shipped_policies",
]
