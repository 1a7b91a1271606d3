"""The learner process over real Zenoh: hostile input is counted and never reaches the
replay buffer, sequence gaps are accounted, weights go out and weights/latest answers,
a restarted learner resumes from its checkpoint; and the rate limiter, both halves
(the learner's CreditLedger, the actor's Throttle) in a simulation and over Zenoh."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import gymnasium as gym
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.outbox import Outbox
from actors.process import Actor
from actors.throttle import Throttle
from learner.credit import CreditLedger
from learner.ingest import Ingest
from learner.process import Learner
from learner.replay import ReplayBuffer
from deploy.runtime.config import RunConfig
from protocol.keys import Keys
from protocol.messages import (
    NO_LIMIT,
    Metrics,
    Receipts,
    TransitionBatch,
    decode_receipts,
    decode_weights,
)
from protocol.policy import ExportedPolicy
from deploy.runtime.session import (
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
    token = declare_alive(actor, KEYS, "actor", 3)  # a new id joins by liveliness
    wait_until(lambda: 3 in learner._live)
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
    token.undeclare()


@settings(max_examples=60, deadline=None)
@given(junk=st.binary(max_size=512))
def test_random_bytes_never_crash_ingest(junk):
    ingest = Ingest(KEYS, ReplayBuffer(64, 14, 2))
    assert ingest.ingest(KEYS.transitions(0), junk) == 0
    assert ingest.rejected == 1 and len(ingest.buffer) == 0


def test_gaps_restarts_and_weights(running):
    learner, actor, *_ = running
    pub = transitions_publisher(actor, KEYS, 1)
    token = declare_alive(actor, KEYS, "actor", 1)
    wait_until(lambda: 1 in learner._live)
    for seq in (0, 1, 2, 5, 6):  # batches 3 and 4 never sent: a gap of 32 transitions
        pub.put(batch(1, seq).encode())
    wait_until(lambda: learner.ingest.accounts.get(1) and learner.ingest.accounts[1].batches == 5)
    acct = learner.ingest.accounts[1]
    assert (acct.gaps, acct.lost, acct.received, acct.sent_seen) == (1, 32, 80, 112)
    pub.put(batch(1, 3).encode())  # late / replayed: stale, rejected
    wait_until(lambda: learner.ingest.reject_reasons["stale_seq"] == 1)
    pub.put(batch(1, 0, stream=2).encode())  # the actor restarted: a new stream
    wait_until(lambda: learner.ingest.accounts[1].restarts == 1)
    assert learner.ingest.accounts[1].sent_seen == 112 + 16
    pub.put(batch(1, 1, stream=2).encode())  # which goes on
    wait_until(lambda: learner.ingest.accounts[1].received == 80 + 32)
    # Past warm-up the learner updates and broadcasts; weights/latest answers.
    wait_until(lambda: learner.broadcasts >= 1, timeout=30)
    payload = query_one(actor, KEYS.weights_latest, timeout_s=5)
    assert payload is not None
    msg = decode_weights(payload)
    policy = ExportedPolicy.from_arrays(msg.arrays, msg.meta)
    assert policy.obs_dim == 14 and policy.version > 0
    assert policy.act(np.zeros(14, np.float32)).shape == (2,)
    token.undeclare()


def test_restart_resumes_from_checkpoint(endpoint, tmp_path):
    cfg = config(endpoint)
    session = open_session(cfg, "learner")
    token = declare_alive(session, KEYS, "actor", 2)
    try:
        first = Learner(cfg, session, tmp_path)
        wait_until(lambda: 2 in first._live)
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
        assert second.ingest.accounts[2].durable_step == 8 * 16  # all in the checkpoint
        second.ingest.ingest(KEYS.transitions(2), batch(2, 8).encode())
        assert second.ingest.accounts[2].gaps == 0
        next_step, _, durable, stream = second.receipts().row(2)
        assert (next_step, durable, stream) == (9 * 16, 8 * 16, 0)
        # Rejections after the checkpoint outlive the process (rejections.json) ...
        for payload in (b"junk", batch(2, 3).encode(), batch(5, 0).encode()):
            second.ingest.ingest(KEYS.transitions(2), payload)
        second.publish_metrics(second.metrics(0.0))  # (written before they are reported)
        second.close()  # ... like a crash: no checkpoint
        third = Learner(cfg, session, tmp_path)
        assert third.ingest.rejected == 3 and third.ingest.accounts[2].rejected == 3
        assert third.ingest.reject_reasons == {"malformed": 1, "stale_seq": 1,
                                               "actor_id_mismatch": 1}
        assert third.ingest.accounts[2].next_step == 8 * 16  # the checkpoint's position
        third.close()
        cfg.reward.r_arrive = 5000.0  # above learner.reward_limit: would reject arrivals
        with pytest.raises(ValueError, match="reward_limit"):
            Learner(cfg, session, tmp_path)
    finally:
        token.undeclare()
        session.close()


# -- the rate limiter's credit -------------------------------------------------------------


def receipts(rows: dict[int, tuple[int, ...]] | None = None, incarnation: int = 1,
             headroom: int = 1000, cap: int = 50) -> Receipts:
    """Receipts with ``rows``: actor id -> (next step, credit[, durable step, stream])."""
    rows = {i: (*r, 0, 0)[:4] for i, r in (rows or {}).items()}
    ids = sorted(rows)
    column = [np.array([rows[i][k] for i in ids], np.int64) for k in range(4)]
    return Receipts(incarnation=incarnation, updates=0, owed_updates=0, headroom=headroom,
                    credit_cap=cap if headroom != NO_LIMIT else 0, actors_alive=len(ids),
                    actor_id=np.array(ids, np.int64), next_step=column[0], credit=column[1],
                    durable_step=column[2], stream=column[3])


@pytest.mark.parametrize("receipt_delay,batch_delay,restart_at", [
    (5, 10, None), (25, 40, None), (5, 10, 3000)])
def test_credit_keeps_owed_updates_within_max_behind_despite_stale_receipts(
        receipt_delay, batch_delay, restart_at):
    """A model of the protocol, both halves of the rate limiter as they run: the
    learner's CreditLedger issues Receipts (encoded, decoded), each of 4 actors of random
    speed steps while its Throttle lets it and sends what its credit covers; batches and
    receipts arrive late (in order), the learner is slower than the actors. The learner
    never owes more than ``max_behind`` updates however late the receipts and batches,
    and while the budget outlasts a round trip (200 / 3 ticks against at most 5 + 10) it
    is kept busy. With ``restart_at`` the learner restarts from an older checkpoint (a
    new incarnation, a fresh ledger, what was in flight lost); each actor sends again
    from the restored ``next_step`` within the new credit: nothing is lost, no
    deadlock, and the budget holds through the resending too."""
    rng = np.random.default_rng(0)
    max_behind, n_actors, rate = 200, 4, 3  # rate: the learner's updates per tick
    ledger, incarnation = CreditLedger(), 1
    accounts: dict[int, SimpleNamespace] = {}
    throttles = [Throttle(i, batch_capacity=8, max_in_flight=0, credit_limited=True, now=0.0)
                 for i in range(n_actors)]
    made = [0] * n_actors  # steps each actor made
    cursor = [0] * n_actors  # ... and sent to the current learner
    synced = [True] * n_actors
    batches: list[tuple[int, int, int, int]] = []  # (arrival tick, actor, first step, n)
    last_arrival = [0] * n_actors
    in_transit: list[tuple[int, bytes]] = []  # (arrival tick, receipts payload)
    last_receipt = 0
    total = updates = worst = busy = 0
    checkpoint = (0, 0, {})
    for t in range(6000):
        if t == restart_at:  # from the checkpoint; the old process's traffic dies with it
            total, updates, saved = checkpoint
            accounts = {i: SimpleNamespace(**vars(a)) for i, a in saved.items()}
            ledger, incarnation = CreditLedger(), incarnation + 1
            batches.clear()
            in_transit.clear()
            synced = [False] * n_actors
        for b in [b for b in batches if b[0] <= t]:
            batches.remove(b)
            acct = accounts.setdefault(b[1], SimpleNamespace(next_step=0, stream=0,
                                                             durable_step=0))
            assert b[2] == acct.next_step, "a gap or a step back"
            acct.next_step = b[2] + b[3]
            total += b[3]
        owed = max(0, total - updates)
        worst = max(worst, owed)
        busy += owed >= rate
        updates += min(owed, rate)
        if t % 500 == 250:
            checkpoint = (total, updates, {i: SimpleNamespace(**vars(a))
                                           for i, a in accounts.items()})
        if t % 5 == 0:
            payload = ledger.receipts(
                incarnation=incarnation, updates=updates, owed_updates=owed,
                headroom=max(0, max_behind + updates - total), budget=max_behind,
                live=list(range(n_actors)), accounts=accounts).encode()
            last_receipt = max(last_receipt, t + int(rng.integers(1, receipt_delay + 1)))
            in_transit.append((last_receipt, payload))
        for r in [r for r in in_transit if r[0] <= t]:
            in_transit.remove(r)
            msg = decode_receipts(r[1])
            for i, th in enumerate(throttles):
                if th.on_receipts(msg, made[i], float(t)) or not synced[i]:
                    cursor[i], synced[i] = th.acked, True  # send again from there
        for i, th in enumerate(throttles):
            k = 0  # steps taken this tick
            for _ in range(int(rng.integers(0, 8))):
                if th.held(made[i], k):
                    break
                k += 1
            made[i] += k
            end = min(made[i], th.limit if th.limit is not None else made[i])
            if synced[i] and end > cursor[i] and th.may_send(end):
                last_arrival[i] = max(last_arrival[i], t + int(rng.integers(1, batch_delay + 1)))
                batches.append((last_arrival[i], i, cursor[i], end - cursor[i]))
                cursor[i] = end
    assert worst <= max_behind
    assert min(made) > 0.15 * updates, "an actor starved"
    if receipt_delay + batch_delay < max_behind / rate:
        assert busy > 0.95 * 6000, "the learner starved"
    if restart_at is not None:
        assert all(th.incarnations == 2 for th in throttles)
    lag = [made[i] - accounts[i].next_step for i in range(n_actors)]
    assert max(lag) <= max_behind, "an actor's steps never reached the learner"


def test_credit_ledger_caps_rebases_restarts_and_forgets_leavers():
    ledger = CreditLedger()
    accts = {0: SimpleNamespace(next_step=100, stream=0, durable_step=0),
             1: SimpleNamespace(next_step=50, stream=0, durable_step=0)}
    # Free headroom is shared, each share capped.
    assert ledger.allocate([0, 1], accts, headroom=1000, cap=60) == {0: 60, 1: 60}
    # Nothing more while the headroom is spoken for; what is received frees it again.
    assert ledger.allocate([0, 1], accts, headroom=120, cap=60) == {0: 60, 1: 60}
    accts[0].next_step = 130  # 30 of actor 0's arrived: headroom down by 30 too
    assert ledger.allocate([0, 1], accts, headroom=90, cap=60) == {0: 30, 1: 60}
    assert ledger.allocate([0, 1], accts, headroom=200, cap=60) == {0: 60, 1: 60}
    # Actor 1 restarted (a new stream, steps from 0): its grant starts again from there.
    accts[1] = SimpleNamespace(next_step=64, stream=7, durable_step=0)
    assert ledger.allocate([0, 1], accts, headroom=60, cap=60) == {0: 60, 1: 0}
    # Actor 0 left: its grant is forgotten; actor 2, unknown so far, gets a share.
    assert ledger.allocate([1, 2], accts, headroom=200, cap=60) == {1: 60, 2: 60}
    assert 0 not in ledger.grants
    # A stream seen beyond its grant (a restarted learner's gap): credit from there.
    accts[2] = SimpleNamespace(next_step=5000, stream=0, durable_step=0)
    assert ledger.allocate([1, 2], accts, headroom=60, cap=60) == {1: 60, 2: 0}
    # The cap shrinks (more actors): no credit reported above it, whatever was granted.
    assert ledger.allocate([1, 2], accts, headroom=500, cap=20) == {1: 20, 2: 20}
    assert ledger.grants[1] - accts[1].next_step == 60  # still counted as outstanding


def test_throttle_steps_within_credit_with_hysteresis_and_new_incarnations():
    th = Throttle(3, batch_capacity=16, max_in_flight=0, credit_limited=True, now=0.0,
                  stream=9)
    assert th.held(0, 0), "no credit before the learner's first receipts"
    assert not th.may_send(16), "nothing is sent before the learner has a row of ours"
    assert not th.on_receipts(receipts({3: (0, 40, 0, 9)}, cap=40), made=0, now=1.0)
    assert (th.incarnations, th.last_receipt, th.chunk) == (1, 1.0, 16)  # min(batch, cap/2)
    assert not th.held(0, 0) and not th.held(0, 39)  # credit for a chunk: steps on...
    assert th.held(0, 40)  # ... up to next_step + credit
    assert th.may_send(40) and not th.may_send(41)
    assert th.held(30, 0), "held: resumes only with credit for a whole chunk"
    assert not th.held(24, 0) and not th.held(30, 0)  # ... then steps to the limit again
    th.on_receipts(receipts({2: (5, 9)}), made=40, now=2.0)  # no row of ours: no credit
    assert (th.acked, th.limit, th.seen) == (0, 0, False) and th.held(40, 0)
    th.on_receipts(receipts({3: (40, 0, 0, 9)}, headroom=NO_LIMIT), made=40, now=3.0)
    assert th.limit is None and not th.held(10_000, 0)  # the learner sets no limit
    # A restarted learner: its counts start from its checkpoint (next_step 10 < 100
    # made); a True says send again from there and take its weights.
    assert th.on_receipts(receipts({3: (10, 5, 8, 9)}, incarnation=2), made=100, now=4.0)
    assert (th.incarnations, th.acked, th.durable, th.limit) == (2, 10, 8, 15)
    assert th.held(100, 0) and th.may_send(15) and not th.may_send(16)
    # Late receipts of the replaced incarnation are ignored.
    assert not th.on_receipts(receipts({3: (90, 50)}, incarnation=1), made=100, now=4.5)
    assert (th.incarnation, th.acked) == (2, 10)
    # A row of another stream from the learner that counted ours (a forged batch on our
    # id): what it said of ours stands; from a new learner: it has nothing of ours yet.
    th.on_receipts(receipts({3: (500, 5, 400, 1)}, incarnation=2), made=120, now=5.0)
    assert (th.acked, th.durable, th.limit) == (10, 8, 15)
    th.on_receipts(receipts({3: (500, 5, 400, 1)}, incarnation=3), made=120, now=5.5)
    assert (th.acked, th.durable, th.limit) == (0, 0, 5)
    # A forged count above ours, or credit above the cap: never more than the cap.
    th.on_receipts(receipts({3: (10**12, 10**9, 0, 9)}, incarnation=3, cap=50), made=120,
                   now=6.0)
    assert (th.acked, th.limit) == (120, 120 + 50)
    limited = Throttle(0, 16, max_in_flight=64, credit_limited=False, now=0.0)
    limited.on_receipts(receipts({0: (10, 0)}), made=74, now=1.0)
    assert not limited.held(74, 0) and limited.held(75, 0)  # 65 made, not received
    assert not Throttle(0, 16, 0, False, 0.0).active


def test_outbox_keeps_batches_until_durable_and_sends_them_again():
    box = Outbox(capacity=100)
    for seq in range(4):
        box.add(seq, seq * 30, 30, bytes(10))
    assert (box.rows, box.nbytes, box.full(), box.full(11)) == (120, 40, True, True)
    sent = []
    while (e := box.next_unsent()) is not None:
        assert not box.sent(e)
        sent.append(e.seq)
    assert sent == [0, 1, 2, 3] and box.unsent_rows == 0
    assert box.prune(65) == 2 and (box.oldest, box.rows) == (60, 60)  # 0 and 1 durable
    box.rewind(75)  # a learner resumed at step 75 (inside batch 2): from batch 2 again
    assert box.next_unsent().seq == 2 and box.sent(box.next_unsent())  # a resend
    assert box.next_unsent().seq == 3 and box.unsent_rows == 30
    box.add(4, 120, 10, bytes(10))  # unsent: a receipt cannot make it go
    box.rewind(10**9)
    assert box.prune(10**9) == 2 and box.oldest == 120  # 2 and 3 went, unsent 4 stays
    assert box.next_unsent() is None  # (rewound past it: a forged receipt sends nothing)


def test_receipts_carry_each_live_actors_credit(running):
    learner, actor, *_ = running
    got: list[Receipts] = []
    sub = actor.declare_subscriber(KEYS.receipts,
                                   lambda s: got.append(decode_receipts(s.payload.to_bytes())))
    token = declare_alive(actor, KEYS, "actor", 7)
    try:
        wait_until(lambda: got and got[-1].of(7)[1] > 0)
        r = got[-1]
        cfg = learner.cfg.learner
        budget = cfg.warmup_steps + cfg.max_behind / cfg.utd_ratio
        assert r.actors_alive == 1 and r.headroom == budget
        assert r.of(7) == (0, budget) and r.credit_cap == budget
        assert r.incarnation == learner.incarnation
    finally:
        token.undeclare()
        sub.undeclare()


def test_an_actor_takes_the_learners_receipts_and_ignores_malformed_ones(running, endpoint):
    """A real Actor (its env a stand-in: no steps are taken) on its own session: receipts
    that are not valid are counted and ignored in the Zenoh callback; the learner's own
    give it its credit."""
    learner, other, *_ = running
    env = SimpleNamespace(observation_space=gym.spaces.Box(-1, 1, (14,)),
                          action_space=gym.spaces.Box(-1, 1, (2,)), close=lambda: None)
    session = open_session(config(endpoint), "actor")
    agent = Actor(config(endpoint), 5, session, env=env)
    pub = other.declare_publisher(KEYS.receipts)
    try:
        wire = msgpack.unpackb(receipts({5: (0, 3)}).encode())
        forged = [b"", b"\x00junk", Metrics("learner-receipts", {"actor5_credit": 9}).encode(),
                  msgpack.packb({**wire, "credit": {**wire["credit"], "data": bytes(8)[:4]}}),
                  msgpack.packb({**wire, "headroom": -7})]
        time.sleep(0.5)  # the actor's subscription reaches the router
        for payload in forged:
            pub.put(payload)
        wait_until(lambda: agent.stats.receipts_rejected == len(forged))
        budget = learner.credit_budget()
        wait_until(lambda: agent.throttle.limit == budget)
        assert agent.throttle.incarnation == learner.incarnation
        assert agent.stats.learner_alive and agent.stats.learner_incarnations == 1
    finally:
        pub.undeclare()
        agent.close()
        session.close()
