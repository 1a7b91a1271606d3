"""The learner process: transitions in over Zenoh, SAC / DDPG updates, weights out.

Loop, top to bottom (:meth:`Learner.run`):

1. drain ``transitions/*`` (a bounded FIFO; while it is not drained the transport's
   blocking congestion control holds the actors back): decode + validate, account per
   actor (sequence gaps = lost batches), insert into the replay buffer;
2. do the updates owed by the update-to-data ratio:
   ``updates <= utd_ratio * (transitions_added - warmup_steps)``; while more than
   ``learner.max_behind`` are owed, stop draining (the rate limiter);
3. every ``broadcast_every`` updates publish the policy on ``weights`` (versioned by the
   update count) and keep it for ``weights/latest`` queries (late joiners);
4. every second publish ``metrics/learner``; every ``checkpoint_every_s`` checkpoint.

A message that fails validation is counted (per actor and per reason), logged once in a
while, and never reaches the replay buffer.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import zenoh

from learner.agent import Agent
from learner.checkpoint import (checkpoint_path, latest_checkpoint, load_checkpoint,
                                prune_checkpoints, save_checkpoint)
from learner.replay import ReplayBuffer, ReplayError
from protocol.config import RunConfig
from protocol.keys import Keys
from protocol.messages import NO_POLICY, Metrics, PolicyWeights, ProtocolError, decode_transitions
from protocol.session import (AliveWatcher, declare_alive, metrics_publisher,
                              weights_publisher)
from protocol.spaces import ACT_DIM, obs_dim

log = logging.getLogger("zenav.learner")

METRICS_PERIOD_S = 0.5  # also the actors' delivery receipts: keep it short
FIFO_CAPACITY = 8  # batches queued between Zenoh and the main loop: small, so a
# learner that stops draining (rate limiter) holds the actors back quickly
UPDATES_PER_TURN = 16  # updates between two drains of the FIFO (keeps ingest latency low)
KEEP_CHECKPOINTS = 2


def make_agent(cfg: RunConfig, obs_size: int, act_size: int = ACT_DIM) -> Agent:
    """The configured algorithm (``learner.algo``) on ``learner.device``."""
    if cfg.learner.algo == "sac":
        from learner.sac import SAC

        return SAC(obs_size, act_size, cfg.sac, cfg.learner.device)
    from learner.ddpg import DDPG

    return DDPG(obs_size, act_size, cfg.ddpg, cfg.learner.device)


@dataclass
class ActorAccount:
    """What the learner knows of one actor's stream (per actor id)."""

    received: int = 0  # transitions inserted
    batches: int = 0
    rejected: int = 0  # batches rejected
    gaps: int = 0  # sequence gaps seen
    lost: int = 0  # transitions missing in those gaps
    restarts: int = 0  # the actor's sequence started again at 0
    next_seq: int = -1  # -1: nothing seen yet
    next_step: int = 0
    sent_before: int = 0  # transitions of earlier incarnations (before a restart)

    @property
    def sent_seen(self) -> int:
        """Transitions the actor had sent up to its newest batch seen here."""
        return self.sent_before + self.next_step


class Learner:
    """Replay buffer + agent + Zenoh plumbing on an open session."""

    def __init__(self, cfg: RunConfig, session: zenoh.Session, run_dir: str | Path,
                 resume: bool = True) -> None:
        self.cfg, self.session = cfg, session
        self.run_dir = Path(run_dir)
        self.keys = Keys(cfg.run.name)
        lc = cfg.learner
        torch.set_num_threads(lc.threads)
        torch.manual_seed(cfg.run.seed)
        self.obs_dim = obs_dim(cfg)
        self.agent = make_agent(cfg, self.obs_dim)
        self.buffer = ReplayBuffer(lc.replay_capacity, self.obs_dim, ACT_DIM, seed=cfg.run.seed)
        self.accounts: dict[int, ActorAccount] = {}
        self.reject_reasons: Counter[str] = Counter()
        self.rejected = 0
        self.broadcasts = 0
        self.resumed_from: str | None = None
        self._lag_sum = 0.0
        self._lag_rows = 0
        self._last_policy: bytes | None = None
        self._policy_lock = threading.Lock()
        if resume:
            self._resume()

        self._sub = session.declare_subscriber(self.keys.transitions_all,
                                               zenoh.handlers.FifoChannel(FIFO_CAPACITY))
        self._weights = weights_publisher(session, self.keys)
        self._metrics = metrics_publisher(session, self.keys, "learner")
        self._latest = session.declare_queryable(self.keys.weights_latest, self._on_latest)
        self._token = declare_alive(session, self.keys, "learner", 0)
        self._watcher = AliveWatcher(
            session, self.keys, "actor",
            on_join=lambda role, i: log.info("actor %s joined", i),
            on_leave=lambda role, i: log.info("actor %s left", i))

    # -- state --------------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        """Flat ``name -> int`` accounting saved with checkpoints and reloaded on resume."""
        flat = {"broadcasts": self.broadcasts, "rejected": self.rejected}
        flat.update({f"rejected.{reason}": n for reason, n in self.reject_reasons.items()})
        for i, acct in self.accounts.items():
            flat.update({f"actor.{i}.{k}": v for k, v in asdict(acct).items()})
        return flat

    def _restore_counters(self, flat: dict[str, int]) -> None:
        self.broadcasts = int(flat.get("broadcasts", 0))
        self.rejected = int(flat.get("rejected", 0))
        for name, value in flat.items():
            parts = name.split(".")
            if parts[0] == "rejected" and len(parts) == 2:
                self.reject_reasons[parts[1]] = int(value)
            elif parts[0] == "actor" and len(parts) == 3:
                acct = self.accounts.setdefault(int(parts[1]), ActorAccount())
                setattr(acct, parts[2], int(value))

    def _resume(self) -> None:
        path = latest_checkpoint(self.run_dir)
        if path is None:
            return
        state = load_checkpoint(path, self.agent,
                                self.buffer if self.cfg.learner.save_replay else None)
        self._restore_counters(state["counters"])
        self.resumed_from = str(path)
        log.info("resumed from %s: %d updates, %d transitions in the buffer",
                 path.name, self.agent.updates, len(self.buffer))

    def checkpoint(self) -> Path:
        """Write ``checkpoints/ckpt-<updates>.pt`` atomically; keep the newest few."""
        path = save_checkpoint(checkpoint_path(self.run_dir, self.agent.updates), self.agent,
                               self.buffer if self.cfg.learner.save_replay else None,
                               self.counters(), self.cfg)
        prune_checkpoints(self.run_dir, KEEP_CHECKPOINTS)
        return path

    # -- ingest -------------------------------------------------------------------------

    def _reject(self, actor_id: int | None, reason: str, detail: str) -> None:
        self.rejected += 1
        self.reject_reasons[reason] += 1
        if actor_id is not None:
            self.accounts.setdefault(actor_id, ActorAccount()).rejected += 1
        if self.reject_reasons[reason] <= 3 or self.reject_reasons[reason] % 1000 == 0:
            log.warning("rejected a transition batch (%s, %d so far): %s", reason,
                        self.reject_reasons[reason], detail)

    def ingest(self, key: str, payload: bytes) -> int:
        """Validate one ``transitions/<id>`` payload and insert it; returns rows added
        (0 when rejected: counted, logged, buffer untouched)."""
        try:
            kind, key_id = self.keys.parse(key)
        except ProtocolError as exc:
            self._reject(None, "bad_key", str(exc))
            return 0
        key_id = key_id if isinstance(key_id, int) else None
        try:
            msg = decode_transitions(payload)
        except ProtocolError as exc:
            self._reject(key_id, "malformed", str(exc))
            return 0
        if kind != "transitions" or msg.actor_id != key_id:
            self._reject(key_id, "actor_id_mismatch",
                         f"batch of actor {msg.actor_id} on key {key}")
            return 0
        acct = self.accounts.setdefault(msg.actor_id, ActorAccount())
        n = len(msg)
        if msg.seq < acct.next_seq and msg.seq != 0:
            self._reject(msg.actor_id, "stale_seq",
                         f"actor {msg.actor_id} seq {msg.seq} < expected {acct.next_seq}")
            return 0
        try:
            self.buffer.add_batch(msg.obs, msg.action, msg.reward, msg.next_obs,
                                  msg.terminated, msg.actor_id, msg.policy_version)
        except ReplayError as exc:
            self._reject(msg.actor_id, "invalid_values", str(exc))
            return 0
        if acct.next_seq >= 0 and msg.seq == 0 and acct.next_seq > 0:
            acct.restarts += 1  # a new incarnation of this actor id
            acct.sent_before += acct.next_step
            acct.next_step = 0
            log.info("actor %d restarted its stream", msg.actor_id)
        elif msg.seq > max(acct.next_seq, 0):
            acct.gaps += 1
            acct.lost += max(0, msg.first_step - acct.next_step)
        acct.next_seq, acct.next_step = msg.seq + 1, msg.first_step + n
        acct.received += n
        acct.batches += 1
        acted = msg.policy_version[msg.policy_version != NO_POLICY]
        if acted.size:
            self._lag_sum += float((self.agent.updates - acted).sum())
            self._lag_rows += int(acted.size)
        return n

    def drain(self, max_batches: int = FIFO_CAPACITY) -> int:
        """Ingest up to ``max_batches`` queued payloads; returns batches taken."""
        taken = 0
        while taken < max_batches:
            sample = self._sub.try_recv()
            if sample is None:
                break
            self.ingest(str(sample.key_expr), sample.payload.to_bytes())
            taken += 1
        return taken

    # -- updates and weights ------------------------------------------------------------

    def owed_updates(self) -> int:
        lc = self.cfg.learner
        if len(self.buffer) < max(lc.warmup_steps, lc.batch_size, 1):
            return 0
        allowed = int(lc.utd_ratio * (self.buffer.total_added - lc.warmup_steps))
        return max(0, allowed - self.agent.updates)

    def update(self, n: int) -> None:
        lc = self.cfg.learner
        for _ in range(n):
            self.agent.update(self.buffer.sample_torch(lc.batch_size, self.agent.device))
            if self.agent.updates % lc.broadcast_every == 0:
                self.broadcast()

    def broadcast(self) -> None:
        """Publish the current policy (version = update count) on ``weights``."""
        policy = self.agent.export_policy(self.cfg.hash(), version=self.agent.updates)
        payload = PolicyWeights.from_exported(policy, self.agent.updates).encode()
        with self._policy_lock:
            self._last_policy = payload
        self._weights.put(payload)
        self.broadcasts += 1

    def _on_latest(self, query: zenoh.Query) -> None:  # Zenoh thread
        with self._policy_lock:
            payload = self._last_policy
        if payload is None:
            query.reply_err(b"no weights yet: the learner is still warming up")
        else:
            query.reply(self.keys.weights_latest, payload)

    # -- metrics ------------------------------------------------------------------------

    def metrics(self, updates_per_s: float, final: bool = False) -> dict[str, Any]:
        received = sum(a.received for a in self.accounts.values())
        values: dict[str, Any] = {
            "updates": self.agent.updates, "updates_per_s": updates_per_s,
            "buffer_size": len(self.buffer), "transitions_received": received,
            "transitions_sent_seen": sum(a.sent_seen for a in self.accounts.values()),
            "transitions_lost": sum(a.lost for a in self.accounts.values()),
            "sequence_gaps": sum(a.gaps for a in self.accounts.values()),
            "transitions_rejected": self.rejected, "weight_versions": self.broadcasts,
            "weight_version": self.agent.updates if self.broadcasts else NO_POLICY,
            "policy_lag_updates": self._lag_sum / self._lag_rows if self._lag_rows else 0.0,
            "actors_alive": len(self._watcher.members()), "final": final,
        }
        self._lag_sum, self._lag_rows = 0.0, 0
        for reason, count in self.reject_reasons.items():
            values[f"rejected_{reason}"] = count
        for i, a in self.accounts.items():
            values.update({f"actor{i}_received": a.received, f"actor{i}_next_step": a.next_step,
                           f"actor{i}_gaps": a.gaps,
                           f"actor{i}_lost": a.lost, f"actor{i}_rejected": a.rejected,
                           f"actor{i}_restarts": a.restarts})
        values.update(self.agent.metrics())
        return values

    def publish_metrics(self, values: dict[str, Any]) -> None:
        self._metrics.put(Metrics("learner", values).encode())

    # -- the loop -----------------------------------------------------------------------

    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Run until ``stop`` is set; then drain what is in flight, checkpoint, report."""
        lc = self.cfg.learner
        last_metrics = last_ckpt = time.monotonic()
        updates_at_metrics = self.agent.updates
        while not stop.is_set():
            owed = self.owed_updates()
            took = 0 if (lc.max_behind and owed > lc.max_behind) else self.drain()
            owed = self.owed_updates()
            if owed:
                self.update(min(owed, UPDATES_PER_TURN))
            elif not took:
                time.sleep(0.001)
            now = time.monotonic()
            if now - last_metrics >= METRICS_PERIOD_S:
                rate = (self.agent.updates - updates_at_metrics) / (now - last_metrics)
                self.publish_metrics(self.metrics(rate))
                last_metrics, updates_at_metrics = now, self.agent.updates
            if now - last_ckpt >= lc.checkpoint_every_s:
                self.checkpoint()
                last_ckpt = now
        return self.shutdown()

    def shutdown(self) -> dict[str, Any]:
        """Drain the queue, do the owed updates, checkpoint, publish final metrics."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            if not self.drain():
                time.sleep(0.05)
                if not self.drain():
                    break
        self.update(min(self.owed_updates(), 10_000))
        path = self.checkpoint()
        policy = self.agent.export_policy(self.cfg.hash(), version=self.agent.updates)
        policy.save(self.run_dir / "policy.npz")
        final = self.metrics(0.0, final=True)
        final["checkpoint"] = path.name
        self.publish_metrics(final)
        (self.run_dir / "learner.json").write_text(json.dumps(
            {**final, "resumed_from": self.resumed_from},
            indent=2, default=float))
        return final

    def close(self) -> None:
        for thing in (self._watcher, self._sub, self._latest, self._token, self._weights,
                      self._metrics):
            try:
                thing.undeclare()
            except Exception:  # the session may already be closing
                pass


def run_learner(config_toml: str, run_dir: str, handle_sigint: bool = False) -> None:
    """Spawn target: run the learner until SIGTERM (and Ctrl-C when standalone)."""
    from protocol.config import config_from_toml
    from protocol.session import open_session

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = config_from_toml(config_toml)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, (lambda *_: stop.set()) if handle_sigint else signal.SIG_IGN)
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    session = open_session(cfg, "learner")
    learner = None
    try:
        learner = Learner(cfg, session, run_dir)
        if cfg.learner.warm_start:
            warm_start(learner, cfg.learner.warm_start)
        final = learner.run(stop)
        log.info("learner stopped: %d updates, %d transitions received, %d rejected",
                 final["updates"], final["transitions_received"], final["transitions_rejected"])
    finally:
        if learner is not None:
            learner.close()
        session.close()


def warm_start(learner: Learner, path: str) -> int:
    """Fill the replay buffer from the transitions recorded in an MCAP file."""
    from protocol.mcap_log.reader import load_transitions

    added = 0
    for batch in load_transitions(path):
        try:
            added += learner.buffer.add_batch(batch.obs, batch.action, batch.reward,
                                              batch.next_obs, batch.terminated,
                                              batch.actor_id, batch.policy_version)
        except ReplayError as exc:
            learner._reject(batch.actor_id, "invalid_values", str(exc))
    log.info("warm start: %d transitions from %s", added, path)
    return added


__all__ = ["Learner", "ActorAccount", "make_agent", "run_learner", "warm_start"]
