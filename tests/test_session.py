"""Zenoh sessions on loopback, no mocks: an in-process router on a free port, client and
peer sessions, lossless BLOCK publishing, queryables, liveliness, reconnection."""

from __future__ import annotations

import gc
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.runtime.config import RunConfig
from protocol.keys import Keys
from protocol.messages import (
    DepthReply, DepthRequest, PolicyWeights, ProtocolError, TransitionBatch,
    decode_depth_reply, decode_depth_request, decode_transitions, decode_weights,
)
from deploy.runtime.session import (
    DEFAULT_ROUTER_ENDPOINT, declare_alive, episodes_publisher,
    free_tcp_endpoint, metrics_publisher, open_session, query_one, start_router,
    transitions_publisher, wait_for, wait_for_router, wait_matching, watch_alive,
    weights_publisher, zenoh_config,
)

KEYS = Keys("test")
REPO = Path(__file__).resolve().parents[1]


def config(endpoint: str, mode: str = "client") -> RunConfig:
    cfg = RunConfig()
    cfg.run.name = KEYS.run
    cfg.zenoh.mode = mode
    cfg.zenoh.connect = [endpoint]
    return cfg




@pytest.fixture(params=["client", "peer"])
def pair(request, router) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two sessions of the same mode, connected through the router."""
    a = open_session(config(router, request.param), "actor")
    b = open_session(config(router, request.param), "learner")
    assert wait_for_router(a, 5) and wait_for_router(b, 5)
    yield a, b
    a.close()
    b.close()


def transition_batch(actor_id: int, seq: int, n: int = 64) -> TransitionBatch:
    rng = np.random.default_rng(seq)
    obs = rng.standard_normal((n + 1, 14), dtype=np.float32)
    return TransitionBatch(actor_id=actor_id, seq=seq, first_step=seq * n,
                           policy_version=seq // 100, obs=obs[:-1], next_obs=obs[1:],
                           action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                           reward=rng.standard_normal(n, dtype=np.float32),
                           terminated=rng.random(n) < 0.05, truncated=np.zeros(n, bool))


# -- configuration ------------------------------------------------------------------------

def conf_json(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_config_from_the_run_config(tmp_path):
    cfg = config("tcp/127.0.0.1:7447", "peer")
    conf = zenoh_config(cfg, "actor")
    assert conf_json(conf, "mode") == "peer"
    assert conf_json(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert conf_json(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]  # loopback only
    assert conf_json(conf, "scouting/multicast/enabled") is False
    cfg.zenoh.connect = ["tcp/10.0.0.1:7447"]  # another host: Zenoh's default listener
    assert conf_json(zenoh_config(cfg, "actor"), "listen/endpoints") != ["tcp/127.0.0.1:0"]
    cfg.zenoh.mode, cfg.zenoh.multicast_scouting = "client", True
    conf = zenoh_config(cfg.zenoh, "learner", listen=["tcp/127.0.0.1:9000"])
    assert conf_json(conf, "mode") == "client"
    assert conf_json(conf, "scouting/multicast/enabled") is True
    assert conf_json(conf, "listen/endpoints") == ["tcp/127.0.0.1:9000"]


def test_router_config_listens_on_loopback_by_default_and_ignores_connect():
    cfg = config("tcp/127.0.0.1:7447")
    conf = zenoh_config(cfg, "router")
    assert conf_json(conf, "mode") == "router"
    assert conf_json(conf, "listen/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    assert conf_json(conf, "connect/endpoints") == []
    cfg.zenoh.listen = ["tcp/0.0.0.0:7447"]
    assert conf_json(zenoh_config(cfg, "router"), "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert conf_json(zenoh_config(cfg, "router", ["tcp/127.0.0.1:1"]),
                     "listen/endpoints") == ["tcp/127.0.0.1:1"]


def test_config_file_is_applied_first_and_the_run_config_on_top(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ // JSON5: comments allowed\n mode: "router", metadata: {name: '
                    '"edge-7"}, transport: {link: {tx: {batch_size: 8192}}} }')
    cfg = config("tcp/127.0.0.1:7447")
    cfg.zenoh.config_file = str(path)
    conf = zenoh_config(cfg, "actor")
    assert conf_json(conf, "metadata") == {"name": "edge-7"}
    assert conf_json(conf, "transport/link/tx/batch_size") == 8192
    assert conf_json(conf, "mode") == "client"  # the run config wins
    cfg.zenoh.config_file = str(tmp_path / "missing.json5")
    with pytest.raises(ValueError, match="zenoh.config_file .*missing.json5"):
        zenoh_config(cfg, "actor")


def test_bad_role_and_unreachable_router_are_clear_errors():
    with pytest.raises(ValueError, match="role 'a/b'"):
        zenoh_config(RunConfig(), "a/b")
    with pytest.raises(ConnectionError, match="actor: cannot open a zenoh session .*client"):
        open_session(config(free_tcp_endpoint(), "client"), "actor")


# -- data ---------------------------------------------------------------------------------

def test_publishers_carry_the_documented_qos(router):
    session = open_session(config(router), "actor")
    try:
        t = transitions_publisher(session, KEYS, 0)
        assert (t.congestion_control, t.reliability, t.priority) == (
            zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE, zenoh.Priority.DATA)
        e = episodes_publisher(session, KEYS, 0)
        assert e.congestion_control == zenoh.CongestionControl.BLOCK
        w = weights_publisher(session, KEYS)
        assert (w.congestion_control, w.priority) == (zenoh.CongestionControl.DROP,
                                                      zenoh.Priority.DATA_HIGH)
        m = metrics_publisher(session, KEYS, "learner")
        assert (m.congestion_control, m.priority) == (zenoh.CongestionControl.DROP,
                                                      zenoh.Priority.DATA_LOW)
        assert str(t.key_expr) == KEYS.transitions(0) and str(t.encoding).startswith(
            "application/msgpack")
    finally:
        session.close()


def test_block_publishing_loses_nothing(pair):
    """2,000 batches as fast as the publisher can put them: all arrive, in order."""
    actor, learner = pair
    received: list[tuple[int, int]] = []
    done = threading.Event()
    n_batches = 2000

    def on_sample(sample: zenoh.Sample) -> None:
        b = decode_transitions(sample.payload.to_bytes())
        received.append((b.actor_id, b.seq))
        if len(received) == n_batches:
            done.set()

    sub = learner.declare_subscriber(KEYS.transitions_all, on_sample)
    pub = transitions_publisher(actor, KEYS, actor_id=5)
    assert wait_matching(pub, 5)
    template = transition_batch(5, 0)
    for seq in range(n_batches):
        template.seq = seq  # a validated batch; only the counter changes
        pub.put(template.encode())
    assert done.wait(20), f"received {len(received)} of {n_batches}"
    assert received == [(5, seq) for seq in range(n_batches)]
    sub.undeclare()


def test_payload_content_survives_the_trip(pair):
    actor, learner = pair
    got: list[bytes] = []
    sub = learner.declare_subscriber(KEYS.transitions(2), lambda s: got.append(
        s.payload.to_bytes()))
    pub = transitions_publisher(actor, KEYS, actor_id=2)
    assert wait_matching(pub, 5)
    sent = transition_batch(2, 41, n=7)
    pub.put(sent.encode())
    assert wait_for(lambda: got, 5)
    back = decode_transitions(got[0])
    for name in ("obs", "action", "reward", "next_obs", "terminated", "policy_version"):
        assert np.array_equal(getattr(back, name), getattr(sent, name)), name
    sub.undeclare()


def test_queryables_answer_weights_latest_and_depth(pair):
    actor, learner = pair
    latest = PolicyWeights(7, "sac", {"obs_dim": 14}, {"mu.bias": np.zeros(2, np.float32)},
                           updates=1400)

    def answer_weights(query: zenoh.Query) -> None:
        query.reply(query.key_expr, latest.encode())

    def answer_depth(query: zenoh.Query) -> None:
        try:
            req = decode_depth_request(query.payload.to_bytes())
        except ProtocolError as exc:
            query.reply_err(str(exc))
            return
        ranges = np.full(10, req.rgb.mean() / 10, np.float32)
        query.reply(query.key_expr, DepthReply(req.actor_id, req.frame_id, ranges,
                                               model_ms=1.5).encode())

    q1 = learner.declare_queryable(KEYS.weights_latest, answer_weights)
    q2 = learner.declare_queryable(KEYS.depth_infer, answer_depth)
    assert wait_for(lambda: query_one(actor, KEYS.weights_latest, timeout_s=1) is not None, 5)
    weights = decode_weights(query_one(actor, KEYS.weights_latest))
    assert (weights.version, weights.updates) == (7, 1400)
    frame = np.full((6, 8, 3), 50, np.uint8)
    reply = decode_depth_reply(query_one(actor, KEYS.depth_infer,
                                         DepthRequest(3, 99, frame).encode()))
    assert (reply.actor_id, reply.frame_id, reply.error) == (3, 99, None)
    assert np.allclose(reply.ranges, 5.0)
    with pytest.raises(RuntimeError, match="error reply: payload: not a valid msgpack"):
        query_one(actor, KEYS.depth_infer, b"\xc1 not msgpack")
    q1.undeclare()
    q2.undeclare()
    assert wait_for(lambda: query_one(actor, KEYS.weights_latest, timeout_s=0.3) is None, 5)


def test_liveliness_join_and_leave(pair):
    watcher_session, other = pair
    events: list[tuple[str, str, int | str]] = []
    early = declare_alive(other, KEYS, "learner", "main")  # alive before the watcher
    watcher = watch_alive(watcher_session, KEYS,
                          on_join=lambda role, ident: events.append(("join", role, ident)),
                          on_leave=lambda role, ident: events.append(("leave", role, ident)))
    assert wait_for(lambda: ("join", "learner", "main") in events, 5)  # history
    token = declare_alive(other, KEYS, "actor", 3)
    assert wait_for(lambda: ("join", "actor", 3) in events, 5)
    assert watcher.members() == [("actor", 3), ("learner", "main")]
    token.undeclare()
    assert wait_for(lambda: ("leave", "actor", 3) in events, 5)
    early.undeclare()
    assert wait_for(lambda: ("leave", "learner", "main") in events, 5)
    watcher.undeclare()


def test_a_closed_session_leaves_the_watchers(router):
    watcher_session = open_session(config(router), "learner")
    events: list[tuple[str, int | str]] = []
    watcher = watch_alive(watcher_session, KEYS, lambda *who: events.append(("join", *who)),
                          lambda *who: events.append(("leave", *who)), role="actor")
    quiet = watch_alive(watcher_session, KEYS)  # no callbacks: only the member set
    actor = open_session(config(router), "actor")
    tokens = [declare_alive(actor, KEYS, "actor", 11),
              declare_alive(actor, KEYS, "depth", 0)]  # another role: not watched
    assert wait_for(lambda: ("join", "actor", 11) in events, 5)
    assert wait_for(lambda: quiet.members() == [("actor", 11), ("depth", 0)], 5)
    assert watcher.members() == [("actor", 11)]
    actor.close()  # as when the process dies: its tokens vanish with the session
    assert wait_for(lambda: ("leave", "actor", 11) in events, 5)
    assert wait_for(lambda: quiet.members() == [], 5)
    assert all(role == "actor" for _, role, _ in events)
    assert len(tokens) == 2  # kept alive until here: a dropped token is undeclared
    watcher.undeclare()
    quiet.undeclare()
    watcher_session.close()


def test_a_dropped_token_is_undeclared(router):
    """Unlike callback subscribers, a liveliness token lives only as long as its object."""
    a, b = open_session(config(router), "actor"), open_session(config(router), "learner")
    watcher = watch_alive(b, KEYS, role="depth")
    token = declare_alive(a, KEYS, "depth", 1)
    assert wait_for(lambda: watcher.members() == [("depth", 1)], 5)
    del token
    gc.collect()
    assert wait_for(lambda: watcher.members() == [], 5)
    watcher.undeclare()
    b.close()
    a.close()


def test_callback_subscribers_outlive_their_python_object(router):
    """Why processes must undeclare (or close the session) to stop a subscriber."""
    a, b = open_session(config(router), "actor"), open_session(config(router), "learner")
    got: list[int] = []
    b.declare_subscriber(KEYS.metrics_all, lambda s: got.append(1))  # result dropped
    gc.collect()
    pub = metrics_publisher(a, KEYS, "actor-0")
    assert wait_matching(pub, 5)
    pub.put(b"x")
    assert wait_for(lambda: got, 5)
    b.close()
    a.close()


def test_sessions_reconnect_when_the_router_restarts():
    endpoint = free_tcp_endpoint()
    router = start_router([endpoint])
    actor = open_session(config(endpoint), "actor")
    learner = open_session(config(endpoint), "learner")
    got: list[int] = []
    sub = learner.declare_subscriber(KEYS.transitions_all,
                                     lambda s: got.append(decode_transitions(
                                         s.payload.to_bytes()).seq))
    pub = transitions_publisher(actor, KEYS, 0)
    try:
        assert wait_matching(pub, 5)
        pub.put(transition_batch(0, 0).encode())
        assert wait_for(lambda: got == [0], 5)
        router.close()
        assert wait_for(lambda: not actor.info.routers_zid(), 5)
        router = start_router([endpoint])
        assert wait_for_router(actor, 10) and wait_for_router(learner, 10)
        assert wait_matching(pub, 10)
        deadline = time.monotonic() + 10
        while 1 not in got and time.monotonic() < deadline:
            pub.put(transition_batch(0, 1).encode())
            wait_for(lambda: 1 in got, 0.2)
        assert 1 in got
    finally:
        sub.undeclare()
        actor.close()
        learner.close()
        router.close()


STORM_CHILD = """
import signal, sys, threading
from deploy.runtime.session import stop_on_signals
stop = threading.Event()
stop_on_signals(stop, (signal.SIGTERM,))
print("ready", flush=True)
while not stop.wait(0.00001):  # the main thread holds stop's lock as often as it can
    pass
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the storm goes on while this exits
sys.exit(0)
"""


def test_a_storm_of_sigterms_stops_a_role_without_deadlock():
    """Signals land while the main thread holds the stop event's lock (it waits on it in
    a tight loop); a handler setting the event itself would deadlock there."""
    for _ in range(3):
        child = subprocess.Popen([sys.executable, "-c", STORM_CHILD], cwd=REPO,
                                 stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            for _ in range(200):
                if child.poll() is not None:
                    break
                child.send_signal(signal.SIGTERM)
            assert child.wait(10) == 0
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
