"""Argument helpers of the ``zenav record / replay / inspect / plot`` modules."""

from __future__ import annotations

from protocol.cli_args import add_config_arguments, add_zenoh_arguments, config_from_args
from protocol.mcap_log.reader import ReadReport

__all__ = ["add_config_arguments", "add_zenoh_arguments", "config_from_args",
           "damage_exit_code"]


def damage_exit_code(report: ReadReport, strict: bool) -> int:
    """0, or 1 when the file is damaged and ``strict`` is set or nothing could be read."""
    if report.damaged and (strict or report.messages == 0):
        return 1
    return 0
