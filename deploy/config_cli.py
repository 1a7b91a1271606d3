"""``zenav config``: print the default configuration, or the effective one."""

from __future__ import annotations

import argparse

from deploy.runtime.cli_args import add_config_arguments
from deploy.runtime.config import describe, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--effective", action="store_true",
                        help="print the configuration after --config / --set, not the defaults")


def run(args: argparse.Namespace) -> int:
    if args.effective:
        print(load_config(args.config, args.overrides).to_toml())
    else:
        print(describe())
    return 0
