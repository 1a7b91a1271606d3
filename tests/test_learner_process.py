"""The learner process over real Zenoh: hostile input is counted and never reaches the
replay buffer, sequence gaps are accounted, weights go out and weights/latest answers,
and a restarted learner resumes from its checkpoint."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from learner.ingest import Ingest
from learner.process import CreditLedger, Learner
from learner.replay import ReplayBuffer
from protocol.config import RunConfig
from protocol.keys import Keys
from protocol.messages import TransitionBatch, decode_metrics, decode_weights
from protocol.policy import ExportedPolicy
from protocol.session import (
    RECEIPTS_COMPONENT,
    declare_alive,
    open_session,
    query_one,
    transitions_publisher,
    wait_for,
)

RUN = "learnertest"
KEYS = Keys(RUN)


def config(endpoint: str) -> RunConfig:
    cfg = RunConfig()
    cfg.run.name = RUN
    cfg.zenoh.mode, cfg.zenoh.connect = "client", [endpoint]
    cfg.learner.warmup_steps, cfg.learner.broadcast_every = 64, 10
    cfg.learner.replay_capacity, cfg.learner.batch_size = 4096, 32
    cfg.sac.hidden = [32, 32]
    cfg.learner.backend = "autograd"  # no first-update compile (tens of seconds when cold)
    return cfg


def batch(actor_id: int, seq: int, n: int = 16, first_step: int | None = None,
          **override) -> TransitionBatch:
    rng = np.random.default_rng(1000 * actor_id + seq)
    fields = dict(
        actor_id=actor_id, seq=seq, first_step=seq * n if first_step is None else first_step,
        policy_version=-1, obs=rng.random((n, 14), dtype=np.float32),
        action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        reward=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.random((n, 14), dtype=np.float32), terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool))
    fields.update(override)
    return TransitionBatch(**fields)




@pytest.fixture
def running(endpoint, tmp_path):
    """A Learner running its loop in a thread, and a second session to talk to it."""
    cfg = config(endpoint)
    ls, actor = open_session(cfg, "learner"), open_session(cfg, "actor")
    learner = Learner(cfg, ls, tmp_path)
    stop = threading.Event()
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(learner.run(stop)))
    thread.start()
    try:
        yield learner, actor, stop, thread, result
    finally:
        stop.set()
        thread.join(30)
        learner.close()
        actor.close()
        ls.close()


def wait_until(cond, timeout=10.0) -> None:
    assert wait_for(cond, timeout), "condition not reached in time"


def test_hostile_payloads_are_counted_and_never_inserted(running):
    learner, actor, *_ = running
    pub = transitions_publisher(actor, KEYS, 3)
    time.sleep(0.3)  # let the subscription reach the router
    good = batch(3, 0)
    nan_obs = good.obs.copy()
    nan_obs[2, 5] = np.nan
    wire = msgpack.packb({"v": 99, "type": "transitions"})
    hostile = [
        b"", b"\x00\x01garbage", wire,  # empty, random bytes, wrong protocol version
        msgpack.packb({"v": 1, "type": "transitions", "actor_id": 3}),  # missing fields
        msgpack.packb([1, 2, 3]),  # valid msgpack, not a map
        batch(4, 0).encode(),  # actor id does not match the key
        batch(3, 0, obs=np.zeros((16, 12), np.float32),
              next_obs=np.zeros((16, 12), np.float32)).encode(),  # wrong obs size
        batch(3, 0, action=np.full((16, 2), 5.0, np.float32)).encode(),  # out of range
    ]
    raw = good.to_wire()
    raw["obs"]["data"] = nan_obs.tobytes()  # NaN smuggled past the sender's checks
    hostile.append(msgpack.packb(raw, use_bin_type=True))
    for payload in hostile:
        pub.put(payload)
    wait_until(lambda: learner.ingest.rejected >= len(hostile))
    assert len(learner.buffer) == 0
    assert learner.ingest.rejected == len(hostile)
    reasons = learner.ingest.reject_reasons
    assert reasons["malformed"] >= 5 and reasons["actor_id_mismatch"] == 1
    assert reasons["invalid_values"] >= 1
    # The learner still works: a valid batch after all that goes in.
    pub.put(good.encode())
    wait_until(lambda: len(learner.buffer) == 16)
    assert learner.ingest.accounts[3].received == 16


@settings(max_examples=60, deadline=None)
@given(junk=st.binary(max_size=512))
def test_random_bytes_never_crash_ingest(junk):
    ingest = Ingest(KEYS, ReplayBuffer(64, 14, 2))
    assert ingest.ingest(KEYS.transitions(0), junk) == 0
    assert ingest.rejected == 1 and len(ingest.buffer) == 0


def test_gaps_restarts_and_weights(running):
    learner, actor, *_ = running
    pub = transitions_publisher(actor, KEYS, 1)
    time.sleep(0.3)
    for seq in (0, 1, 2, 5, 6):  # batches 3 and 4 never sent: a gap of 32 transitions
        pub.put(batch(1, seq).encode())
    wait_until(lambda: learner.ingest.accounts.get(1) and learner.ingest.accounts[1].batches == 5)
    acct = learner.ingest.accounts[1]
    assert (acct.gaps, acct.lost, acct.received, acct.sent_seen) == (1, 32, 80, 112)
    pub.put(batch(1, 3).encode())  # late / replayed: stale, rejected
    wait_until(lambda: learner.ingest.reject_reasons["stale_seq"] == 1)
    pub.put(batch(1, 0).encode())  # the actor restarted: a new stream
    wait_until(lambda: learner.ingest.accounts[1].restarts == 1)
    assert learner.ingest.accounts[1].sent_seen == 112 + 16
    # Past warm-up the learner updates and broadcasts; weights/latest answers.
    wait_until(lambda: learner.broadcasts >= 1, timeout=30)
    payload = query_one(actor, KEYS.weights_latest, timeout_s=5)
    assert payload is not None
    msg = decode_weights(payload)
    policy = ExportedPolicy.from_arrays(msg.arrays, msg.meta)
    assert policy.obs_dim == 14 and policy.version > 0
    assert policy.act(np.zeros(14, np.float32)).shape == (2,)


def test_restart_resumes_from_checkpoint(endpoint, tmp_path):
    cfg = config(endpoint)
    session = open_session(cfg, "learner")
    try:
        first = Learner(cfg, session, tmp_path)
        for seq in range(8):
            first.ingest.ingest(KEYS.transitions(2), batch(2, seq).encode())
        first.update(first.owed_updates())
        updates, size = first.agent.updates, len(first.buffer)
        first.checkpoint()
        first.close()
        second = Learner(cfg, session, tmp_path)
        assert second.resumed_from is not None
        assert (second.agent.updates, len(second.buffer)) == (updates, size)
        assert second.ingest.accounts[2].next_seq == 8 and second.ingest.accounts[2].received == 128
        second.ingest.ingest(KEYS.transitions(2), batch(2, 8).encode())
        assert second.ingest.accounts[2].gaps == 0
        second.close()
    finally:
        session.close()


# -- the rate limiter's credit -------------------------------------------------------------


@pytest.mark.parametrize("receipt_delay,batch_delay", [(5, 10), (25, 40)])
def test_credit_keeps_owed_updates_within_max_behind_despite_stale_receipts(
        receipt_delay, batch_delay):
    """A model of the protocol: 4 actors of random speed, batches and receipts that
    arrive late (in order), a learner slower than the actors. The actors step only up to
    their receipt's ``next_step + credit``; the learner never owes more than
    ``max_behind`` updates however late the receipts and batches, and while the budget
    outlasts a round trip (200 / 3 ticks against at most 5 + 10) it is kept busy."""
    rng = np.random.default_rng(0)
    max_behind, n_actors, rate = 200, 4, 3  # rate: the learner's updates per tick
    ledger = CreditLedger()
    accounts: dict[int, SimpleNamespace] = {}
    steps, limit = [0] * n_actors, [0] * n_actors
    batches: list[tuple[int, int, int, int]] = []  # (arrival tick, actor, first step, n)
    last_arrival = [0] * n_actors
    receipts: list[tuple[int, dict[int, int]]] = []
    last_receipt = 0
    total = updates = worst = busy = 0
    for t in range(6000):
        for b in [b for b in batches if b[0] <= t]:
            batches.remove(b)
            acct = accounts.setdefault(b[1], SimpleNamespace(next_step=0, restarts=0))
            acct.next_step = b[2] + b[3]
            total += b[3]
        owed = max(0, total - updates)
        worst = max(worst, owed)
        busy += owed >= rate
        updates += min(owed, rate)
        if t % 5 == 0:
            headroom = max(0, max_behind + updates - total)
            credit = ledger.allocate(list(range(n_actors)), accounts, headroom,
                                     max_behind // n_actors)
            last_receipt = max(last_receipt, t + int(rng.integers(1, receipt_delay + 1)))
            receipts.append((last_receipt, {
                i: (accounts[i].next_step if i in accounts else 0) + c
                for i, c in credit.items()}))
        for r in [r for r in receipts if r[0] <= t]:
            receipts.remove(r)
            for i, lim in r[1].items():
                limit[i] = lim
        for i in range(n_actors):
            k = min(int(rng.integers(0, 8)), limit[i] - steps[i])
            if k > 0:
                last_arrival[i] = max(last_arrival[i], t + int(rng.integers(1, batch_delay + 1)))
                batches.append((last_arrival[i], i, steps[i], k))
                steps[i] += k
    assert worst <= max_behind
    assert min(steps) > 0.15 * updates, "an actor starved"
    if receipt_delay + batch_delay < max_behind / rate:
        assert busy > 0.95 * 6000, "the learner starved"


def test_credit_ledger_caps_rebases_restarts_and_forgets_leavers():
    ledger = CreditLedger()
    accts = {0: SimpleNamespace(next_step=100, restarts=0),
             1: SimpleNamespace(next_step=50, restarts=0)}
    # Free headroom is shared, each share capped.
    assert ledger.allocate([0, 1], accts, headroom=1000, cap=60) == {0: 60, 1: 60}
    # Nothing more while the headroom is spoken for; what is received frees it again.
    assert ledger.allocate([0, 1], accts, headroom=120, cap=60) == {0: 60, 1: 60}
    accts[0].next_step = 130  # 30 of actor 0's arrived: headroom down by 30 too
    assert ledger.allocate([0, 1], accts, headroom=90, cap=60) == {0: 30, 1: 60}
    assert ledger.allocate([0, 1], accts, headroom=200, cap=60) == {0: 60, 1: 60}
    # Actor 1 restarted its stream (steps from 0): its grant starts again from there.
    accts[1] = SimpleNamespace(next_step=64, restarts=1)
    assert ledger.allocate([0, 1], accts, headroom=60, cap=60) == {0: 60, 1: 0}
    # Actor 0 left: its grant is forgotten; actor 2, unknown so far, gets a share.
    assert ledger.allocate([1, 2], accts, headroom=200, cap=60) == {1: 60, 2: 60}
    assert 0 not in ledger.grants
    # A stream seen beyond its grant (a restarted learner's gap): credit from there.
    accts[2] = SimpleNamespace(next_step=5000, restarts=0)
    assert ledger.allocate([1, 2], accts, headroom=60, cap=60) == {1: 60, 2: 0}


def test_receipts_carry_each_live_actors_credit(running, endpoint):
    learner, actor, *_ = running
    got: list[dict] = []
    sub = actor.declare_subscriber(KEYS.metrics(RECEIPTS_COMPONENT),
                                   lambda s: got.append(decode_metrics(s.payload.to_bytes()).values))
    token = declare_alive(actor, KEYS, "actor", 7)
    try:
        wait_until(lambda: got and "actor7_credit" in got[-1])
        values = got[-1]
        cfg = learner.cfg.learner
        budget = cfg.warmup_steps + cfg.max_behind / cfg.utd_ratio
        assert values["actors_alive"] == 1 and values["headroom"] == budget
        assert values["actor7_credit"] == values["credit_cap"] == budget
        assert values["incarnation"] == learner.incarnation
    finally:
        token.undeclare()
        sub.undeclare()
