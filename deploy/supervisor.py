"""Child-process supervision for ``zenav up``: spawn roles, notice deaths, restart or stop.

Every child is started with the ``spawn`` start method (never fork a process that
may have opened a Zenoh session) and is stopped with SIGTERM first, so it can flush,
checkpoint and close its session, then SIGKILL after a grace period.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Callable

log = logging.getLogger("zenav.up")

_CTX = mp.get_context("spawn")


@dataclass
class Child:
    """One supervised role process."""

    name: str
    target: Callable[..., Any]
    args: tuple
    restart: bool = False
    process: mp.process.BaseProcess | None = None
    restarts: int = 0
    exit_codes: list[int] = field(default_factory=list)

    def start(self) -> None:
        self.process = _CTX.Process(target=self.target, args=self.args, name=self.name,
                                    daemon=False)
        self.process.start()

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()


class Supervisor:
    """Starts children, polls them, restarts the restartable ones, stops them all."""

    def __init__(self, max_restarts: int = 20) -> None:
        self.children: list[Child] = []
        self.max_restarts = max_restarts

    def add(self, name: str, target: Callable[..., Any], *args: Any,
            restart: bool = False) -> Child:
        child = Child(name, target, args, restart)
        child.start()
        self.children.append(child)
        return child

    def poll(self) -> list[Child]:
        """Check every child once. A child that exited 0 has finished. Restarts
        restartable children that failed and returns the children that failed for good
        (not restartable, or out of restarts)."""
        dead_for_good: list[Child] = []
        for child in self.children:
            proc = child.process
            if proc is None or proc.is_alive() or proc.exitcode is None:
                continue
            code = proc.exitcode
            child.exit_codes.append(code)
            proc.close()
            child.process = None
            if code == 0:
                log.info("%s finished", child.name)
                continue
            if child.restart and child.restarts < self.max_restarts:
                child.restarts += 1
                log.warning("%s exited with code %s; restarting (restart %d)",
                            child.name, _describe_exit(code), child.restarts)
                child.start()
            else:
                log.error("%s exited with code %s", child.name, _describe_exit(code))
                dead_for_good.append(child)
        return dead_for_good

    def stop(self, names: list[str] | None = None, grace_s: float = 20.0) -> None:
        """SIGTERM the chosen children (all by default), wait, SIGKILL stragglers."""
        chosen = [c for c in self.children if names is None or c.name in names]
        for child in chosen:
            child.restart = False
            if child.alive:
                os.kill(child.process.pid, signal.SIGTERM)  # type: ignore[union-attr]
        deadline = time.monotonic() + grace_s
        for child in chosen:
            if child.process is None:
                continue
            child.process.join(max(0.0, deadline - time.monotonic()))
            if child.process.is_alive():
                log.warning("%s did not stop within %.0f s; killing it", child.name, grace_s)
                child.process.kill()
                child.process.join(5.0)
            if child.process.exitcode is not None:
                child.exit_codes.append(child.process.exitcode)
            child.process.close()
            child.process = None

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"{code} ({signal.Signals(-code).name})"
        except ValueError:
            return str(code)
    return str(code)
