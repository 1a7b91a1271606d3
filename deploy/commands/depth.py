"""``zenav depth [--device cuda] [--weights FILE_OR_FOLDER]``: the depth service alone,
for deployments where it runs on its own (GPU) machine. It serves
``zenav/<run>/depth/infer`` for every camera-mode actor until Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse

from deploy.commands.common import add_role_arguments, role_config
from deploy.runtime.config import apply_table
from depth_service.service import run_depth_service


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_role_arguments(parser)
    parser.add_argument("--device", choices=("cpu", "cuda"), help="torch device (depth.device)")
    parser.add_argument("--weights", metavar="FILE_OR_FOLDER",
                        help="zenav checkpoint or monodepth2 folder (depth.weights; default: "
                             "the shipped checkpoint)")
    parser.add_argument("--max-batch", type=int, help="frames per forward pass (depth.max_batch)")
    parser.add_argument("--threads", type=int, help="torch threads (depth.threads)")


def run(args: argparse.Namespace) -> int:
    cfg = role_config(args)
    table = {"device": args.device, "weights": args.weights, "max_batch": args.max_batch,
             "threads": args.threads}
    apply_table(cfg, {"depth": {k: v for k, v in table.items() if v is not None}},
                "zenav depth flags")
    run_depth_service(cfg.to_toml(), handle_sigint=True)
    return 0
