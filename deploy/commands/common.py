"""Options the role commands share (defined in :mod:`deploy.runtime.cli_args`)."""

from deploy.runtime.cli_args import (
    add_config_arguments, add_role_arguments, add_zenoh_arguments, config_from_args,
)
from recorder.reader import damage_exit_code

role_config = config_from_args

__all__ = ["add_config_arguments", "add_role_arguments", "add_zenoh_arguments",
           "config_from_args", "damage_exit_code", "role_config"]
