"""Options every role's command shares: the run config and where to find the router."""

from __future__ import annotations

import argparse

from deploy.cli import add_config_arguments
from protocol.config import RunConfig, load_config


def add_role_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config``, ``--set`` and repeatable ``--connect ENDPOINT`` / ``--listen``."""
    add_config_arguments(parser)
    parser.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 "
                             "(repeatable; zenoh.connect)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                        help="Zenoh endpoint to listen on (repeatable; zenoh.listen)")


def role_config(args: argparse.Namespace) -> RunConfig:
    """The run config with ``--connect`` / ``--listen`` applied on top of ``--set``."""
    cfg = load_config(args.config, args.overrides)
    if args.connect:
        cfg.zenoh.connect = list(args.connect)
    if args.listen:
        cfg.zenoh.listen = list(args.listen)
    return cfg
