"""Options every role's command shares (defined in :mod:`protocol.cli_args`)."""

from protocol.cli_args import add_role_arguments
from protocol.cli_args import config_from_args as role_config

__all__ = ["add_role_arguments", "role_config"]
