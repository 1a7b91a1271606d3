"""The learner process: transitions in over Zenoh, SAC / DDPG updates, weights out.

Loop, top to bottom (:meth:`Learner.run`):

1. drain ``transitions/*`` (a bounded FIFO; while it is not drained the transport's
   blocking congestion control holds the actors back): decode + validate, account per
   actor (:mod:`learner.ingest`), insert into the replay buffer;
2. do the updates owed by the update-to-data ratio:
   ``updates <= utd_ratio * (transitions_added - warmup_steps)``;
3. every ``broadcast_every`` updates publish the policy on ``weights`` (versioned by the
   update count) and keep it for ``weights/latest`` queries (late joiners);
4. every RECEIPTS_PERIOD_S (also between two updates of a turn) publish the small
   ``receipts`` (:class:`protocol.messages.Receipts`): per actor the next step expected
   (delivery receipts) and its credit, the owed updates, the *headroom* and the number
   of live actors; every METRICS_PERIOD_S the full ``metrics/learner``; every
   ``checkpoint_every_s`` checkpoint, and sooner (:meth:`Learner.durability_due`) when
   an actor waits for its transitions to be checkpointed.

The rate limiter is credit based (:mod:`learner.credit`): the headroom is how many more
transitions the learner can take before it owes more than ``learner.max_behind``
updates, and each live actor may run ahead of its own receipt by at most its share of
it, so all that the actors have sent, in flight or not, keeps the owed count within
``max_behind`` however stale a receipt is. The learner itself always drains, so
nothing waits in the transport.

A message that fails validation is counted (per actor and per reason), logged once in a
while, and never reaches the replay buffer. The rejection counts are also written to
``checkpoints/rejections.json`` (before each metrics message that reports them), so
they outlive a crash between two checkpoints.

Restarts: a learner started on a run directory resumes from the newest checkpoint there
(networks, targets, optimisers, alpha, update count, replay buffer, per-actor accounts)
and broadcasts its weights at once. Its receipts and metrics carry ``incarnation``
(microseconds since the epoch at start) so actors can tell a restarted learner from the
one they knew: its weight versions and delivery receipts start again from the
checkpoint's counts. Nothing it had received is lost with the old process: the
receipts tell each actor how far the newest checkpoint holds its stream
(``durable_step``), the actor keeps every batch beyond that, and sends them again from
the restored ``next_step`` (:mod:`actors.outbox`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
import zenoh

from deploy.runtime.config import RunConfig, config_from_toml
from deploy.runtime.session import (
    ROUTER_WAIT_S,
    AliveWatcher,
    declare_alive,
    metrics_publisher,
    open_session,
    receipts_publisher,
    role_stop_event,
    transitions_subscriber,
    weights_publisher,
)
from learner import make_agent
from learner.agent import Agent
from learner.checkpoint import (
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    load_rejections,
    prune_checkpoints,
    save_checkpoint,
    save_rejections,
)
from learner.credit import CreditLedger
from learner.ingest import Ingest, IngestLimits
from learner.replay import ReplayBuffer
from protocol.keys import Keys
from protocol.messages import (
    NO_LIMIT,
    NO_POLICY,
    BoundsError,
    Metrics,
    PolicyWeights,
    ProtocolError,
    Receipts,
    TransitionBatch,
)
from protocol.spaces import ACT_DIM, obs_dim

TransitionSource = Callable[[str], Iterable[TransitionBatch]]
"""Reads the transition batches recorded in a log file (``learner.warm_start``)."""

log = logging.getLogger("zenav.learner")

METRICS_PERIOD_S = 0.5
RECEIPTS_PERIOD_S = 0.1  # receipts: the actors' credit; keep it short
FIFO_CAPACITY = 8  # batches queued between Zenoh and the main loop: small, so a
# learner that stops draining (rate limiter) holds the actors back quickly
UPDATES_PER_TURN = 16  # updates between two drains of the FIFO (keeps ingest latency low)
IDLE_S = 1.0  # an actor silent this long with transitions not checkpointed (it finished,
# or its outbox is full): checkpoint, so that it may stop or go on
CHECKPOINT_GAP_S = 2.0  # the least time between two checkpoints made for durability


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
        self.obs_dim = obs_dim(cfg.env.n_beams)
        terminal = max(abs(cfg.reward.r_arrive), abs(cfg.reward.r_collision))
        if terminal > lc.reward_limit:
            raise ValueError(f"learner.reward_limit {lc.reward_limit:g} is below the "
                             f"configured terminal reward {terminal:g} (reward.r_arrive / "
                             f"r_collision): every such transition would be rejected")
        self.agent: Agent = make_agent(cfg, self.obs_dim, ACT_DIM)
        self.buffer = ReplayBuffer(lc.replay_capacity, self.obs_dim, ACT_DIM, seed=cfg.run.seed)
        self._live: set[int] = set()  # actor ids holding a liveliness token
        self.ingest = Ingest(self.keys, self.buffer, IngestLimits.from_config(cfg),
                             alive=self._live.__contains__)
        self.credit = CreditLedger()
        self.broadcasts = 0
        self.incarnation = time.time_ns() // 1000  # tells actors this is a new process
        self.resumed_from: str | None = None
        self.resumed_updates = 0
        self._first_update: tuple[float, int] | None = None  # (time, updates) after the first
        self._last_receipts = 0.0  # time.monotonic() of the last receipts
        self.owed_max = 0  # the most updates owed after a drain, since the first update
        self._owed_sum, self._owed_samples = 0, 0  # owed at each receipt, for the mean
        self._last_policy: bytes | None = None
        self._policy_lock = threading.Lock()
        self._last_checkpoint = time.monotonic()
        self._silent: dict[int, tuple[int, float]] = {}  # actor id -> (its newest batch,
        # since when)
        self._rejections_saved = 0  # ingest.rejected when last written to disk
        self._credit_cap = 0  # of the newest receipts
        if resume:
            self._resume()

        self._sub = transitions_subscriber(session, self.keys, FIFO_CAPACITY)
        self._weights = weights_publisher(session, self.keys)
        self._metrics = metrics_publisher(session, self.keys, "learner")
        self._receipts = receipts_publisher(session, self.keys)
        self._latest = session.declare_queryable(self.keys.weights_latest, self._on_latest)
        self._token = declare_alive(session, self.keys, "learner", 0)
        self._watcher = AliveWatcher(session, self.keys, "actor", on_join=self._actor_joined,
                                     on_leave=self._actor_left)
        if self.resumed_from is not None and self.agent.updates > 0:
            self.broadcast()  # actors holding older weights switch to ours at once

    def _actor_joined(self, role: str, ident: int | str) -> None:  # Zenoh thread
        if isinstance(ident, int):
            self._live.add(ident)
        log.info("actor %s joined", ident)

    def _actor_left(self, role: str, ident: int | str) -> None:  # Zenoh thread
        if isinstance(ident, int):
            self._live.discard(ident)
        log.info("actor %s left", ident)

    # -- state --------------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        """Flat ``name -> int`` state saved with checkpoints and reloaded on resume."""
        return {"broadcasts": self.broadcasts, **self.ingest.counters()}

    def _resume(self) -> None:
        path = latest_checkpoint(self.run_dir)
        if path is None:  # (rejections counted before a first checkpoint are kept)
            self.ingest.restore_rejections(load_rejections(self.run_dir))
            self._rejections_saved = self.ingest.rejected
            return
        state = load_checkpoint(path, self.agent,
                                self.buffer if self.cfg.learner.save_replay else None)
        self.ingest.restore(state["counters"])
        self.ingest.restore_rejections(load_rejections(self.run_dir))
        self._rejections_saved = self.ingest.rejected
        self.broadcasts = int(state["counters"].get("broadcasts", 0))
        self.resumed_from = str(path)
        self.resumed_updates = self.agent.updates
        log.info("resumed from %s: %d updates, %d transitions in the buffer",
                 path.name, self.agent.updates, len(self.buffer))

    def checkpoint(self) -> Path:
        """Write ``checkpoints/ckpt-<updates>.pt`` atomically; keep the newest few. What
        it holds is durable from now on (the receipts' ``durable_step``)."""
        self.save_rejections()
        path = save_checkpoint(checkpoint_path(self.run_dir, self.agent.updates), self.agent,
                               self.buffer if self.cfg.learner.save_replay else None,
                               self.counters(), self.cfg)
        self.ingest.mark_durable()
        self._last_checkpoint = time.monotonic()
        prune_checkpoints(self.run_dir, self.cfg.learner.keep_checkpoints)
        return path

    def save_rejections(self) -> None:
        """Write the rejection counts to ``checkpoints/rejections.json`` if they grew."""
        if self.ingest.rejected != self._rejections_saved:
            save_rejections(self.run_dir, self.ingest.rejections())
            self._rejections_saved = self.ingest.rejected

    def durability_due(self, now: float) -> bool:
        """Whether to checkpoint now (at most every CHECKPOINT_GAP_S) for the actors'
        sake: one has sent half its outbox (``actors.resend_buffer``) since the last
        checkpoint (it would pause once it is full), or a live one with credit to send
        has been silent IDLE_S with transitions not checkpointed (it waits to stop). An
        actor the credit holds back is not waited for: slow updates cost no checkpoints."""
        if now - self._last_checkpoint < CHECKPOINT_GAP_S:
            return False
        due = False
        unlimited = self.headroom() == NO_LIMIT
        chunk = max(1, min(self.cfg.actors.batch_size, self._credit_cap // 2))
        for i, backlog in self.ingest.undurable().items():
            newest = self.ingest.last_batch(i)
            seen, since = self._silent.get(i, (-1, now))
            if newest != seen:
                self._silent[i] = (newest, now)
            elif now - since >= IDLE_S and i in self._live and (
                    unlimited or self.credit.grants.get(i, 0) - self.ingest.accounts[i].next_step
                    >= chunk):
                due = True
            due |= backlog >= self.cfg.actors.resend_buffer // 2
        return due

    # -- ingest -------------------------------------------------------------------------

    def drain(self, max_batches: int = FIFO_CAPACITY) -> int:
        """Ingest up to ``max_batches`` queued payloads; returns batches taken."""
        taken = 0
        while taken < max_batches:
            sample = self._sub.try_recv()
            if sample is None:
                break
            self.ingest.ingest(str(sample.key_expr), sample.payload.to_bytes(),
                               self.agent.updates)
            taken += 1
        return taken

    # -- updates and weights ------------------------------------------------------------

    def _warmup_target(self) -> int:
        """Transitions in the buffer before the first update (the warm-up, and a batch)."""
        lc = self.cfg.learner
        return max(lc.warmup_steps, lc.batch_size, 1)

    def owed_updates(self) -> int:
        """Updates the update-to-data ratio asks for and not yet done. Rows of a batch
        another sender forged on an actor's id (``conflicting``) are in the buffer but owe
        nothing: the actors' credit never covered them, so the bound holds through them."""
        lc = self.cfg.learner
        if len(self.buffer) < self._warmup_target():
            return 0
        forged = self.ingest.conflicting()
        allowed = int(lc.utd_ratio * (self.buffer.total_added - forged - lc.warmup_steps))
        return max(0, allowed - self.agent.updates)

    def headroom(self) -> int:
        """Transitions this learner can still take before it owes more than
        ``learner.max_behind`` updates; NO_LIMIT (-1) when there is no limit
        (``max_behind`` 0 or ``utd_ratio`` 0). Before the first update: what is left of
        the warm-up plus the whole budget."""
        lc = self.cfg.learner
        if lc.max_behind <= 0 or lc.utd_ratio <= 0:
            return NO_LIMIT
        if len(self.buffer) < self._warmup_target():
            return self.credit_budget()
        limit = lc.warmup_steps + (lc.max_behind + self.agent.updates) / lc.utd_ratio
        return max(0, int(limit) - self.buffer.total_added)

    def credit_budget(self) -> int:
        """The headroom of a learner that owes nothing: ``max_behind / utd_ratio``
        (plus what is left of the warm-up); the actors' shares are capped at 1/N of it."""
        lc = self.cfg.learner
        return (max(0, self._warmup_target() - len(self.buffer))
                + int(lc.max_behind / max(lc.utd_ratio, 1e-9)))

    def update(self, n: int) -> None:
        lc = self.cfg.learner
        for _ in range(n):
            self.agent.update(self.buffer.sample_torch(lc.batch_size, self.agent.device))
            if self._first_update is None:  # after it: the compiled backend compiles in it
                self._first_update = (time.monotonic(), self.agent.updates)
            if self.agent.updates % lc.broadcast_every == 0:
                self.broadcast()
            self.maybe_publish_receipts()

    def broadcast(self) -> None:
        """Publish the current policy (version = update count) on ``weights``."""
        policy = self.agent.export_for(self.cfg, version=self.agent.updates)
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

    # -- receipts and metrics -----------------------------------------------------------

    def receipts(self) -> Receipts:
        """``receipts``: what the actors' rate limiter needs, small enough to go out
        every RECEIPTS_PERIOD_S: per actor its next step expected and its credit, the
        credit cap, the owed updates and the headroom (NO_LIMIT: no limit)."""
        owed = self.owed_updates()
        if self._first_update is not None:
            self._owed_sum += owed
            self._owed_samples += 1
        live = [i for _, i in self._watcher.members() if isinstance(i, int)]
        receipts = self.credit.receipts(
            incarnation=self.incarnation, updates=self.agent.updates, owed_updates=owed,
            headroom=self.headroom(), budget=self.credit_budget(), live=live,
            accounts=self.ingest.accounts)
        self._credit_cap = receipts.credit_cap
        return receipts

    def publish_receipts(self) -> None:
        self._last_receipts = time.monotonic()
        self._receipts.put(self.receipts().encode())

    def maybe_publish_receipts(self) -> None:
        """Receipts if RECEIPTS_PERIOD_S has passed since the last ones."""
        if time.monotonic() - self._last_receipts >= RECEIPTS_PERIOD_S:
            self.publish_receipts()


    def metrics(self, updates_per_s: float, final: bool = False) -> dict[str, Any]:
        values: dict[str, Any] = {
            "updates": self.agent.updates, "updates_per_s": updates_per_s,
            "buffer_size": len(self.buffer), "weight_versions": self.broadcasts,
            "weight_version": self.agent.updates if self.broadcasts else NO_POLICY,
            "policy_lag_updates": self.ingest.take_policy_lag(),
            "updates_per_s_mean": self._mean_update_rate(),
            "owed_updates": self.owed_updates(), "owed_updates_max": self.owed_max,
            "owed_updates_mean": self._owed_sum / max(self._owed_samples, 1),
            "headroom": self.headroom(),
            "actors_alive": len(self._watcher.members()), "final": final,
            "incarnation": self.incarnation, "pid": os.getpid(),
            "resumed_updates": self.resumed_updates,
            "updates_skipped": self.agent.skipped_updates,  # non-finite: learner.agent
            **self.ingest.metrics()}
        values.update(self.agent.metrics())
        return values

    def _mean_update_rate(self) -> float:
        """Updates per second since this process's first update ended."""
        if self._first_update is None:
            return 0.0
        t0, u0 = self._first_update
        return (self.agent.updates - u0) / max(time.monotonic() - t0, 1e-9)

    def publish_metrics(self, values: dict[str, Any]) -> None:
        self.save_rejections()  # what a metrics message reports outlives a crash
        self._metrics.put(Metrics("learner", values).encode())

    # -- the loop -----------------------------------------------------------------------

    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Run until ``stop`` is set; then drain what is in flight, checkpoint, report."""
        lc = self.cfg.learner
        last_metrics = last_ckpt = last_durable = time.monotonic()
        updates_at_metrics = self.agent.updates
        while not stop.is_set():
            took = self.drain()
            owed = self.owed_updates()
            if self._first_update is not None:
                self.owed_max = max(self.owed_max, owed)
            if owed:
                self.update(min(owed, UPDATES_PER_TURN))
            elif not took:
                time.sleep(0.001)
            self.maybe_publish_receipts()
            now = time.monotonic()
            if now - last_metrics >= METRICS_PERIOD_S:
                rate = (self.agent.updates - updates_at_metrics) / (now - last_metrics)
                self.publish_metrics(self.metrics(rate))
                last_metrics, updates_at_metrics = now, self.agent.updates
            if now - last_ckpt >= lc.checkpoint_every_s or (
                    now - last_durable >= RECEIPTS_PERIOD_S and self.durability_due(now)):
                self.checkpoint()
                last_ckpt = now
            if now - last_durable >= RECEIPTS_PERIOD_S:
                last_durable = now
        return self.shutdown()

    def shutdown(self) -> dict[str, Any]:
        """Drain the queue, do the owed updates, checkpoint, publish final metrics."""
        rate = self._mean_update_rate()  # before the catch-up below
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            if not self.drain():
                time.sleep(0.05)
                if not self.drain():
                    break
        self.update(min(self.owed_updates(), 10_000))
        path = self.checkpoint()
        policy = self.agent.export_for(self.cfg, version=self.agent.updates)
        policy.save(self.run_dir / "policy.npz")
        final = self.metrics(0.0, final=True)
        final["updates_per_s_mean"] = rate
        final["checkpoint"] = path.name
        self.publish_receipts()
        self.publish_metrics(final)
        (self.run_dir / "learner.json").write_text(json.dumps(
            {**final, "resumed_from": self.resumed_from},
            indent=2, default=float))
        return final

    def close(self) -> None:
        for thing in (self._watcher, self._sub, self._latest, self._token, self._weights,
                      self._metrics, self._receipts):
            with contextlib.suppress(Exception):  # the session may already be closing
                thing.undeclare()


def run_learner(config_toml: str, run_dir: str, handle_sigint: bool = False,
                load_transitions: TransitionSource | None = None) -> None:
    """Spawn target: run the learner until SIGTERM (and Ctrl-C when standalone).

    ``load_transitions(path)`` reads ``learner.warm_start``'s recorded batches (the
    launcher passes the recorder's reader: the learner itself reads no log format)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = config_from_toml(config_toml)
    stop = role_stop_event(handle_sigint)
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    session = open_session(cfg, "learner", wait_s=ROUTER_WAIT_S)
    learner = None
    try:
        learner = Learner(cfg, session, run_dir)
        if cfg.learner.warm_start:
            if load_transitions is None:
                raise ValueError("learner.warm_start is set but no transitions loader was given")
            warm_start(learner, load_transitions(cfg.learner.warm_start))
        final = learner.run(stop)
        log.info("learner stopped: %d updates, %d transitions received, %d rejected",
                 final["updates"], final["transitions_received"], final["transitions_rejected"])
    finally:
        if learner is not None:
            learner.close()
        session.close()


def warm_start(learner: Learner, batches: Iterable[TransitionBatch]) -> int:
    """Fill the replay buffer from recorded transition batches (e.g. of an MCAP log),
    checked against the learner's bounds (not accounted: they are a log, not a stream)."""
    added = 0
    for batch in batches:
        try:
            learner.ingest.limits.check(batch)
            added += learner.buffer.add_batch(batch.obs, batch.action, batch.reward,
                                              batch.next_obs, batch.terminated,
                                              batch.actor_id, batch.policy_version)
        except BoundsError as exc:
            learner.ingest.reject(batch.actor_id, "out_of_bounds", str(exc))
        except (ProtocolError, ValueError) as exc:  # ReplayError is a ValueError
            learner.ingest.reject(batch.actor_id, "invalid_values", str(exc))
    log.info("warm start: %d transitions", added)
    return added


__all__ = ["Learner", "run_learner", "warm_start"]
