"""Forged and malformed metrics (issue 26): counted and ignored; ``zenav up`` ends by its
actors' own step counts. The checks alone, then a real ``zenav up`` on loopback with a
forger on its router."""

from __future__ import annotations

import json
import time

import msgpack
import pytest
from test_up import finish, zenav_up

from deploy.run_totals import (
    MAX_ENV_STEPS_PER_S,
    STEP_SLACK,
    RunTotals,
    check_actor_values,
    check_learner_values,
)
from deploy.runtime.config import load_config
from deploy.runtime.session import free_tcp_endpoint, open_session
from protocol.keys import Keys
from protocol.messages import Metrics, decode_metrics


def actor_values(**changes) -> dict:
    """An actor's metrics values as actors/process.py publishes them."""
    values = {"env_steps": 100, "transitions_sent": 64, "batches_sent": 1, "episodes": 1,
              "goals_reached": 0, "collisions": 1, "timeouts": 0, "weights_received": 2,
              "weights_rejected": 0, "receipts_rejected": 0, "policy_version": 25,
              "learner_alive": True, "learner_losses": 0, "learner_incarnations": 1,
              "throttled_s": 0.5, "throttle_waits": 3, "env_steps_per_s": 300.0,
              "pid": 4242, "final": False}
    values.update(changes)
    return values


@pytest.mark.parametrize("change, problem", [
    ({"env_steps": "abc"}, "env_steps"), ({"env_steps": -1}, "env_steps"),
    ({"env_steps": 2**63}, "env_steps"), ({"env_steps": True}, "env_steps"),
    ({"pid": None}, "pid"), ({"throttled_s": float("nan")}, "throttled_s"),
    ({"policy_version": -2}, "policy_version"),
    ({"transitions_sent": 101}, "transitions_sent"), ({"collisions": 2}, "collisions"),
])
def test_malformed_actor_values_are_named(change, problem):
    assert check_actor_values(actor_values()) is None
    assert problem in check_actor_values(actor_values(**change))


def test_learner_values_are_checked():
    values = {"updates": 10, "buffer_size": 5, "weight_versions": 1,
              "transitions_received": 5, "transitions_rejected": 0, "transitions_lost": 0,
              "sequence_gaps": 0, "owed_updates": 0, "owed_updates_max": 3, "pid": 7,
              "updates_per_s": 1.0, "updates_per_s_mean": 1.0, "owed_updates_mean": 0.5}
    assert check_learner_values(values) is None
    assert "updates" in check_learner_values({**values, "updates": "x"})


def test_only_our_actors_processes_plausible_and_monotone_claims_count():
    starts = {"actor-0": {4242: time.monotonic() - 10.0}, "learner": {99: 0.0}}
    totals = RunTotals(frozenset({0}), share=5000, pids=lambda name: starts.get(name, {}))
    totals.on_metrics("actor-0", actor_values(env_steps=1000))
    totals.on_metrics("actor-77", actor_values(env_steps=10**12))  # not ours
    totals.on_metrics("actor-0", actor_values(env_steps=10**12))  # over its share
    totals.on_metrics("actor-0", actor_values(env_steps=1200, pid=1))  # not our process
    totals.on_metrics("actor-0", actor_values(env_steps=900))  # counts never go back
    totals.on_metrics("actor-0", actor_values(env_steps="abc"))
    totals.on_metrics("learner", {"updates": 3})
    totals.on_metrics("bogus-role", {})
    assert totals.total("env_steps") == 1000
    assert totals.ignored_counts() == {"foreign": 3, "implausible": 2, "malformed": 2}
    # A restart is a new process of the same actor: counted beside the first.
    starts["actor-0"][5151] = time.monotonic()
    totals.on_metrics("actor-0", actor_values(env_steps=10, pid=5151, transitions_sent=0,
                                              episodes=0, collisions=0))
    assert totals.total("env_steps") == 1010 and totals.done_by(0) == 1010
    assert totals.actors[0]["pid"] == 5151
    # Nor faster than MAX_ENV_STEPS_PER_S since its start (no --steps: no share).
    fresh = RunTotals(frozenset({0}), None, lambda name: {4242: time.monotonic()})
    fresh.on_metrics("actor-0", actor_values(env_steps=STEP_SLACK + MAX_ENV_STEPS_PER_S))
    assert fresh.total("env_steps") == 0 and fresh.ignored_counts() == {"implausible": 1}


def test_forged_metrics_neither_end_nor_crash_zenav_up(tmp_path):
    """The outside tester's forgeries, put on ``zenav up``'s own router while it runs:
    env_steps 10^12 from a made-up actor and from a real actor's pid, "abc", a wrong
    pid, a bad learner report, bytes that are no message. The run ends at its own step
    count, with a summary that counts them."""
    endpoint = free_tcp_endpoint()
    proc, run_dir = zenav_up(tmp_path, "--set", f'zenoh.listen=["{endpoint}"]', steps=2000)
    cfg = load_config(None, ["zenoh.mode=client", f'zenoh.connect=["{endpoint}"]'])
    keys = Keys("zenav")
    real: dict[int, dict] = {}

    def on_metrics(sample) -> None:
        m = decode_metrics(sample.payload.to_bytes())  # (the forger's own are skipped)
        if m.component in ("actor-0", "actor-1") and m.values.get("pid", 0) > 1:
            real[int(m.component[6:])] = m.values

    session = open_session(cfg, "forger", wait_s=120)
    try:
        sub = session.declare_subscriber(keys.metrics("actor-0"), on_metrics)
        deadline = time.monotonic() + 120
        while 0 not in real and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert 0 in real, "actor-0's metrics never arrived"
        sub.undeclare()
        ours = real[0]
        forged = [
            ("actor-77", Metrics("actor-77", {**ours, "env_steps": 10**12}).encode()),
            ("actor-0", Metrics("actor-0", {**ours, "env_steps": "abc"}).encode()),
            ("actor-0", Metrics("actor-0", {**ours, "env_steps": 10**12}).encode()),
            ("actor-0", Metrics("actor-0", {**ours, "pid": 1}).encode()),
            ("learner", Metrics("learner", {"updates": "x", "pid": 1}).encode()),
            ("actor-1", msgpack.packb({"v": 2, "type": "metrics", "component": 5})),
        ]
        for _ in range(3):
            for component, payload in forged:
                session.put(keys.metrics(component), payload)
            time.sleep(0.3)
    finally:
        session.close()
    out = finish(proc)
    assert "Traceback" not in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["failure"] is None, out[-3000:]
    # Each actor did its share (1000) and stopped by itself; only that counted.
    assert summary["env_steps"] == 2000, summary
    assert {a["env_steps"] for a in summary["per_actor"].values()} == {1000}
    assert summary["transitions_sent"] == summary["transitions_received"] == 2000
    ignored = summary["metrics_ignored"]
    # Exactly the forgeries: the real actors' and learner's own reports all passed.
    assert ignored.get("foreign") == 6, ignored  # actor-77 and pid 1, three times
    assert ignored.get("malformed") == 9, ignored  # "abc", learner "x", no message
    assert ignored.get("implausible") == 3, ignored  # 10^12 from the real pid
