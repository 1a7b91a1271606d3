"""Transition ingest: validate a ``transitions/<id>`` payload, account for it per actor,
insert it into the replay buffer. No Zenoh here, so it is tested on bytes alone.

Validation, in order (a rejected payload is counted by reason and never reaches the
buffer): the key (``bad_key``), the codec and the protocol's bounds (``malformed``,
``out_of_bounds``), the actor id of the key (``actor_id_mismatch``), the learner's own
bounds (:class:`IngestLimits`: observations inside the env's normalised box, |reward|
<= ``learner.reward_limit``; ``out_of_bounds``), the widths and the action range
(``invalid_values``), the admission of a new actor id (``not_alive``,
``too_many_actors``) and the batch's place in the actor's stream (below).

Accounting per actor id (:class:`ActorAccount`): a batch carries its actor process's
``stream``, a per-stream sequence number ``seq`` and the step ``first_step`` of its
first row. The next batch of a stream continues it exactly (``seq`` + 1, ``first_step``
+ rows). A jump ahead is a *gap*, its missing steps counted as lost, only when it is
plausible: at most ``learner.seq_window`` batches and between 1 and ``actors.
batch_size`` steps per batch missed; anything else is rejected and moves nothing
(``seq_out_of_window``, ``bad_step``, ``stale_seq`` for a batch behind). A new
``stream`` value is a restarted actor: its steps count from 0 again (losses before its
first batch only when that history is plausible too); a batch of the stream it replaced
is ``stale_stream``.

A discontinuity (a gap or a new stream) stays *unconfirmed* until a batch continues it.
When instead a batch arrives that continues the position before it, two senders share
the actor id: the discontinuity is undone (its rows stay in the buffer, counted as
``conflicting``, not received) and the actor's own stream goes on. So one forged batch
can neither lock the real actor out nor inflate its losses; only an authenticated
transport (per-actor certificates, ``deploy/tls``) keeps a sender that keeps forging out.

New actor ids are admitted only while alive (liveliness ``alive/actor/<id>``, when the
learner gives ``alive``); at most :data:`MAX_ACTOR_ACCOUNTS` are kept: when full, the
longest silent id that is no longer alive is retired (its counts stay in the totals),
else the batch is rejected (``too_many_actors``). That bounds the learner's memory
against made-up ids and keeps ``metrics/learner`` (seven figures per actor) under the
codec's map limit.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from learner.replay import ReplayBuffer, ReplayError
from protocol.keys import Keys
from protocol.messages import (
    MAX_ROWS,
    NO_POLICY,
    REWARD_LIMIT,
    BoundsError,
    ProtocolError,
    TransitionBatch,
    decode_transitions,
)
from protocol.spaces import obs_bounds

log = logging.getLogger("zenav.learner")

LAG_FOLD_BATCHES = 256
"""Batches whose policy versions wait to be folded into the policy-lag sums at once."""

MAX_ACTOR_ACCOUNTS = 512
"""Distinct actor ids one learner accounts for (7 metrics each: 512 x 7 + totals fits
the 4096-entry map limit of a Metrics message)."""

OBS_TOLERANCE = 1e-3
"""Slack of the observation box (float32 rounding of ranges / range_max_m)."""


@dataclass(frozen=True)
class IngestLimits:
    """What the learner accepts beyond the protocol's own bounds.

    ``seq_window``: the most batches a plausible gap skips; ``max_rows``: the most rows
    of one of the actor's batches (``actors.batch_size``), which bounds a gap's missing
    steps; ``reward_limit``: the largest |reward|; ``obs_low`` / ``obs_high``: the box
    of every observation entry (None: only the protocol's bound)."""

    seq_window: int = 1024
    max_rows: int = MAX_ROWS
    reward_limit: float = REWARD_LIMIT
    obs_low: np.ndarray | None = None
    obs_high: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.obs_low is not None:  # |obs - centre| <= half width: one pass, no min/max
            centre, half = (self.obs_high + self.obs_low) / 2, (self.obs_high - self.obs_low) / 2
            object.__setattr__(self, "_box", (centre.astype(np.float32),
                                              half.astype(np.float32)))

    @classmethod
    def from_config(cls, cfg) -> IngestLimits:
        """The limits of a run configuration (``deploy.runtime.config.RunConfig``)."""
        low, high = obs_bounds(cfg.env.n_beams)
        return cls(seq_window=cfg.learner.seq_window, max_rows=cfg.actors.batch_size,
                   reward_limit=cfg.learner.reward_limit,
                   obs_low=np.array(low, np.float32) - OBS_TOLERANCE,
                   obs_high=np.array(high, np.float32) + OBS_TOLERANCE)

    def check(self, msg: TransitionBatch) -> None:
        """Raise BoundsError when ``msg`` holds a value outside these limits."""
        r = msg.reward
        if not (-self.reward_limit <= r.min() and r.max() <= self.reward_limit):
            raise BoundsError(f"transitions.reward: |reward| must be <= "
                              f"{self.reward_limit:g}, got [{r.min():.4g}, {r.max():.4g}]")
        if self.obs_low is None or msg.obs.shape[1] != self.obs_low.shape[0]:
            return  # (a wrong width is the replay buffer's invalid_values)
        centre, half = self._box
        both = np.concatenate((msg.obs, msg.next_obs))
        both -= centre
        np.abs(both, out=both)
        if not (both <= half).all():
            for name in ("obs", "next_obs"):
                a = getattr(msg, name)
                bad = np.flatnonzero(((a < self.obs_low) | (a > self.obs_high)).any(0))
                if bad.size:
                    raise BoundsError(f"transitions.{name}: entries {bad.tolist()[:8]} "
                                      f"outside the observation box")


@dataclass
class ActorAccount:
    """What the learner knows of one actor id's stream."""

    received: int = 0  # transitions inserted (and not undone)
    batches: int = 0
    rejected: int = 0  # batches rejected
    gaps: int = 0  # sequence gaps seen
    lost: int = 0  # transitions missing in those gaps
    restarts: int = 0  # new streams of this id after the first (restarted actors)
    conflicts: int = 0  # discontinuities undone: another sender's batch on this id
    conflicting: int = 0  # rows of those batches (in the buffer, not in received)
    stream: int = 0  # the stream counted now (TransitionBatch.stream)
    prev_stream: int = -1  # the one before (a late batch of it is stale)
    next_seq: int = -1  # -1: nothing seen yet
    next_step: int = 0
    joined_at: int = 0  # first step of the stream not counted (a history not plausible)
    sent_before: int = 0  # transitions of earlier streams seen
    durable_step: int = 0  # the stream is in the newest checkpoint up to this step

    @property
    def sent_seen(self) -> int:
        """Transitions the actor had sent up to its newest batch seen here, from where
        this learner first saw each of its streams."""
        return self.sent_before + self.next_step - self.joined_at


_KEPT_ON_UNDO = ("rejected", "conflicts", "conflicting")  # counts an undo does not roll back
_PLACED = ("next", "gap", "stream")  # how a batch can continue a stream


def _place(acct: ActorAccount, stream: int, seq: int, first: int, limits: IngestLimits
           ) -> str:
    """Where a batch ``(stream, seq, first)`` lies in ``acct``'s stream: ``next`` (it
    continues it), ``gap`` (a plausible jump ahead), ``stream`` (a new stream), or the
    reason it is rejected."""
    if acct.next_seq < 0:
        return "stream"
    if stream != acct.stream:
        return "stale_stream" if stream == acct.prev_stream else "stream"
    if seq == acct.next_seq:
        return "next" if first == acct.next_step else "bad_step"
    if seq < acct.next_seq:
        return "stale_seq"
    skipped = seq - acct.next_seq
    if skipped > limits.seq_window:
        return "seq_out_of_window"
    if not skipped <= first - acct.next_step <= skipped * limits.max_rows:
        return "bad_step"
    return "gap"


def _plausible_start(seq: int, first: int, limits: IngestLimits) -> bool:
    """Whether a stream's first batch seen may follow ``seq`` batches from step 0."""
    return seq <= limits.seq_window and seq <= first <= seq * limits.max_rows


def _parse_counters(flat: dict[str, int]
                    ) -> tuple[int, Counter, dict[int, ActorAccount], ActorAccount]:
    """(rejected, reasons, accounts, retired) of flat :meth:`Ingest.counters`."""
    reasons: Counter = Counter()
    accounts: dict[int, ActorAccount] = {}
    retired = ActorAccount()
    fields = {f.name for f in dataclasses.fields(ActorAccount)}
    for name, value in flat.items():
        parts = name.split(".")
        if parts[0] == "rejected" and len(parts) == 2:
            reasons[parts[1]] = int(value)
        elif parts[0] == "actor" and len(parts) == 3 and parts[2] in fields:
            setattr(accounts.setdefault(int(parts[1]), ActorAccount()), parts[2], int(value))
        elif parts[0] == "retired" and len(parts) == 2 and parts[1] in fields:
            setattr(retired, parts[1], int(value))
    return int(flat.get("rejected", 0)), reasons, accounts, retired


def _totals(accounts: list[ActorAccount], rejected: int) -> dict[str, int]:
    return {"transitions_received": sum(a.received for a in accounts),
            "transitions_sent_seen": sum(a.sent_seen for a in accounts),
            "transitions_lost": sum(a.lost for a in accounts),
            "transitions_conflicting": sum(a.conflicting for a in accounts),
            "sequence_gaps": sum(a.gaps for a in accounts),
            "transitions_rejected": rejected}


class Ingest:
    """Validated, accounted insertion of transition batches into ``buffer``.

    ``alive(actor_id)``: whether an id holds a liveliness token (None: every id may
    join, e.g. for a recorded log); ``limits``: :class:`IngestLimits` (default: the
    protocol's bounds only)."""

    def __init__(self, keys: Keys, buffer: ReplayBuffer, limits: IngestLimits | None = None,
                 alive: Callable[[int], bool] | None = None) -> None:
        self.keys, self.buffer = keys, buffer
        self.limits = limits if limits is not None else IngestLimits()
        self.alive = alive
        self.accounts: dict[int, ActorAccount] = {}
        self.retired = ActorAccount()  # the summed counts of retired actor ids
        self.reject_reasons: Counter[str] = Counter()
        self.rejected = 0
        self._anchors: dict[int, ActorAccount] = {}  # the position before an unconfirmed
        # discontinuity, per actor id
        self._last_batch: dict[int, int] = {}  # actor id -> self._batches at its newest
        self._batches = 0
        self._lag_sum = 0.0
        self._lag_rows = 0
        self._lag_pending: list[tuple[int, np.ndarray]] = []  # (updates, versions) per batch
        self._parsed_keys: dict[str, tuple] = {}  # key expression -> Keys.parse result

    def reject(self, actor_id: int | None, reason: str, detail: str) -> None:
        self.rejected += 1
        self.reject_reasons[reason] += 1
        if actor_id in self.accounts:  # never a new account for a rejected batch
            self.accounts[actor_id].rejected += 1
        if self.reject_reasons[reason] <= 3 or self.reject_reasons[reason] % 1000 == 0:
            log.warning("rejected a transition batch (%s, %d so far): %s", reason,
                        self.reject_reasons[reason], detail)

    def ingest(self, key: str, payload: bytes, updates: int = 0) -> int:
        """Validate one ``transitions/<id>`` payload and insert it; returns rows added
        (0 when rejected: counted, logged, buffer untouched). ``updates`` is the
        learner's update count now, for the policy lag of the rows."""
        parsed = self._parsed_keys.get(key)
        if parsed is None:
            try:
                kind, key_id = self.keys.parse(key)
            except ProtocolError as exc:
                self.reject(None, "bad_key", str(exc))
                return 0
            parsed = (kind, key_id if isinstance(key_id, int) else None)
            if len(self._parsed_keys) < MAX_ACTOR_ACCOUNTS:
                self._parsed_keys[key] = parsed
        kind, key_id = parsed
        try:
            msg = decode_transitions(payload)
            if kind == "transitions" and msg.actor_id == key_id:
                self.limits.check(msg)
        except BoundsError as exc:
            self.reject(key_id, "out_of_bounds", str(exc))
            return 0
        except ProtocolError as exc:
            self.reject(key_id, "malformed", str(exc))
            return 0
        if kind != "transitions" or msg.actor_id != key_id:
            self.reject(key_id, "actor_id_mismatch",
                        f"batch of actor {msg.actor_id} on key {key}")
            return 0
        return self.add(msg, updates)

    def add(self, msg: TransitionBatch, updates: int = 0) -> int:
        """Account for a decoded, bounds-checked batch and insert it; returns rows added
        (0 when rejected)."""
        actor_id = msg.actor_id
        acct = self.accounts.get(actor_id)
        if acct is None:
            if not self._valid(msg):
                return 0
            if self.alive is not None and not self.alive(actor_id):
                self.reject(None, "not_alive", f"actor {actor_id} holds no liveliness token")
                return 0
            if len(self.accounts) >= MAX_ACTOR_ACCOUNTS and not self._retire_one():
                self.reject(None, "too_many_actors",
                            f"actor {actor_id}: already {len(self.accounts)} live actor ids")
                return 0
            acct = ActorAccount()
        place = _place(acct, msg.stream, msg.seq, msg.first_step, self.limits)
        anchor = self._anchors.get(actor_id)
        undo = False
        if place != "next" and anchor is not None:
            # The batch continues the position before the newest discontinuity (or fits
            # there only): that discontinuity was another sender's.
            before = _place(anchor, msg.stream, msg.seq, msg.first_step, self.limits)
            undo = before == "next" or (before in _PLACED and place not in _PLACED)
        if place not in _PLACED and not undo:
            if self._valid(msg):  # (an invalid batch is rejected as such, wherever it is)
                self.reject(actor_id, place, f"actor {actor_id} stream {msg.stream} seq "
                            f"{msg.seq} step {msg.first_step}; expected stream {acct.stream} "
                            f"seq {acct.next_seq} step {acct.next_step}")
            return 0
        try:  # (the buffer checks widths and the action range before writing anything)
            n = self.buffer.add_batch(msg.obs, msg.action, msg.reward, msg.next_obs,
                                      msg.terminated, actor_id, msg.policy_version,
                                      checked=True)
        except ReplayError as exc:
            self.reject(actor_id, "invalid_values", str(exc))
            return 0
        self.accounts[actor_id] = acct
        if undo:  # the discontinuity since the anchor came from another sender
            assert anchor is not None
            kept = {k: getattr(acct, k) for k in _KEPT_ON_UNDO}
            kept["conflicting"] += acct.received - anchor.received
            kept["conflicts"] += 1
            acct.__dict__.update(asdict(anchor), **kept)
            place = _place(acct, msg.stream, msg.seq, msg.first_step, self.limits)
            log.warning("actor %d: a batch continues its stream from before the newest "
                        "discontinuity, which is undone (another sender on this id)", actor_id)
        if place == "next":
            self._anchors.pop(actor_id, None)  # a discontinuity before, if any, confirmed
        else:
            self._anchors.setdefault(actor_id, dataclasses.replace(acct))
            if place == "gap":
                acct.gaps += 1
                acct.lost += msg.first_step - acct.next_step
            else:  # a new stream
                if acct.next_seq >= 0:
                    acct.restarts += 1
                    acct.sent_before += acct.next_step - acct.joined_at
                    log.info("actor %d started a new stream (%d)", actor_id, msg.stream)
                acct.prev_stream = acct.stream if acct.next_seq >= 0 else -1
                acct.stream, acct.durable_step, acct.joined_at = msg.stream, 0, 0
                if _plausible_start(msg.seq, msg.first_step, self.limits):
                    acct.gaps += msg.seq > 0
                    acct.lost += msg.first_step
                else:  # no history to judge: count from here
                    acct.joined_at = msg.first_step
        acct.next_seq, acct.next_step = msg.seq + 1, msg.first_step + n
        acct.received += n
        acct.batches += 1
        self._batches += 1
        self._last_batch[actor_id] = self._batches
        self._lag_pending.append((updates, msg.policy_version))
        if len(self._lag_pending) >= LAG_FOLD_BATCHES:
            self._fold_policy_lag()
        return n

    def _valid(self, msg: TransitionBatch) -> bool:
        """Whether ``msg`` fits the buffer (widths, action range); else rejected."""
        try:
            self.buffer.check_decoded(msg.obs, msg.action, msg.reward)
        except ReplayError as exc:
            self.reject(msg.actor_id if msg.actor_id in self.accounts else None,
                        "invalid_values", str(exc))
            return False
        return True

    def _retire_one(self) -> bool:
        """Retire the longest silent account whose id is not alive (its counts go to
        ``retired``); False when every account is alive (or liveliness is unknown)."""
        if self.alive is None:
            return False
        gone = [i for i in self.accounts if not self.alive(i)]
        if not gone:
            return False
        victim = min(gone, key=lambda i: self._last_batch.get(i, 0))
        acct = self.accounts.pop(victim)
        self._anchors.pop(victim, None)
        self._last_batch.pop(victim, None)
        sent_seen = self.retired.sent_seen + acct.sent_seen
        for f in ("received", "batches", "rejected", "gaps", "lost", "restarts",
                  "conflicts", "conflicting"):
            setattr(self.retired, f, getattr(self.retired, f) + getattr(acct, f))
        self.retired.sent_before = sent_seen  # (next_step, joined_at stay 0)
        log.info("retired the account of actor %d (not alive) for a new actor id", victim)
        return True

    def mark_durable(self) -> None:
        """Everything received so far is in a checkpoint now (call after writing it)."""
        for acct in self.accounts.values():
            acct.durable_step = acct.next_step

    def undurable(self) -> dict[int, int]:
        """Per actor id, the transitions received beyond its durable step (> 0 only)."""
        return {i: a.next_step - a.durable_step for i, a in self.accounts.items()
                if a.next_step > a.durable_step}

    def last_batch(self, actor_id: int) -> int:
        """The running batch count at ``actor_id``'s newest accepted batch (0: none)."""
        return self._last_batch.get(actor_id, 0)

    @property
    def batches(self) -> int:
        """Batches accepted by this process so far."""
        return self._batches

    def _fold_policy_lag(self) -> None:
        """Add the pending batches' rows that acted with weights (version != NO_POLICY)
        to the policy-lag sums: one vectorised pass for many batches, not a few numpy
        calls per batch on the ingest hot path. A version ahead of the learner (a
        restarted learner's actors, or a forged one) counts as lag 0."""
        pending, self._lag_pending = self._lag_pending, []
        if not pending:
            return
        versions = np.concatenate([v for _, v in pending])
        updates = np.repeat(np.array([u for u, _ in pending], np.int64),
                            [len(v) for _, v in pending])
        acted = versions != NO_POLICY
        lag = np.maximum(updates[acted] - versions[acted], 0)  # >= -2**63 + 1: no overflow
        self._lag_sum += float(lag.astype(np.float64).sum())
        self._lag_rows += int(np.count_nonzero(acted))

    def take_policy_lag(self) -> float:
        """Mean policy lag (updates) of the rows ingested since the last call."""
        self._fold_policy_lag()
        lag = self._lag_sum / self._lag_rows if self._lag_rows else 0.0
        self._lag_sum, self._lag_rows = 0.0, 0
        return lag

    def counters(self) -> dict[str, int]:
        """Flat ``name -> int`` accounting (saved with checkpoints): the rejections, the
        retired ids' sums and every account of an id that sent a valid batch."""
        flat = {"rejected": self.rejected}
        flat.update({f"rejected.{reason}": n for reason, n in self.reject_reasons.items()})
        flat.update({f"retired.{k}": v for k, v in asdict(self.retired).items() if v})
        for i, acct in self.accounts.items():
            if acct.batches:
                flat.update({f"actor.{i}.{k}": v for k, v in asdict(acct).items()})
        return flat

    @staticmethod
    def totals_of(flat: dict[str, int]) -> dict[str, int]:
        """:meth:`totals` of saved :meth:`counters` (a checkpoint's), without a buffer."""
        rejected, _, accounts, retired = _parse_counters(flat)
        return _totals([*accounts.values(), retired], rejected)

    def restore(self, flat: dict[str, int]) -> None:
        """Inverse of :meth:`counters`; a restored stream is durable up to its next step
        (the checkpoint holds it)."""
        self.rejected, self.reject_reasons, self.accounts, self.retired = _parse_counters(
            flat)
        self.mark_durable()

    def restore_rejections(self, flat: dict[str, int]) -> None:
        """Take rejection counts saved after the checkpoint (:meth:`rejections`) where
        they are higher: rejections are only ever counted up."""
        self.rejected = max(self.rejected, int(flat.get("rejected", 0)))
        for name, value in flat.items():
            parts = name.split(".")
            if parts[0] == "rejected" and len(parts) == 2:
                self.reject_reasons[parts[1]] = max(self.reject_reasons[parts[1]], int(value))
            elif parts[0] == "actor" and len(parts) == 3 and parts[2] == "rejected":
                acct = self.accounts.get(int(parts[1]))
                if acct is not None:
                    acct.rejected = max(acct.rejected, int(value))

    def rejections(self) -> dict[str, int]:
        """The rejection counters alone (small: saved more often than checkpoints)."""
        flat = {"rejected": self.rejected}
        flat.update({f"rejected.{reason}": n for reason, n in self.reject_reasons.items()})
        flat.update({f"actor.{i}.rejected": a.rejected for i, a in self.accounts.items()
                     if a.rejected})
        return flat

    def totals(self) -> dict[str, int]:
        """The accounting summed over actors (retired ones included): received, sent
        seen, lost, conflicting, gaps, rejected."""
        return _totals([*self.accounts.values(), self.retired], self.rejected)

    def conflicting(self) -> int:
        """Rows in the buffer that another sender forged on an actor's id (an undone
        discontinuity), retired ids included."""
        return self.retired.conflicting + sum(a.conflicting for a in self.accounts.values())

    def metrics(self) -> dict[str, int]:
        """Totals and per-actor figures for ``metrics/learner``."""
        values = self.totals()
        values.update({f"rejected_{r}": n for r, n in self.reject_reasons.items()})
        for i, a in self.accounts.items():
            values.update({f"actor{i}_received": a.received, f"actor{i}_next_step": a.next_step,
                           f"actor{i}_gaps": a.gaps, f"actor{i}_lost": a.lost,
                           f"actor{i}_rejected": a.rejected, f"actor{i}_restarts": a.restarts,
                           f"actor{i}_conflicts": a.conflicts})
        return values
