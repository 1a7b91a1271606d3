"""What a zenav process does with an error the user can fix: one line naming the
problem, and an exit code that says "configuration", not "crash".

:data:`EX_CONFIG` (78, ``sysexits.h``) is the exit code of a process that cannot start
for a configuration reason: a bad key, a missing world or Zenoh config file. Restarting
it would fail the same way, so the supervisor of ``zenav up`` / ``zenav actors`` does
not restart it, and the systemd units say ``RestartPreventExitStatus=78``.
"""

from __future__ import annotations

import sys

from deploy.runtime.config import ConfigError

EX_CONFIG = 78


def config_problem(exc: BaseException) -> str | None:
    """The one-line message of a configuration error (a :class:`ConfigError`, or a
    scenario file's ScenarioError), None for anything else (a bug: its traceback)."""
    if isinstance(exc, ConfigError):
        return str(exc)
    # Looked up, not imported: a ScenarioError exists only once the actors' scenario
    # reader was imported, and the command line must not pay for importing it.
    scenario = sys.modules.get("actors.scenario")
    if scenario is not None and isinstance(exc, scenario.ScenarioError):
        return str(exc)
    return None
