"""Pick a run's best checkpoint on validation routes, never on the evaluation offices.

    python bench/select_checkpoint.py CKPT_OR_DIR_OR_RUN_DIR... [--runs 6] [--jobs 1]
        [--world rooms|offices] [--top K --more-runs M] [--json FILE] [--export FILE.npz]

Every checkpoint (``.pt`` files, or every ``ckpt-*.pt`` in the folders given; policy
files ``.npz`` too) is driven
with ``zenav eval --world rooms --runs N``: N routes of 6 destinations in new random
office layouts (``actors.layouts.room_route``), the same N for every checkpoint.
``--world offices`` drives routes built like the evaluation offices instead (three
rooms, every leg blocked and a short detour), held out like ``rooms``: for camera
policies with the depth network in the loop, whose ``rooms`` scores did not predict
the offices. ``--top K --more-runs M`` is a second stage: the K best are driven on M
more routes (seeds N..N+M-1) and ranked on all N + M, so a lucky few routes do not
decide. The
score is the mean of finished destinations (ties: fewer collisions, then shorter time).
SAC's deterministic policy moves a lot between checkpoints on unseen worlds, so picking
on held-out validation routes is worth its few minutes. Prints a table and one JSON
object; ``--export`` writes the winner as an exported policy (``.npz``). ``--jobs N``
validates N checkpoints at once (each ``zenav eval`` is its own process with its own
loopback router, so they do not see each other): worth it with the depth network in
the loop, which takes minutes per checkpoint on one core.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from actors.evaluate import VALIDATION_WORLDS
from deploy.commands.eval import load_policy
from learner.checkpoint import checkpoint_dir


def checkpoints(paths: list[Path]) -> list[Path]:
    found: list[Path] = []

    for p in paths:
        if p.is_dir() and checkpoint_dir(p).is_dir():  # a run folder
            p = checkpoint_dir(p)
        found += sorted(p.glob("ckpt-*.pt")) if p.is_dir() else [p]
    if not found:
        raise SystemExit(f"select_checkpoint: no checkpoints in {', '.join(map(str, paths))}")
    return sorted(set(found), key=lambda p: p.name)


def validate(ckpt: Path, runs: int, extra: list[str], world: str = "rooms",
             seed: int = 0) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "val.json"
        proc = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "eval", "--policy", str(ckpt), "--world",
             world, "--runs", str(runs), "--seed", str(seed), "--json", str(out), *extra],
            check=False, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"select_checkpoint: zenav eval failed on {ckpt}:\n"
                             f"{proc.stdout[-1500:]}{proc.stderr[-1500:]}")
        return json.loads(out.read_text())


def score(report: dict) -> tuple[float, int, float]:
    collisions = sum(r["outcome"].startswith("collision") for r in report["runs"])
    return (report["finished_destinations_mean"], -collisions, -report["travel_time_s_mean"])


def merged(first: dict, more: dict) -> dict:
    """One report of both validations of a checkpoint (their runs one after the other)."""
    runs = first["runs"] + more["runs"]
    return {**first, "runs": runs, "n_runs": len(runs),
            "all_finished_runs": first["all_finished_runs"] + more["all_finished_runs"],
            **{k: (first[k] * first["n_runs"] + more[k] * more["n_runs"]) / len(runs)
               for k in ("finished_destinations_mean", "travel_time_s_mean",
                         "min_clearance_m_mean")}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path, help="checkpoints or folders of them")
    ap.add_argument("--runs", type=int, default=6, help="validation routes per checkpoint")
    ap.add_argument("--jobs", type=int, default=1, help="checkpoints validated at once")
    ap.add_argument("--world", choices=VALIDATION_WORLDS, default="rooms",
                    help="validation routes: rooms (training-like) or offices (like eval1/2)")
    ap.add_argument("--top", type=int, default=0,
                    help="second stage: validate the K best on --more-runs more routes")
    ap.add_argument("--more-runs", type=int, default=0, help="routes of the second stage")
    ap.add_argument("--json", metavar="FILE", help="also write the result here")
    ap.add_argument("--export", metavar="FILE.npz", help="write the best as a policy file")
    ap.add_argument("--eval-arg", action="append", default=[],
                    help="extra argument for zenav eval (repeatable), e.g. --eval-arg=--depth")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.jobs < 1:
        ap.error("--runs and --jobs must be at least 1")
    if args.top < 0 or args.more_runs < 0 or bool(args.top) != bool(args.more_runs):
        ap.error("--top K and --more-runs M go together, both at least 1")

    def row(ckpt: Path, report: dict) -> dict:
        s = score(report)
        r = {"checkpoint": str(ckpt), "updates": report["policy_version"],
             "routes": report["n_runs"],
             "finished_destinations_mean": report["finished_destinations_mean"],
             "all_finished_runs": report["all_finished_runs"], "collisions": -s[1],
             "travel_time_s_mean": report["travel_time_s_mean"],
             "min_clearance_m_mean": report["min_clearance_m_mean"], "score": s}
        print(f"{ckpt.name}: {r['finished_destinations_mean']:.2f} destinations, "
              f"{r['all_finished_runs']}/{r['routes']} all done, {r['collisions']} collisions, "
              f"closest {r['min_clearance_m_mean']:.3f} m (mean of runs)",
              file=sys.stderr, flush=True)  # as each finishes: validation takes minutes
        return r

    def stage(ckpts: list[Path], runs: int, seed: int,
              before: dict[Path, dict] | None = None) -> dict[Path, dict]:
        """Validation reports of ``ckpts`` on ``runs`` routes from ``seed`` (merged with
        their ``before`` reports), and their rows."""
        def one(c: Path) -> tuple[dict, dict]:
            rep = validate(c, runs, args.eval_arg, args.world, seed)
            rep = merged(before[c], rep) if before else rep
            return rep, row(c, rep)

        with ThreadPoolExecutor(args.jobs) as pool:  # threads: each waits on a child process
            return dict(zip(ckpts, pool.map(one, ckpts)))

    first = stage(checkpoints(args.paths), args.runs, 0)
    rows = [r for _, r in first.values()]
    result = {"runs_per_checkpoint": args.runs, "checkpoints": rows}
    if args.top:
        top = sorted(first, key=lambda c: first[c][1]["score"], reverse=True)[:args.top]
        print(f"second stage: the {len(top)} best on {args.more_runs} more routes",
              file=sys.stderr, flush=True)
        second = stage(top, args.more_runs, args.runs, {c: first[c][0] for c in top})
        rows = [r for _, r in second.values()]
        result["second_stage"] = rows
    best = max(rows, key=lambda r: r["score"])
    result.update(best=best["checkpoint"],
                  best_finished_destinations_mean=best["finished_destinations_mean"])
    if args.export:
        # zenav eval's own loader: whatever it validated (checkpoint or policy file)
        policy, _ = load_policy(best["checkpoint"])
        policy.save(args.export)
        result["exported"] = args.export
    text = json.dumps(result, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
