"""What ``zenav up`` counts from the ``metrics/**`` and ``episodes/**`` it hears, and how
it tells its own actors' reports from forged or malformed ones.

A metrics message is a claim: anything on the bus can put ``metrics/actor-0`` (without
access control). So the launcher never *ends* a run on summed claims (each actor process
stops itself after its share of ``--steps``, counted in that process), and it counts a
claim only when it checks out (:meth:`RunTotals.on_actor`):

1. the values have the types and ranges of an actor's (:func:`check_actor_values`);
2. the component is one of the actors this launcher started (``actor-<id>``);
3. its ``pid`` is one this launcher started for that actor;
4. per process, counters never go back (a restart is a new pid, counted on its own);
5. ``env_steps`` is within what that process can have done: at most its share of
   ``--steps`` and :data:`MAX_ENV_STEPS_PER_S` since it started.

Everything else is counted by reason (``summary.json``'s ``metrics_ignored``) and
dropped. The learner's metrics get checks 1 and 3. A forger who reads an actor's pid
off the bus can still pass a plausible claim; it then moves the display, the summary
and the share a restarted actor is given, never the actors' own stop.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from protocol.codec import INT64_MAX
from protocol.messages import NO_POLICY

log = logging.getLogger("zenav.up")

MAX_ENV_STEPS_PER_S = 50_000
"""Env steps per second no actor process reaches: raw PyBullet does about 4,200 with the
laser here (RESULTS.md), so 12x that is room for faster machines, not for forgeries."""
STEP_SLACK = 1024
"""Steps allowed above the rate bound (start-up jitter of the two clocks)."""

ACTOR_COUNTS = ("env_steps", "transitions_sent", "batches_sent", "episodes",
                "goals_reached", "collisions", "timeouts", "weights_received")
"""Counters an actor publishes that only grow within one process, and must be ints >= 0."""
ACTOR_RATES = ("env_steps_per_s", "throttled_s")
"""Non-negative finite floats of an actor's metrics."""
LEARNER_COUNTS = ("updates", "buffer_size", "weight_versions", "transitions_received",
                  "transitions_rejected", "transitions_lost", "sequence_gaps",
                  "owed_updates", "owed_updates_max")
LEARNER_RATES = ("updates_per_s", "updates_per_s_mean", "owed_updates_mean")

def _count(values: dict[str, Any], key: str) -> str | None:
    v = values.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= INT64_MAX:
        return f"{key} = {v!r} is not a count"
    return None


def _rate(values: dict[str, Any], key: str) -> str | None:
    v = values.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
        return f"{key} = {v!r} is not a non-negative number"
    return None


def check_actor_values(values: dict[str, Any]) -> str | None:
    """What is wrong with an actor's metrics values (``metrics/actor-<id>``), None if
    nothing: its counters are ints >= 0, its rates finite floats >= 0, ``pid`` a
    positive int, ``policy_version`` an int >= NO_POLICY, and they agree with each
    other (no more sent, episodes or goals than steps, no more collisions than
    episodes)."""
    if (problem := _fields(values, ACTOR_COUNTS, ACTOR_RATES)) is not None:
        return problem
    v = values.get("policy_version")
    if isinstance(v, bool) or not isinstance(v, int) or not NO_POLICY <= v <= INT64_MAX:
        return f"policy_version = {v!r} is not a version"
    steps = values["env_steps"]
    for key in ("transitions_sent", "episodes", "goals_reached"):
        if values[key] > steps:
            return f"{key} {values[key]} > env_steps {steps}"
    if values["collisions"] > values["episodes"]:
        return f"collisions {values['collisions']} > episodes {values['episodes']}"
    return None


def check_learner_values(values: dict[str, Any]) -> str | None:
    """What is wrong with the learner's metrics values, None if nothing (the keys the
    launcher shows or summarises; counters ints >= 0, rates finite floats >= 0)."""
    return _fields(values, LEARNER_COUNTS, LEARNER_RATES)


def _fields(values: dict[str, Any], counts: tuple[str, ...], rates: tuple[str, ...]
            ) -> str | None:
    """The first counter (or ``pid``) or rate of ``values`` that is wrong, None if none."""
    for key in counts + ("pid",):
        if (problem := _count(values, key)) is not None:
            return problem
    for key in rates:
        if (problem := _rate(values, key)) is not None:
            return problem
    return None


@dataclass
class RunTotals:
    """What the launcher hears on ``metrics/**`` and ``episodes/**`` (Zenoh threads),
    checked against what it started: ``actor_ids``, the pids of each (``pids(name)``,
    ``started_at(pid)``) and each process's ``share`` of ``--steps`` (None: no limit)."""

    actor_ids: frozenset[int] = frozenset()
    share: int | None = None
    pids: Any = None  # Callable[[str], dict[int, float]]: child name -> {pid: started}
    actors: dict[int, dict[str, Any]] = field(default_factory=dict)  # newest accepted
    processes: dict[tuple[int, int], dict[str, Any]] = field(default_factory=dict)
    learner: dict[str, Any] = field(default_factory=dict)
    episodes: int = 0
    arrivals: int = 0  # episodes with at least one goal reached
    recent_returns: list[float] = field(default_factory=list)
    ignored: Counter = field(default_factory=Counter)  # reason -> messages ignored
    lock: threading.Lock = field(default_factory=threading.Lock)

    def ignore(self, reason: str, what: str, detail: str) -> None:
        """Count (and now and then log) one message ignored for ``reason``."""
        with self.lock:
            self.ignored[reason] += 1
            n = sum(self.ignored.values())
        if n <= 5 or n % 1000 == 0:
            log.warning("ignored %s (%s, %d ignored so far): %s", what, reason, n, detail)

    def _started(self, name: str) -> dict[int, float]:
        """``{pid: time.monotonic() at its start}`` of child ``name``'s processes."""
        return dict(self.pids(name)) if self.pids is not None else {}

    def on_metrics(self, component: str, values: dict[str, Any]) -> None:
        """One decoded Metrics message: the learner's, one of our actors', or ignored."""
        if component == "learner":
            self.on_learner(values)
        elif component.startswith("actor-") and component[6:].isdigit():
            self.on_actor(int(component[6:]), values)
        elif component != "depth":
            self.ignore("foreign", f"metrics/{component}", "not a role of this run")

    def on_learner(self, values: dict[str, Any]) -> None:
        problem = check_learner_values(values)
        if problem is not None:
            self.ignore("malformed", "metrics/learner", problem)
        elif values["pid"] not in self._started("learner"):
            self.ignore("foreign", "metrics/learner",
                         f"pid {values['pid']} is not a learner this launcher started")
        else:
            with self.lock:
                self.learner = values

    def on_actor(self, ident: int, values: dict[str, Any]) -> None:
        """An actor's metrics: counted when they pass the checks of the module doc."""
        what = f"metrics/actor-{ident}"
        if ident not in self.actor_ids:
            self.ignore("foreign", what, "not an actor this launcher started")
            return
        problem = check_actor_values(values)
        if problem is not None:
            self.ignore("malformed", what, problem)
            return
        pid = values["pid"]
        starts = self._started(f"actor-{ident}")
        started = starts.get(pid)
        if started is None:
            self.ignore("foreign", what, f"pid {pid} is not a process this launcher "
                                          f"started for actor {ident}")
            return
        steps = values["env_steps"]
        bound = MAX_ENV_STEPS_PER_S * max(0.0, time.monotonic() - started) + STEP_SLACK
        if self.share is not None:
            bound = min(bound, self.share)
        if steps > bound:
            self.ignore("implausible", what, f"env_steps {steps} is more than process "
                                              f"{pid} can have done ({int(bound)})")
            return
        with self.lock:
            old = self.processes.get((ident, pid))
            back = [k for k in ACTOR_COUNTS if old is not None and values[k] < old[k]]
            if not back:
                self.processes[(ident, pid)] = values
                if ident not in self.actors or pid == max(starts, key=starts.__getitem__):
                    self.actors[ident] = values  # the newest process's, for per_actor
        if back:
            self.ignore("implausible", what, f"{back[0]} went back from "
                                              f"{old[back[0]]} to {values[back[0]]}")

    def total(self, key: str) -> int:
        """``key`` summed over every process of every actor (a restarted actor's earlier
        processes included)."""
        with self.lock:
            return sum(int(v[key]) for v in self.processes.values())

    def done_by(self, ident: int) -> int:
        """Env steps actor ``ident``'s processes so far are known to have done."""
        with self.lock:
            return sum(int(v["env_steps"]) for (i, _), v in self.processes.items()
                       if i == ident)

    def on_episode(self, ep: Any) -> None:
        if ep.actor_id not in self.actor_ids:
            self.ignore("foreign", f"episodes/{ep.actor_id}",
                         "not an actor this launcher started")
            return
        with self.lock:
            self.episodes += 1
            self.arrivals += ep.goals_reached > 0
            self.recent_returns = (self.recent_returns + [ep.episode_return])[-50:]

    def ignored_counts(self) -> dict[str, int]:
        """Messages ignored so far, by reason (``malformed``, ``foreign``,
        ``implausible``)."""
        with self.lock:
            return dict(sorted(self.ignored.items()))
