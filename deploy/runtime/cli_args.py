"""Command-line options every zenav process shares: the run configuration
(``--config FILE``, repeatable ``--set section.key=value``) and where its Zenoh session
goes (repeatable ``--connect ENDPOINT`` / ``--listen ENDPOINT``)."""

from __future__ import annotations

import argparse

from deploy.runtime.config import RunConfig, load_config, set_key


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set section.key=value`` (dest ``overrides``)."""
    parser.add_argument("--config", metavar="FILE", help="run configuration (TOML)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one config key (repeatable)")


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Repeatable ``--connect ENDPOINT`` and ``--listen ENDPOINT``."""
    parser.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 "
                             "(repeatable; replaces zenoh.connect)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                        help="Zenoh endpoint to listen on (repeatable; replaces zenoh.listen)")


def add_role_arguments(parser: argparse.ArgumentParser) -> None:
    """Both of the above: what a role's command (learner, actors, depth, ...) takes."""
    add_config_arguments(parser)
    add_zenoh_arguments(parser)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run config of ``--config`` / ``--set`` with ``--connect`` / ``--listen`` on top
    (validated like ``zenoh.connect`` / ``zenoh.listen``: a ConfigError names the flag)."""
    cfg = load_config(args.config, args.overrides)
    for flag in ("connect", "listen"):
        if getattr(args, flag, None):
            set_key(cfg, f"zenoh.{flag}", list(getattr(args, flag)), f"--{flag}")
    return cfg
