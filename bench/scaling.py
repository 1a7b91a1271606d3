"""Whole-system scaling: env steps/s of ``zenav up`` with 1, 2 and 4 laser actors.

Each point is a real ``zenav up`` run (router, learner, N actor processes, no recorder)
with learner updates decoupled from data (``learner.max_behind = 0`` and
``actors.max_in_flight = 0``: nobody waits for anybody; ``utd_ratio`` high so the learner
updates all the time), so the figure is what the actors sustain while the learner
ingests and trains beside them. Steps/s is the sum of the actors' own acting rates
(start-up excluded); the learner's updates/s is its mean over the run.

    python bench/scaling.py [--actors 1 2 4] [--steps-per-actor 4000] [--plot scaling.png]

Prints one JSON object; ``ratio_2_actors_to_1`` is how close 2 actors come to 2x
(2.0 = perfect) on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

DECOUPLED = ["learner.max_behind=0", "actors.max_in_flight=0", "learner.utd_ratio=1000",
             "learner.warmup_steps=500", "env.world=env2"]


def run_point(n: int, steps_per_actor: int, workdir: Path) -> dict:
    out = workdir / f"summary-{n}.json"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--obs", "laser", "--actors", str(n),
           "--steps", str(n * steps_per_actor), "--run-dir", str(workdir / f"run-{n}"),
           "--no-record", "--quiet", "--json", str(out)]
    for s in DECOUPLED:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise SystemExit(f"zenav up with {n} actors failed:\n{proc.stdout[-3000:]}"
                         f"{proc.stderr[-3000:]}")
    return json.loads(out.read_text())


def plot(points: dict[int, dict], path: str) -> None:
    import matplotlib  # lazy: only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: only when plotting

    ns = sorted(points)
    rates = [points[n]["acting_env_steps_per_s"] for n in ns]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(ns, rates, "o-", label="zenav up (measured)")
    ax.plot(ns, [rates[0] * n for n in ns], "--", color="grey", label="linear from 1 actor")
    ax.axvline(os.cpu_count() or 1, color="red", alpha=0.3, label=f"{os.cpu_count()} cores")
    ax.set_xlabel("laser actors")
    ax.set_ylabel("env steps / s (whole system)")
    ax.set_xticks(ns)
    ax.legend()
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(ns, [points[n]["learner_updates_per_s"] for n in ns], "s:", color="tab:green")
    ax2.set_ylabel("learner updates / s", color="tab:green")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--steps-per-actor", type=int, default=4000)
    ap.add_argument("--plot", default="", help="write the scaling plot here (PNG)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="zenav-scaling-") as tmp:
        points = {n: run_point(n, args.steps_per_actor, Path(tmp)) for n in args.actors}
    for n, p in points.items():
        if p["transitions_lost"] or p["transitions_received"] != p["transitions_sent"]:
            raise SystemExit(f"{n} actors: transitions lost: {p}")
    if args.plot:
        plot(points, args.plot)
    result = {"cores": os.cpu_count(), "steps_per_actor": args.steps_per_actor}
    for n, p in points.items():
        result[f"actors_{n}_env_steps_per_s"] = round(p["acting_env_steps_per_s"], 1)
        result[f"actors_{n}_learner_updates_per_s"] = round(p["learner_updates_per_s"], 1)
        result[f"actors_{n}_transitions_lost"] = p["transitions_lost"]
    base = points[min(points)]["acting_env_steps_per_s"]
    for n in points:
        if n != min(points):
            result[f"ratio_{n}_actors_to_1"] = round(points[n]["acting_env_steps_per_s"] / base, 3)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
