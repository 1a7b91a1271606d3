"""Shared pieces of the fault tests (no tests here): small fast run configs, role
processes started with the ``spawn`` context, and an observer session that keeps the
newest metrics of every component and the live liveliness tokens.

Every helper cleans up after itself: :class:`Roles` SIGKILLs whatever is still running
when its ``with`` block ends, :class:`Observer` closes its session.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from deploy.runtime.config import RunConfig, load_config
from deploy.runtime.session import AliveWatcher, open_session
from protocol.keys import Keys
from protocol.messages import ProtocolError, TransitionBatch, decode_metrics

CTX = mp.get_context("spawn")

FAST = ["learner.warmup_steps=128", "learner.batch_size=32", "learner.broadcast_every=20",
        "learner.utd_ratio=0.25", "learner.max_behind=50", "learner.replay_capacity=8192",
        "learner.checkpoint_every_s=1.0", "sac.hidden=[32, 32]", "actors.batch_size=16",
        "actors.max_delay_s=0.1", "actors.max_in_flight=256", "env.world=env1",
        "env.max_episode_steps=200", "recorder.enabled=false", "learner.backend=autograd"]
"""Small networks, early updates, frequent weights and checkpoints, no first-update
compile (tens of seconds when cold): a 2-core machine sees every phase of a run within
seconds."""


def valid_batch(actor_id: int, seq: int, n: int = 8, first_step: int | None = None,
                stream: int = 0, **override) -> TransitionBatch:
    """A valid batch (observations inside the env's box, small rewards)."""
    rng = np.random.default_rng(actor_id * 1000 + seq)
    fields = dict(actor_id=actor_id, seq=seq, stream=stream,
                  first_step=seq * n if first_step is None else first_step,
                  policy_version=-1, obs=rng.random((n, 14), dtype=np.float32),
                  action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                  reward=rng.standard_normal(n).astype(np.float32),
                  next_obs=rng.random((n, 14), dtype=np.float32),
                  terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))
    fields.update(override)
    return TransitionBatch(**fields)


def fast_config(run: str, connect: list[str], *extra: str, mode: str = "client") -> RunConfig:
    """A run config for the fault tests: run name ``run``, clients of ``connect``."""
    cfg = load_config(None, FAST + list(extra))
    cfg.run.name = run
    cfg.zenoh.mode, cfg.zenoh.connect = mode, list(connect)
    return cfg


def serve_router(listen: list[str], config_toml: str) -> None:
    """Spawn target: a Zenoh router until SIGTERM (a separate process, so it can be
    killed and restarted)."""
    from deploy.runtime.config import config_from_toml
    from deploy.runtime.session import start_router

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    router = start_router(listen, config_from_toml(config_toml))
    try:
        stop.wait()
    finally:
        router.close()


class Roles:
    """Role processes of one test; ``with Roles() as roles`` kills the leftovers."""

    def __init__(self) -> None:
        self.procs: list[mp.process.BaseProcess] = []

    def start(self, target: Callable[..., Any], *args: Any,
              name: str = "role") -> mp.process.BaseProcess:
        proc = CTX.Process(target=target, args=args, name=name, daemon=True)
        proc.start()
        self.procs.append(proc)
        return proc

    def learner(self, cfg: RunConfig, run_dir: Path) -> mp.process.BaseProcess:
        from learner.process import run_learner

        return self.start(run_learner, cfg.to_toml(), str(run_dir), name="learner")

    def actor(self, cfg: RunConfig, actor_id: int, steps: int | None = None
              ) -> mp.process.BaseProcess:
        """Actor ``actor_id``, until stopped or for ``steps`` env steps."""
        from actors.process import run_actor

        return self.start(run_actor, cfg.to_toml(), actor_id, steps, name=f"actor-{actor_id}")

    def router(self, cfg: RunConfig, listen: list[str]) -> mp.process.BaseProcess:
        return self.start(serve_router, listen, cfg.to_toml(), name="router")

    @staticmethod
    def kill(proc: mp.process.BaseProcess) -> None:
        """SIGKILL ``proc`` and reap it."""
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(10)

    @staticmethod
    def stop(proc: mp.process.BaseProcess, grace_s: float = 30.0) -> int | None:
        """SIGTERM, wait up to ``grace_s``, then SIGKILL; the exit code."""
        if proc.is_alive():
            os.kill(proc.pid, signal.SIGTERM)
            proc.join(grace_s)
        if proc.is_alive():
            proc.kill()
            proc.join(5)
        return proc.exitcode

    def __enter__(self) -> "Roles":
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self.procs:
            if proc.is_alive():
                proc.kill()
        for proc in self.procs:
            proc.join(10)


class Observer:
    """A session of the run that keeps the newest metrics of each component
    (``latest["learner"]``, ``latest["actor-0"]``...), every learner metrics message
    (``learner_history``) and the live tokens (``alive()``)."""

    def __init__(self, cfg: RunConfig, role: str = "observer") -> None:
        self.cfg, self.keys = cfg, Keys(cfg.run.name)
        self.session = open_session(cfg, role, wait_s=20)
        self.latest: dict[str, dict[str, Any]] = {}
        self.learner_history: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(self.keys.metrics_all, self._on_metrics)
        self._watcher = AliveWatcher(self.session, self.keys)

    def _on_metrics(self, sample) -> None:
        try:
            m = decode_metrics(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self._lock:
            self.latest[m.component] = m.values
            if m.component == "learner":
                self.learner_history.append(m.values)

    def get(self, component: str, key: str, default: Any = None) -> Any:
        with self._lock:
            return self.latest.get(component, {}).get(key, default)

    def alive(self, role: str) -> list[int | str]:
        return [i for r, i in self._watcher.members() if r == role]

    def wait(self, condition: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Poll ``condition`` until true; its wait in seconds, or a failure that names
        ``what`` and shows the newest learner metrics."""
        t0 = time.monotonic()
        while not condition():
            if time.monotonic() - t0 > timeout_s:
                learner = {k: v for k, v in self.latest.get("learner", {}).items()
                           if not re.match(r"actor\d+_", k)}  # totals, not per actor
                raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}; "
                                     f"learner metrics: {learner}; alive: "
                                     f"{self._watcher.members()}")
            time.sleep(0.05)
        return time.monotonic() - t0

    def close(self) -> None:
        for thing in (self._watcher, self._sub):
            try:
                thing.undeclare()
            except Exception:
                pass
        self.session.close()

    def __enter__(self) -> "Observer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def exit_with(code: int) -> None:
    """Spawn target: a role that dies at once with exit code ``code``."""
    raise SystemExit(code)


METRIC_KEYS = ("updates", "transitions_received", "transitions_lost", "sequence_gaps",
               "transitions_sent_seen", "transitions_rejected", "env_steps",
               "transitions_sent", "transitions_resent", "transitions_unconfirmed",
               "learner_alive", "final", "policy_version")


def observe(connect: str, run: str, out: str) -> None:
    """Append every metrics message of run ``run`` to ``out`` as a JSON line: component,
    the sender's clock (``sent_ns``), ours (``got_ns``) and the :data:`METRIC_KEYS` and
    per-actor ``actor<i>_received`` / ``_lost`` values. Runs until SIGTERM (a process of
    its own, e.g. inside a network namespace)."""
    import json

    cfg = fast_config(run, [connect])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(cfg, "observer", wait_s=60)
    with open(out, "a", buffering=1) as f:
        def on_metrics(sample) -> None:
            try:
                m = decode_metrics(sample.payload.to_bytes())
            except ProtocolError:
                return
            values = {k: v for k, v in m.values.items() if k in METRIC_KEYS
                      or re.fullmatch(r"actor\d+_(received|lost)", k)}
            f.write(json.dumps({"component": m.component, "sent_ns": m.time_ns,
                                "got_ns": time.time_ns(), **values}) + "\n")

        sub = session.declare_subscriber(Keys(run).metrics_all, on_metrics)
        stop.wait()
        sub.undeclare()
    session.close()


if __name__ == "__main__":  # python tests/test_faults_harness.py observe ENDPOINT RUN FILE
    import sys

    if sys.argv[1:2] != ["observe"] or len(sys.argv) != 5:
        raise SystemExit("usage: test_faults_harness.py observe ENDPOINT RUN FILE")
    observe(*sys.argv[2:])
