"""Argument helpers shared by the ``zenav record / replay / inspect / plot`` modules."""

from __future__ import annotations

import argparse
import json

from protocol.config import RunConfig, load_config
from protocol.mcap_log.reader import ReadReport


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set section.key=value`` (dest ``overrides``):
    the same flags as ``deploy.cli.add_config_arguments``, which protocol may not import."""
    parser.add_argument("--config", metavar="FILE", help="run configuration (TOML)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one config key (repeatable)")


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """``--connect ENDPOINT`` (repeatable) and ``--listen ENDPOINT`` (repeatable)."""
    parser.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                        help="zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 "
                             "(repeatable; replaces zenoh.connect)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                        help="endpoint this process listens on (repeatable)")


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run configuration of ``--config`` / ``--set``, with ``--connect`` applied."""
    overrides = list(args.overrides)
    if getattr(args, "connect", None):
        overrides.append(f"zenoh.connect={json.dumps(args.connect)}")
    return load_config(args.config, overrides)


def damage_exit_code(report: ReadReport, strict: bool) -> int:
    """0, or 1 when the file is damaged and ``strict`` is set or nothing could be read."""
    if report.damaged and (strict or report.messages == 0):
        return 1
    return 0
