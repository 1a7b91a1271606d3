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
    cfg = load_config(args.config, args.overrides)  # a bad --config / --set fails here too
    print(cfg.to_toml() if args.effective else describe())
    return 0
