"""``zenav distill``: teach a camera policy to drive like a laser policy (DAgger).

    zenav distill --teacher laser-env2-sector --student camera-env2-sector \\
        --world env2 --set randomisation.random_layouts=0.75 --out runs/distill

The student starts from ``--student`` (a camera policy; the sensor and action mapping
of its file are used, except keys given with ``--set``) and sees the depth network's
pseudo-laser, run in each worker process; the teacher's laser must be the one this
configures (its labels are its actions on that laser). Every round
writes ``OUT/round-K.npz``, appends its statistics to ``OUT/distill.json`` (drawn in
``OUT/distill.png``) and updates ``OUT/summary.json`` (as ``zenav up`` does); the last
round is also ``OUT/policy.npz``, ready for ``zenav eval``. See
:mod:`deploy.distill` for the algorithm.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from deploy.commands.eval import load_policy
from deploy.distill import DistillSettings, check_teacher, distill
from deploy.runtime.cli_args import add_config_arguments
from deploy.runtime.config import keys_set, load_config
from deploy.runtime.policy_spec import apply_policy_spec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DistillSettings()
    parser.add_argument("--teacher", required=True,
                        help="laser policy to imitate: file, shipped name, checkpoint or run")
    parser.add_argument("--student", required=True,
                        help="camera policy to start from (its spec is used)")
    parser.add_argument("--world", default="env2", help="training world (default env2)")
    parser.add_argument("--out", required=True, help="folder for the rounds' policies")
    parser.add_argument("--depth", choices=("service", "oracle", "raycast"), default="service",
                        help="the student's ranges: the depth network (in each worker), "
                        "ground-truth depth, or ray-cast camera beams")
    parser.add_argument("--iterations", type=int, default=d.iterations, help="DAgger rounds")
    parser.add_argument("--steps", type=int, default=d.steps,
                        help="env steps collected per round (all workers)")
    parser.add_argument("--beta", type=float, default=d.beta,
                        help="chance the teacher drives a step in round 0 (halved per round)")
    parser.add_argument("--action-noise", type=float, default=d.action_noise,
                        help="std of the noise added to the driven action")
    parser.add_argument("--epochs", type=int, default=d.epochs, help="refit passes per round")
    parser.add_argument("--lr", type=float, default=d.lr, help="refit Adam learning rate")
    parser.add_argument("--jobs", type=int, default=d.jobs, help="collecting processes")
    parser.add_argument("--seed", type=int, default=d.seed)
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    for name in ("iterations", "steps", "epochs", "jobs"):
        if getattr(args, name) < 1:
            raise SystemExit(f"zenav distill: --{name} must be >= 1, got {getattr(args, name)}")
    if not 0.0 <= args.beta <= 1.0:
        raise SystemExit(f"zenav distill: --beta must be in [0, 1], got {args.beta}")
    teacher, teacher_path = load_policy(args.teacher)
    student, student_path = load_policy(args.student)
    cfg = load_config(args.config, args.overrides)
    apply_policy_spec(cfg, student, keys_set(args.overrides))
    cfg.env.obs, cfg.env.world, cfg.camera.depth_backend = "camera", args.world, args.depth
    try:
        check_teacher(teacher, student, cfg)
    except ValueError as exc:
        raise SystemExit(f"zenav distill: {exc}") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = DistillSettings(iterations=args.iterations, steps=args.steps, beta=args.beta,
                               action_noise=args.action_noise, epochs=args.epochs,
                               lr=args.lr, jobs=args.jobs, seed=args.seed)
    (out / "config.toml").write_text(cfg.to_toml())
    print(f"distilling {teacher_path.name} (laser) into {student_path.name} (camera, "
          f"{args.depth} depth) on {args.world}: {args.iterations} rounds of "
          f"{args.steps} steps", flush=True)

    started = time.monotonic()

    def on_round(stats: dict, policy) -> None:
        policy.save(out / f"round-{stats['round']}.npz")
        policy.save(out / "policy.npz")
        record = {"teacher": str(args.teacher), "student": str(args.student),
                  "world": args.world, "depth": args.depth, "rounds": settings.history}
        (out / "distill.json").write_text(json.dumps(record, indent=2))
        plot_rounds(settings.history, out / "distill.png")
        # the fields of zenav up's summary.json that bench/ship_policy.py records
        summary = {"obs": "camera", "algo": "dagger", "world": args.world,
                   "env_steps": stats["samples"],
                   "updates": sum(r["minibatches"] for r in settings.history),
                   "wall_s": time.monotonic() - started, "actors": args.jobs,
                   "transitions_lost": 0}
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(f"round {stats['round']}: beta {stats['beta']:.3f}, {stats['samples']} "
              f"samples, action mse {stats['mse_before']:.4f} -> {stats['mse_after']:.4f}, "
              f"events {stats['events']}", flush=True)

    distill(teacher, student, cfg, settings, on_round=on_round,
            lineage=f"DAgger from {_name(args.teacher)} into {_name(args.student)}")
    print(f"wrote {out / 'policy.npz'}: zenav eval --policy {out / 'policy.npz'} "
          "--world eval1", flush=True)
    return 0


def _name(policy: str) -> str:
    """A policy argument as the lineage names it: a shipped name as is, a file or run
    folder by its name (no machine's absolute path in a policy file)."""
    return Path(policy).name


def plot_rounds(rounds: list[dict], path: Path) -> None:
    """The student's action error against the teacher per round (before and after its
    refit), and how the rounds' training episodes ended."""
    import matplotlib  # lazy: only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: only when plotting

    k = [r["round"] for r in rounds]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    ax.plot(k, [r["mse_before"] for r in rounds], "o-",
            label="before the refit (last round's student)")
    ax.plot(k, [r["mse_after"] for r in rounds], "s-", label="after the refit")
    ax.set(xlabel="round", ylabel="action MSE against the teacher, all states so far",
           ylim=(0, None))
    ax.legend()
    for event in sorted({e for r in rounds for e in r["events"]}):
        bx.plot(k, [r["events"].get(event, 0) for r in rounds], "o-", label=event)
    bx.set(xlabel="round", ylabel="training episode events")
    bx.legend()
    fig.suptitle("zenav distill: DAgger rounds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
