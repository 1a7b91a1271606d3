"""zenav's contract between processes: run configuration, messages and their codec,
key expressions, Zenoh session configuration, MCAP record / replay.

Depends on no other zenav package.
"""

from protocol.config import ConfigError, RunConfig, load_config

__all__ = ["ConfigError", "RunConfig", "load_config"]
