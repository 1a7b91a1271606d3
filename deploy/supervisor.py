"""Child-process supervision for ``zenav up`` and ``zenav actors``: spawn roles, notice
deaths, restart or stop.

Every child is started with the ``spawn`` start method (never fork a process that
may have opened a Zenoh session) and is stopped with SIGTERM first, so it can flush,
checkpoint and close its session, then SIGKILL after a grace period.

A restartable child that dies is started again: at once if it had run for
:data:`STABLE_S` seconds, else after a back-off that doubles from :data:`BACKOFF_S` up
to :data:`MAX_BACKOFF_S` (a child that cannot start must not spin). It is given up
after ``max_restarts`` quick deaths in a row. Each start is logged with the pid
(``<name> started (pid N)``), which is how scripts find a role's process.

A child that cannot start for a configuration reason (:func:`deploy.errors.config_problem`:
a bad key, a missing world file) logs that in one line and exits with
:data:`deploy.errors.EX_CONFIG`; it is never restarted (it would fail the same way) and
is reported at once as failed for good.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

from deploy.errors import EX_CONFIG, config_problem

log = logging.getLogger("zenav.up")

_CTX = mp.get_context("spawn")

STABLE_S = 30.0
"""A child that ran this long before dying is restarted at once, its streak forgotten."""
BACKOFF_S = 0.5
MAX_BACKOFF_S = 10.0


@dataclass
class Child:
    """One supervised role process."""

    name: str
    target: Callable[..., Any]
    args: tuple
    restart: bool = False
    process: mp.process.BaseProcess | None = None
    restarts: int = 0  # restarts so far (all of them)
    quick_deaths: int = 0  # deaths in a row within STABLE_S of a start
    exit_codes: list[int] = field(default_factory=list)
    started_at: float = 0.0  # time.monotonic() of the last start
    restart_at: float | None = None  # a restart is due then
    starts: dict[int, float] = field(default_factory=dict)  # pid -> its started_at
    restart_args: Callable[[], tuple] | None = None  # the args of each restart

    def start(self) -> None:
        self.process = _CTX.Process(target=_run_child, args=(self.name, self.target,
                                                             self.args),
                                    name=self.name, daemon=False)
        self.process.start()
        self.started_at, self.restart_at = time.monotonic(), None
        self.starts[self.process.pid] = self.started_at
        log.info("%s started (pid %d)", self.name, self.process.pid)

    def start_again(self) -> None:
        """Start again, with ``restart_args()`` if given (e.g. what is left to do)."""
        self.restarts += 1
        if self.restart_args is not None:
            self.args = self.restart_args()
        self.start()

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None


class Supervisor:
    """Starts children, polls them, restarts the restartable ones, stops them all."""

    def __init__(self, max_restarts: int = 20) -> None:
        self.children: list[Child] = []
        self.max_restarts = max_restarts

    def add(self, name: str, target: Callable[..., Any], *args: Any,
            restart: bool = False, restart_args: Callable[[], tuple] | None = None
            ) -> Child:
        """Start ``target(*args)`` as child ``name``; a restart (``restart``) calls
        ``target(*restart_args())`` when that is given."""
        child = Child(name, target, args, restart, restart_args=restart_args)
        child.start()
        self.children.append(child)
        return child

    def child(self, name: str) -> Child:
        """The child called ``name`` (KeyError if there is none)."""
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(f"no child called {name!r}")

    def poll(self) -> list[Child]:
        """Check every child once. A child that exited 0 has finished. Schedules the
        restart of restartable children that failed, starts those that are due, and
        returns the children that failed for good (not restartable, or out of restarts).
        A child waiting for its restart has ``process`` None and a non-zero last exit
        code."""
        dead_for_good: list[Child] = []
        now = time.monotonic()
        for child in self.children:
            if child.restart_at is not None and child.restart and now >= child.restart_at:
                child.start_again()
                continue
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
            if code == EX_CONFIG:
                log.error("%s cannot start: configuration error (exit code %d); not "
                          "restarting it", child.name, code)
                dead_for_good.append(child)
                continue
            ran_s = now - child.started_at
            child.quick_deaths = 0 if ran_s >= STABLE_S else child.quick_deaths + 1
            if child.restart and child.quick_deaths <= self.max_restarts:
                delay = 0.0 if not child.quick_deaths else min(
                    MAX_BACKOFF_S, BACKOFF_S * 2 ** (child.quick_deaths - 1))
                child.restart_at = now + delay
                log.warning("%s exited with code %s after %.1f s; restarting in %.1f s "
                            "(restart %d)", child.name, _describe_exit(code), ran_s, delay,
                            child.restarts + 1)
                if delay == 0.0:
                    child.start_again()
            else:
                log.error("%s exited with code %s", child.name, _describe_exit(code))
                dead_for_good.append(child)
        return dead_for_good

    def stop(self, names: list[str] | None = None, grace_s: float = 20.0) -> None:
        """SIGTERM the chosen children (all by default), wait, SIGKILL stragglers."""
        chosen = [c for c in self.children if names is None or c.name in names]
        for child in chosen:
            child.restart, child.restart_at = False, None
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

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _run_child(name: str, target: Callable[..., Any], args: tuple) -> None:
    """Spawn target of every child: ``target(*args)``; a configuration error becomes one
    logged line and exit code EX_CONFIG instead of a traceback and a restart."""
    try:
        target(*args)
    except Exception as exc:
        problem = config_problem(exc)
        if problem is None:
            raise
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
        log.error("%s: configuration error: %s", name, problem)
        sys.exit(EX_CONFIG)


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"{code} ({signal.Signals(-code).name})"
        except ValueError:
            return str(code)
    return str(code)
