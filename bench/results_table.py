"""RESULTS.md's tables from a results folder written by ``bench/reproduce.sh``.

    python bench/results_table.py results/          # markdown on stdout
    python bench/results_table.py results/ --json   # the same figures as one JSON object

Reads ``<folder>/<policy>/{summary.json,eval-eval1.json,eval-eval2.json,
eval-eval2-long.json,eval-rooms.json,command.txt}``
for each trained policy, ``<folder>/depth-eval.json`` and ``<folder>/bench-*.json``
(each the output of a benchmark; its last JSON object is used). Missing pieces are
shown as "-", so a partial run still gives a table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

# Tran & Ly, Tables I and II (5 runs each; the Env-1 rows give destinations only).
# Baseline = laser input, proposal = camera input (monodepth2 pseudo-laser).
PAPER = {
    "eval1": [("paper: baseline (laser) + Env-1", 2, None, None, None),
              ("paper: proposal (camera) + Env-1", 1, None, None, None),
              ("paper: baseline (laser) + Env-2", 6, 7621.67, 132, 17.50),
              ("paper: proposal (camera) + Env-2", 6, 7538.65, 106, 17.08)],
    "eval2": [("paper: baseline (laser) + Env-1", 1, None, None, None),
              ("paper: proposal (camera) + Env-1", 1, None, None, None),
              ("paper: baseline (laser) + Env-2", 6, 10548.76, 194, 24.05),
              ("paper: proposal (camera) + Env-2", 6, 10591.78, 157, 25.99)],
    "eval2-long": [],  # zenav's harder variant of scenario 2: not in the paper
}
SCENARIOS = ("eval1", "eval2", "eval2-long", "rooms")
# (camera policy, laser policy of the same recipe) compared on time and distance
CAMERA_LASER_PAIRS = [("camera-env2", "laser-env2"), ("camera-env2-sector", "laser-env2-sector"),
                      ("camera-env2-dagger", "laser-env2-sector")]
PAPER_MIN_PER_10K = 45.0
# Shipped policies first, in the paper's order; other run folders follow by name.
ORDER = ["laser-env1", "laser-env1-sector", "laser-env1-paper", "camera-env1", "laser-env2",
         "laser-env2-sector", "camera-env2", "camera-env2-sector", "camera-env2-dagger",
         "laser-env2-ddpg"]


def _load(path: Path) -> dict[str, Any] | None:
    """A JSON file, or the last JSON object in a benchmark's output; None if absent."""
    if not path.exists():
        return None
    text = path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        start = text.rfind("\n{")
        return json.loads(text[start + 1:]) if start >= 0 else None


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "-"
    return f"{v:,.{digits}f}" if isinstance(v, float) else str(v)


def _label(run: Path, summary: dict[str, Any] | None) -> str:
    """'camera SAC + Env-2 + random layouts 0.75', from the run's summary and config."""
    if not summary:
        return run.name
    conf = (tomllib.loads((run / "config.toml").read_text())
            if (run / "config.toml").exists() else {})
    env, algo = conf.get("env", {}), conf.get(summary["algo"], {})
    extra = ""
    if env.get("random_layouts", 0.0):
        extra += f" + random layouts {env['random_layouts']:g}"
    # what differs from the paper's sensor, for the sensor the policy uses
    if summary["obs"] == "laser" and env.get("laser_rays_per_beam", 1) > 1:
        extra += f" + {env['laser_rays_per_beam']} rays per beam"
    if summary["obs"] == "camera":
        if env.get("camera_columns_per_beam", 1) > 1:
            extra += f" + {env['camera_columns_per_beam']} columns per beam"
        if env.get("camera_memory_s", 0.0):
            extra += f" + {env['camera_memory_s']:g} s scan memory"
        if env.get("depth_backend") == "raycast":
            extra += " + trained on ray-cast camera ranges"
    if env.get("c_r", 500.0) != 500.0:
        extra += f" + c_r {env['c_r']:g}"
    if algo.get("gamma", 0.99) != 0.99:
        extra += f" + discount {algo['gamma']:g}"
    world = summary["world"].replace("env", "Env-")
    # zenav distill's policies: a SAC camera policy, taught by a SAC laser policy
    method = "SAC + DAgger" if summary["algo"] == "dagger" else summary["algo"].upper()
    return f"{summary['obs']} {method} + {world}{extra}"


def collect(folder: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"policies": {}}
    runs = [p for p in folder.iterdir() if p.is_dir() and (p / "summary.json").exists()]
    runs.sort(key=lambda p: (ORDER.index(p.name) if p.name in ORDER else len(ORDER), p.name))
    for run in runs:
        summary = _load(run / "summary.json")
        out["policies"][run.name] = {
            "label": _label(run, summary), "summary": summary,
            **{s: _load(run / f"eval-{s}.json") for s in SCENARIOS},
            "command": (run / "command.txt").read_text().strip()
            if (run / "command.txt").exists() else None}
    out["depth"] = _load(folder / "depth-eval.json")
    out["bench"] = {p.stem.removeprefix("bench-"): _load(p) for p in sorted(folder.glob("bench-*.json"))}
    return out


def scenario_table(data: dict[str, Any], scenario: str) -> str:
    rows = [("| method | finished destinations (mean over runs) | runs with all 6 | final return "
            "| traveling time (s) | traveling distance (m) |"), "|---|---|---|---|---|---|"]
    for label, fin, ret, t, d in PAPER[scenario]:
        rows.append(f"| {label} | {fin} | - | {_fmt(ret, 2)} | {_fmt(t, 0)} | {_fmt(d, 2)} |")
    for name, entry in data["policies"].items():
        ev = entry.get(scenario)
        if ev is None:
            continue
        rows.append(f"| zenav `{name}`: {entry['label']} | {ev['finished_destinations_mean']:.1f} "
                    f"| {ev['all_finished_runs']} / {ev['n_runs']} | {ev['final_return_mean']:,.2f} "
                    f"| {ev['travel_time_s_mean']:.1f} | {ev['travel_distance_m_mean']:.2f} |")
    return "\n".join(rows)


def validation_table(data: dict[str, Any]) -> str:
    rows = ["| policy | finished destinations (mean) | runs with all 6 | collisions | time-outs |",
            "|---|---|---|---|---|"]
    for name, entry in data["policies"].items():
        ev = entry.get("rooms")
        if ev is None:
            continue
        outcomes = [r["outcome"] for r in ev["runs"]]
        rows.append(f"| `{name}` | {ev['finished_destinations_mean']:.2f} | "
                    f"{ev['all_finished_runs']} / {ev['n_runs']} | "
                    f"{sum(o.startswith('collision') for o in outcomes)} | "
                    f"{sum(o.startswith('time-out') for o in outcomes)} |")
    return "\n".join(rows)


def camera_vs_laser(data: dict[str, Any]) -> str:
    rows = ["| camera policy / laser policy | scenario | camera / laser time "
            "| camera / laser distance |", "|---|---|---|---|"]
    pols = data["policies"]
    for camera, laser in CAMERA_LASER_PAIRS:
        for scenario in ("eval1", "eval2"):
            cam = pols.get(camera, {}).get(scenario)
            las = pols.get(laser, {}).get(scenario)
            if not (cam and las):
                continue
            pair = f"`{camera}` / `{laser}` | {scenario}"
            if min(cam["all_finished_runs"] - cam["n_runs"],
                   las["all_finished_runs"] - las["n_runs"]) < 0:
                # time and distance until a failure compare nothing: only finished routes
                rows.append(f"| {pair} | n/a: not every run finished | n/a |")
            else:
                rows.append(f"| {pair} | {cam['travel_time_s_mean'] / las['travel_time_s_mean']:.2f} "
                            f"| {cam['travel_distance_m_mean'] / las['travel_distance_m_mean']:.2f} |")
    return "\n".join(rows)


def training_table(data: dict[str, Any]) -> str:
    rows = [("| policy | command | env steps | updates | wall clock (s) | min per 10k steps "
            "| paper min per 10k | transitions lost |"), "|---|---|---|---|---|---|---|---|"]
    for name, entry in data["policies"].items():
        s = entry.get("summary")
        if not s:
            continue
        per10k = s["wall_s"] / 60 / max(s["env_steps"], 1) * 10_000
        cmd = entry["command"] or "-"
        rows.append(f"| `{name}` | `{cmd}` | {s['env_steps']:,} | {s['updates']:,} "
                    f"| {s['wall_s']:,.0f} | {per10k:.1f} | {PAPER_MIN_PER_10K:.0f} "
                    f"| {s['transitions_lost']} |")
    return "\n".join(rows)


def depth_table(data: dict[str, Any]) -> str:
    d = data.get("depth")
    if not d:
        return "(no depth-eval.json)"
    keys = ("mae_m", "abs_rel", "frac_within_10pct", "n_frames")
    return ("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys) + "\n| "
            + " | ".join(_fmt(d.get(k), 3) for k in keys) + " |")


def bench_table(data: dict[str, Any]) -> str:
    rows = ["| benchmark | figure | value |", "|---|---|---|"]
    for bench, result in data["bench"].items():
        for k, v in (result or {}).items():
            if k.startswith("ratio_") or k.endswith("_per_s"):
                rows.append(f"| {bench} | {k} | {_fmt(v, 2) if isinstance(v, float) else v} |")
    return "\n".join(rows)


def markdown(data: dict[str, Any]) -> str:
    return "\n\n".join([
        "### Scenario 1 (eval1)", scenario_table(data, "eval1"),
        "### Scenario 2 (eval2)", scenario_table(data, "eval2"),
        ("### zenav's harder scenario 2 (eval2-long: doors far from the straight legs, "
         "shortest route 30.5 m)"), scenario_table(data, "eval2-long"),
        ("### Validation: routes of 6 destinations in new random office layouts "
        "(`zenav eval --world rooms`)"), validation_table(data),
        "### Camera against laser (Env-2 policies)", camera_vs_laser(data),
        "### Training", training_table(data),
        "### Depth network on the evaluation worlds", depth_table(data),
        "### Benchmarks", bench_table(data)]) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="results folder of bench/reproduce.sh")
    ap.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    args = ap.parse_args(argv)
    if not args.folder.is_dir():
        print(f"results_table: {args.folder} is not a folder", file=sys.stderr)
        return 2
    data = collect(args.folder)
    print(json.dumps(data, indent=2) if args.json else markdown(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
