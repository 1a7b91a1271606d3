"""Ship a trained run as a named policy: ``actors/policies/<name>.{npz,json}`` plus its
learning curve ``<name>-curve.png`` (and ``<name>-curve-1.png``, ... for the earlier
parts of a resumed run); ``zenav eval --policy <name>`` then finds it.

    python bench/ship_policy.py RUN_DIR NAME [--note TEXT]

RUN_DIR is a ``zenav up`` run folder after ``bench/reproduce.sh`` evaluated it
(``policy.npz``, ``summary.json``, ``command.txt``, ``curve.png``, ``eval-*.json``). The
policy file carries its own spec (sensor, action mapping, lineage). The JSON record keeps
how it was made (command, steps, updates, wall clock, lost transitions, machine), its
evaluation summary and ``reference_run``: the first eval1 run's exact figures, which
``tests/test_shipped_policies.py`` drives again and compares.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
from pathlib import Path

POLICIES = Path(__file__).resolve().parent.parent / "actors" / "policies"
EVAL_KEYS = ("finished_destinations_mean", "all_finished_runs", "final_return_mean",
             "travel_time_s_mean", "travel_distance_m_mean", "n_runs")


def record(run: Path, name: str, note: str) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    cmd = run / "command.txt"
    rec = {"name": name, "obs": summary["obs"], "algo": summary["algo"],
           "world": summary["world"],
           "command": cmd.read_text().strip() if cmd.exists() else None,
           "env_steps": summary["env_steps"], "updates": summary["updates"],
           "wall_s": round(summary["wall_s"], 1), "actors": summary["actors"],
           "transitions_lost": summary["transitions_lost"],
           "machine": f"{os.cpu_count()}-core {platform.machine()} CPU, no GPU",
           "eval": {}}
    for ev in sorted(run.glob("eval-*.json")):
        data = json.loads(ev.read_text())
        rec["eval"][ev.stem.removeprefix("eval-")] = {k: data[k] for k in EVAL_KEYS}
        if ev.stem == "eval-eval1":
            rec["reference_run"] = reference_run(name, data["runs"][0])
    if note:
        rec["note"] = note
    return rec


def reference_run(name: str, run: dict) -> dict:
    """One evaluation run's figures as ``tests/test_shipped_policies.py`` reads them: run
    i of an evaluation from seed 0 is the single run of ``--seed i --runs 1``."""
    return {"world": "eval1", "seed": run["seed"],
            "command": f"zenav eval --policy {name} --world eval1 --runs 1 --seed {run['seed']}",
            "run": run}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="zenav up run folder")
    ap.add_argument("name", help="policy name, e.g. laser-env2")
    ap.add_argument("--note", default="", help="free text stored in the record")
    args = ap.parse_args(argv)
    for needed in ("policy.npz", "summary.json"):
        if not (args.run / needed).exists():
            print(f"ship_policy: {args.run / needed} is missing", file=sys.stderr)
            return 2
    rec = record(args.run, args.name, args.note)
    shutil.copyfile(args.run / "policy.npz", POLICIES / f"{args.name}.npz")
    for curve in sorted(args.run.glob("curve*.png")):  # curve-1.png: a resumed run's first part
        shutil.copyfile(curve, POLICIES / f"{args.name}-{curve.name}")
    (POLICIES / f"{args.name}.json").write_text(json.dumps(rec, indent=2) + "\n")
    print(json.dumps(rec, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
