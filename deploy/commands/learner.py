"""``zenav learner``: the learner alone (replay buffer + SAC / DDPG), for deployments
where actors run elsewhere. Resumes from the newest checkpoint in ``--run-dir``."""

from __future__ import annotations

import argparse

from deploy.commands.common import add_role_arguments, role_config
from deploy.runtime.config import set_key
from learner.process import run_learner
from recorder.reader import load_transitions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_role_arguments(parser)
    parser.add_argument("--run-dir", help="checkpoints go (and are resumed from) here "
                                          "(run.run_dir)")
    parser.add_argument("--warm-start", metavar="FILE.mcap",
                        help="fill the replay buffer from a recorded log first "
                             "(learner.warm_start)")


def run(args: argparse.Namespace) -> int:
    cfg = role_config(args)
    if args.run_dir:
        set_key(cfg, "run.run_dir", args.run_dir, "--run-dir")
    if args.warm_start:
        set_key(cfg, "learner.warm_start", args.warm_start, "--warm-start")
    run_learner(cfg.to_toml(), cfg.run.run_dir, handle_sigint=True,
                load_transitions=load_transitions)
    return 0
