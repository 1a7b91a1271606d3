"""Hostile input that passes validation, kept as a regression suite: the probes of an
outside tester against a real learner process (and a real actor) over real Zenoh on
loopback, each with what must hold now.

- Sequence jump: a batch on ``transitions/0`` with ``seq = 10**6, first_step = 10**12``
  locked the real actor 0 out, made ``transitions_lost`` read ~10**12 and let the
  receipts grant unlimited credit. Now it is rejected and moves nothing; a forged
  jump inside the window, or a forged new stream, is undone by the actor's next batch.
- Finite extremes: batches with ``reward = 3e38`` or ``obs = 1e38`` (finite float32)
  made the critic loss infinite and killed the learner. Now they, and values the
  protocol allows but the learner's own bounds do not, are ``out_of_bounds``; nothing
  absurd reaches the replay buffer or a checkpoint.
- Id exhaustion: 512 one-row batches of made-up actor ids filled the account table,
  so a real new actor was rejected, and the checkpoint kept them. Now ids without a
  liveliness token are not admitted, silent ones are retired for live ones, and only
  accounts of ids that sent a valid batch are checkpointed.

Losses across a learner crash are in ``tests/test_faults.py``
(``test_learner_sigkill_loses_nothing_and_keeps_its_rejections``).
"""

from __future__ import annotations

import re
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from test_faults_harness import Observer, Roles, fast_config, valid_batch

from deploy.runtime.config import RunConfig
from deploy.runtime.session import (
    declare_alive,
    open_session,
    transitions_publisher,
    wait_matching,
)
from learner import make_agent
from learner.checkpoint import checkpoint_counters, latest_checkpoint, load_checkpoint
from learner.ingest import MAX_ACTOR_ACCOUNTS, Ingest, IngestLimits
from learner.replay import ReplayBuffer
from protocol.keys import Keys
from protocol.messages import TransitionBatch, decode_transitions
from protocol.spaces import ACT_DIM, obs_bounds, obs_dim

STARTUP_S = 90  # a role's first metrics, on a loaded 2-core machine
BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK}  # lossless session.put


def batch(actor_id: int, seq: int, n: int = 16, **kw) -> TransitionBatch:
    return valid_batch(actor_id, seq, n, **kw)


def smuggle(msg: TransitionBatch, **values: float) -> bytes:
    """``msg`` on the wire with one entry of each named field set to a value (past the
    sender's own checks, as a hostile sender would)."""
    wire = msgpack.unpackb(msg.encode())
    for name, value in values.items():
        array = getattr(msg, name).copy()
        array.flat[3] = value
        wire[name]["data"] = array.tobytes()
    return msgpack.packb(wire, use_bin_type=True)


class Tap:
    """The newest batch an actor put on ``transitions/<id>``, as anyone on the bus can
    read it without access control: what a forger copies."""

    def __init__(self, session, keys: Keys, actor_id: int) -> None:
        self.newest: TransitionBatch | None = None
        self.batches = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.transitions(actor_id), self._on)

    def _on(self, sample) -> None:
        msg = decode_transitions(sample.payload.to_bytes())
        with self._lock:
            self.newest, self.batches = msg, self.batches + 1

    def get(self) -> TransitionBatch:
        with self._lock:
            assert self.newest is not None
            return self.newest

    def close(self) -> None:
        self._sub.undeclare()


def per_actor(m: dict, name: str) -> dict[int, int]:
    return {int(k[5:-len(name) - 1]): v for k, v in m.items()
            if re.fullmatch(rf"actor\d+_{name}", k)}


def run_config(router: str, run: str) -> tuple[RunConfig, Keys]:
    """A fault-test run named ``run`` on ``router``, and its keys."""
    cfg = fast_config(run, [router])
    return cfg, Keys(cfg.run.name)


def test_a_forged_sequence_jump_cannot_hijack_an_actor(router, tmp_path):
    cfg, keys = run_config(router, "h-seq")
    with Roles() as roles, Observer(cfg) as obs:
        roles.learner(cfg, tmp_path / "run")
        roles.actor(cfg, 0)
        attacker = open_session(cfg, "attacker")
        tap = Tap(attacker, keys, 0)
        try:
            obs.wait(lambda: obs.get("learner", "actor0_received", 0) > 300, STARTUP_S,
                     "actor 0 training")
            pub = transitions_publisher(attacker, keys, 0)
            assert wait_matching(pub, 10)
            real = tap.get()
            # 1. The tester's probe: far outside the window, on the actor's own stream.
            pub.put(batch(0, 10**6, first_step=10**12, stream=real.stream).encode())
            obs.wait(lambda: obs.get("learner", "rejected_seq_out_of_window") == 1, 30,
                     "the far jump rejected")
            # 2. A plausible jump inside the window (200 batches, 8 steps each): taken
            # as a gap, then undone by the actor's next batch.
            real = tap.get()
            pub.put(batch(0, real.seq + 201, first_step=real.first_step + len(real)
                          + 1600, stream=real.stream).encode())
            obs.wait(lambda: obs.get("learner", "actor0_conflicts") == 1, 30,
                     "the in-window jump undone")
            # 3. A forged new stream far ahead: undone the same way.
            pub.put(batch(0, 10**6, first_step=10**12, stream=real.stream + 1).encode())
            obs.wait(lambda: obs.get("learner", "actor0_conflicts") == 2, 30,
                     "the forged stream undone")
            got = obs.get("learner", "actor0_received")
            obs.wait(lambda: obs.get("learner", "actor0_received") > got + 300, 30,
                     "actor 0 to go on")
        finally:
            tap.close()
            attacker.close()
        m = obs.latest["learner"]
        assert m["transitions_lost"] == 0 and m["sequence_gaps"] == 0
        assert m["actor0_restarts"] == 0 and m["transitions_conflicting"] == 16 + 16
        assert m["transitions_sent_seen"] == m["transitions_received"]
        assert m["owed_updates_max"] <= cfg.learner.max_behind
        assert m["transitions_rejected"] == 1
        assert m["actor0_next_step"] < 10**7  # the actor's own count, not the forged 10**12


def test_finite_extremes_never_reach_the_replay_buffer(router, tmp_path):
    run_dir = tmp_path / "run"
    cfg, keys = run_config(router, "h-values")
    with Roles() as roles, Observer(cfg) as obs:
        learner = roles.learner(cfg, run_dir)
        roles.actor(cfg, 0)
        attacker = open_session(cfg, "attacker")
        token = declare_alive(attacker, keys, "actor", 7)  # a live id, as a forger's is
        try:
            obs.wait(lambda: obs.get("learner", "updates", 0) > 50, STARTUP_S, "training")
            pub = transitions_publisher(attacker, keys, 7)
            assert wait_matching(pub, 10)
            pub.put(batch(7, 0).encode())  # a valid batch first: actor 7 is accounted
            obs.wait(lambda: obs.get("learner", "actor7_received") == 16, 10, "batch 0")
            low, high = obs_bounds(cfg.env.n_beams)
            hostile = [smuggle(batch(7, 1), reward=3e38) for _ in range(4)]  # the probe
            hostile += [smuggle(batch(7, 1), obs=1e38) for _ in range(4)]
            hostile += [smuggle(batch(7, 1), next_obs=-3.4e38, reward=-3.4e38)]
            # Inside the protocol's bounds, outside the learner's own.
            hostile += [batch(7, 1, reward=np.full(16, 5e3, np.float32)).encode(),
                        batch(7, 1, obs=np.full((16, 14), high[0] + 1.0,
                                                np.float32)).encode(),
                        smuggle(batch(7, 1), next_obs=low[0] - 0.5)]
            for payload in hostile:
                pub.put(payload)
            obs.wait(lambda: obs.get("learner", "rejected_out_of_bounds") == len(hostile),
                     10, f"{len(hostile)} out_of_bounds")
            updates = obs.get("learner", "updates")
            obs.wait(lambda: obs.get("learner", "updates") > updates + 50, 30,
                     "training to go on")
            pub.put(batch(7, 1).encode())  # and actor 7's next valid batch goes in
            obs.wait(lambda: obs.get("learner", "actor7_received") == 32, 10, "batch 1")
        finally:
            token.undeclare()
            attacker.close()
        m = obs.latest["learner"]
        assert m["transitions_rejected"] == len(hostile) and m["actor7_rejected"] == len(
            hostile)
        assert np.isfinite(m["critic_loss"]) and abs(m["critic_loss"]) < 1e6
        assert roles.stop(learner) == 0  # a clean shutdown: drains, checkpoints
    agent = make_agent(cfg, obs_dim(cfg.env.n_beams), ACT_DIM)
    buffer = ReplayBuffer(cfg.learner.replay_capacity, obs_dim(cfg.env.n_beams), ACT_DIM)
    load_checkpoint(latest_checkpoint(run_dir), agent, buffer, restore_rng=False)
    rows = buffer.sample(len(buffer), np.random.default_rng(0))
    assert np.abs(rows["reward"]).max() <= cfg.learner.reward_limit
    for name in ("obs", "next_obs"):
        assert rows[name].min() >= -1.001 and rows[name].max() <= 1.001, name
    weights = agent.export_policy().weights
    assert all(np.isfinite(w).all() for w in weights.values())


def test_made_up_ids_cannot_exhaust_the_accounts(router, tmp_path):
    run_dir = tmp_path / "run"
    cfg, keys = run_config(router, "h-ids")
    with Roles() as roles, Observer(cfg) as obs:
        learner = roles.learner(cfg, run_dir)
        obs.wait(lambda: obs.alive("learner") == [0], STARTUP_S, "the learner")
        attacker = open_session(cfg, "attacker")
        try:
            # The probe: 512 one-row batches of made-up ids, no liveliness token.
            for i in range(1000, 1000 + MAX_ACTOR_ACCOUNTS):
                attacker.put(keys.transitions(i), batch(i, 0, n=1).encode(), **BLOCK)
            obs.wait(lambda: obs.get("learner", "rejected_not_alive") == MAX_ACTOR_ACCOUNTS,
                     30, "512 not_alive")
            assert not per_actor(obs.latest["learner"], "received")
            # Made-up ids with tokens too: the table fills, the rest is refused...
            tokens = [declare_alive(attacker, keys, "actor", i) for i in range(2000, 2520)]
            obs.wait(lambda: obs.get("learner", "actors_alive") == 520, 30, "520 tokens")
            for i in range(2000, 2520):
                attacker.put(keys.transitions(i), batch(i, 0, n=1).encode(), **BLOCK)
            obs.wait(lambda: obs.get("learner", "rejected_too_many_actors") == 8, 30,
                     "the table full")
            # ... until their tokens go: then their accounts make room for real actors.
            for t in tokens:
                t.undeclare()
        finally:
            attacker.close()
        obs.wait(lambda: obs.get("learner", "actors_alive") == 0, 30, "the tokens gone")
        roles.actor(cfg, 0)
        obs.wait(lambda: obs.get("learner", "actor0_received", 0) > 200, STARTUP_S,
                 "a real actor admitted")
        m = obs.latest["learner"]
        assert len(per_actor(m, "received")) == MAX_ACTOR_ACCOUNTS
        assert m["transitions_received"] >= 512 + 200  # the retired one's row still counted
        assert roles.stop(learner) == 0
    counters = checkpoint_counters(latest_checkpoint(run_dir))
    ids = {int(k.split(".")[1]) for k in counters if k.startswith("actor.")}
    assert 0 in ids and not ids & set(range(1000, 1000 + MAX_ACTOR_ACCOUNTS))
    assert counters["retired.received"] == 1 and counters["rejected.not_alive"] == 512


# -- the ingest's stream rules, on bytes -------------------------------------------------

KEYS = Keys("unit")


def ingest(window: int = 8) -> Ingest:
    low, high = obs_bounds(10)
    limits = IngestLimits(seq_window=window, max_rows=16, reward_limit=1000.0,
                          obs_low=np.array(low, np.float32) - 1e-3,
                          obs_high=np.array(high, np.float32) + 1e-3)
    return Ingest(KEYS, ReplayBuffer(4096, 14, 2), limits)


def put(ing: Ingest, msg: TransitionBatch) -> int:
    return ing.ingest(KEYS.transitions(msg.actor_id), msg.encode())


@pytest.mark.parametrize("seq,first,reason", [
    (2 + 9, 2 * 16 + 9 * 16, "seq_out_of_window"),  # 9 batches skipped > window 8
    (2 + 3, 2 * 16 + 2, "bad_step"),  # 3 batches skipped, only 2 steps missing
    (2 + 3, 2 * 16 + 3 * 16 + 1, "bad_step"),  # more steps than 3 batches hold
    (2, 2 * 16 + 1, "bad_step"),  # the next seq, another step
    (1, 16, "stale_seq")])
def test_implausible_batches_move_nothing(seq, first, reason):
    ing = ingest()
    put(ing, batch(0, 0)), put(ing, batch(0, 1))
    before = dict(vars(ing.accounts[0]))
    assert put(ing, batch(0, seq, first_step=first)) == 0
    assert ing.reject_reasons == {reason: 1}
    assert vars(ing.accounts[0]) == {**before, "rejected": 1}
    assert put(ing, batch(0, 2)) == 16 and ing.accounts[0].gaps == 0  # the actor goes on


def test_plausible_gaps_count_their_losses_and_discontinuities_can_be_undone():
    ing = ingest()
    put(ing, batch(0, 0)), put(ing, batch(0, 1))
    assert put(ing, batch(0, 5, first_step=5 * 16)) == 16  # 3 batches missed: a gap
    assert (ing.accounts[0].gaps, ing.accounts[0].lost) == (1, 48)
    assert put(ing, batch(0, 6, first_step=6 * 16)) == 16  # confirmed
    assert put(ing, batch(0, 2)) == 0  # now batch 2 is stale
    # Forged: a jump ahead, then the real actor's next batch: the jump is undone.
    assert put(ing, batch(0, 10, first_step=10 * 16)) == 16
    assert put(ing, batch(0, 7)) == 16
    a = ing.accounts[0]
    assert (a.gaps, a.lost, a.conflicts, a.conflicting, a.received) == (1, 48, 1, 16, 80)
    assert (a.next_seq, a.next_step) == (8, 8 * 16) and a.sent_seen == a.received + a.lost
    # A new stream (a restarted actor): steps from 0; a late batch of the old one undoes
    # it only while it is unconfirmed.
    assert put(ing, batch(0, 0, stream=5)) == 16 and ing.accounts[0].restarts == 1
    assert put(ing, batch(0, 1, stream=5)) == 16
    assert put(ing, batch(0, 8)) == 0 and ing.reject_reasons["stale_stream"] == 1
    a = ing.accounts[0]
    assert (a.stream, a.next_seq, a.restarts, a.sent_before) == (5, 2, 1, 8 * 16)
    # A first batch far into a stream (a learner that never saw its start): counted from
    # there, no made-up loss.
    assert put(ing, batch(1, 10**6, first_step=10**12, stream=3)) == 16
    assert (ing.accounts[1].lost, ing.accounts[1].sent_seen) == (0, 16)


def test_bounds_of_the_learner_and_admission_by_liveliness():
    alive = {0}
    ing = ingest()
    ing.alive = alive.__contains__
    assert put(ing, batch(0, 0, reward=np.full(16, 999.0, np.float32))) == 16
    for bad in (batch(0, 1, reward=np.full(16, 1001.0, np.float32)),
                batch(0, 1, obs=np.full((16, 14), 1.01, np.float32)),
                batch(0, 1, next_obs=np.full((16, 14), -0.01, np.float32))):
        assert put(ing, bad) == 0
    assert ing.reject_reasons == {"out_of_bounds": 3} and ing.accounts[0].rejected == 3
    assert put(ing, batch(1, 0)) == 0 and ing.reject_reasons["not_alive"] == 1
    assert 1 not in ing.accounts and "actor.1.received" not in ing.counters()
    alive.add(1)
    assert put(ing, batch(1, 0)) == 16
    # A full table retires the longest silent id that is gone, keeping its counts.
    ing.accounts.update({i: type(ing.accounts[0])(received=1, batches=1, next_seq=1,
                                                  next_step=1)
                         for i in range(100, 100 + MAX_ACTOR_ACCOUNTS - 2)})
    alive.add(2)
    total = ing.totals()["transitions_received"]
    assert put(ing, batch(2, 0)) == 16 and len(ing.accounts) == MAX_ACTOR_ACCOUNTS
    assert ing.totals()["transitions_received"] == total + 16
    assert ing.retired.received == 1
    restored = ingest()
    restored.restore(ing.counters())
    assert restored.totals() == ing.totals()
    assert all(a.durable_step == a.next_step for a in restored.accounts.values())
