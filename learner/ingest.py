"""Transition ingest: validate a ``transitions/<id>`` payload, account for it per actor,
insert it into the replay buffer. No Zenoh here, so it is tested on bytes alone.

Accounting per actor id (:class:`ActorAccount`): batches carry a per-actor sequence
number ``seq`` and the actor's step counter ``first_step`` of their first row. A jump
in ``seq`` is a gap (``first_step`` says how many transitions it held); ``seq`` back
at 0 is a restarted actor (a new stream); any other step back is stale and rejected.
A rejected payload is counted by reason and never reaches the buffer.

At most :data:`MAX_ACTOR_ACCOUNTS` actor ids are accounted for; batches of further ids
are rejected (``too_many_actors``). That bounds the learner's memory against a flood of
made-up ids and keeps ``metrics/learner`` (six figures per actor) under the codec's map
limit.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import asdict, dataclass

import numpy as np

from learner.replay import ReplayBuffer, ReplayError
from protocol.keys import Keys
from protocol.messages import NO_POLICY, ProtocolError, decode_transitions

log = logging.getLogger("zenav.learner")

LAG_FOLD_BATCHES = 256
"""Batches whose policy versions wait to be folded into the policy-lag sums at once."""

MAX_ACTOR_ACCOUNTS = 512
"""Distinct actor ids one learner accounts for (6 metrics each: 512 x 6 + totals fits
the 4096-entry map limit of a Metrics message)."""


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


def _parse_counters(flat: dict[str, int]) -> tuple[int, Counter, dict[int, ActorAccount]]:
    """(rejected, reasons, accounts) of flat :meth:`Ingest.counters`."""
    reasons: Counter = Counter()
    accounts: dict[int, ActorAccount] = {}
    for name, value in flat.items():
        parts = name.split(".")
        if parts[0] == "rejected" and len(parts) == 2:
            reasons[parts[1]] = int(value)
        elif parts[0] == "actor" and len(parts) == 3:
            setattr(accounts.setdefault(int(parts[1]), ActorAccount()), parts[2], int(value))
    return int(flat.get("rejected", 0)), reasons, accounts


def _totals(accounts: dict[int, ActorAccount], rejected: int) -> dict[str, int]:
    acc = accounts.values()
    return {"transitions_received": sum(a.received for a in acc),
            "transitions_sent_seen": sum(a.sent_seen for a in acc),
            "transitions_lost": sum(a.lost for a in acc),
            "sequence_gaps": sum(a.gaps for a in acc),
            "transitions_rejected": rejected}


class Ingest:
    """Validated, accounted insertion of transition batches into ``buffer``."""

    def __init__(self, keys: Keys, buffer: ReplayBuffer) -> None:
        self.keys, self.buffer = keys, buffer
        self.accounts: dict[int, ActorAccount] = {}
        self.reject_reasons: Counter[str] = Counter()
        self.rejected = 0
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
        except ProtocolError as exc:
            self.reject(key_id, "malformed", str(exc))
            return 0
        actor_id = msg.actor_id
        if kind != "transitions" or actor_id != key_id:
            self.reject(key_id, "actor_id_mismatch",
                         f"batch of actor {actor_id} on key {key}")
            return 0
        acct = self.accounts.get(actor_id)
        if acct is None:
            if len(self.accounts) >= MAX_ACTOR_ACCOUNTS:
                self.reject(None, "too_many_actors",
                            f"actor {actor_id}: already {len(self.accounts)} actor ids")
                return 0
            acct = self.accounts[actor_id] = ActorAccount()
        seq, versions = msg.seq, msg.policy_version
        if seq < acct.next_seq and seq != 0:
            self.reject(actor_id, "stale_seq",
                         f"actor {actor_id} seq {seq} < expected {acct.next_seq}")
            return 0
        try:
            n = self.buffer.add_batch(msg.obs, msg.action, msg.reward, msg.next_obs,
                                      msg.terminated, actor_id, versions, checked=True)
        except ReplayError as exc:
            self.reject(actor_id, "invalid_values", str(exc))
            return 0
        if acct.next_seq >= 0 and seq == 0 and acct.next_seq > 0:
            acct.restarts += 1  # a new incarnation of this actor id
            acct.sent_before += acct.next_step
            acct.next_step = 0
            log.info("actor %d restarted its stream", actor_id)
        elif seq > max(acct.next_seq, 0):
            acct.gaps += 1
            acct.lost += max(0, msg.first_step - acct.next_step)
        acct.next_seq, acct.next_step = seq + 1, msg.first_step + n
        acct.received += n
        acct.batches += 1
        self._lag_pending.append((updates, versions))
        if len(self._lag_pending) >= LAG_FOLD_BATCHES:
            self._fold_policy_lag()
        return n

    def _fold_policy_lag(self) -> None:
        """Add the pending batches' rows that acted with weights (version != NO_POLICY)
        to the policy-lag sums: one vectorised pass for many batches, not a few numpy
        calls per batch on the ingest hot path."""
        pending, self._lag_pending = self._lag_pending, []
        if not pending:
            return
        versions = np.concatenate([v for _, v in pending])
        updates = np.repeat(np.array([u for u, _ in pending], np.int64),
                            [len(v) for _, v in pending])
        acted = versions != NO_POLICY
        self._lag_sum += float((updates[acted] - versions[acted]).sum())
        self._lag_rows += int(np.count_nonzero(acted))

    def take_policy_lag(self) -> float:
        """Mean policy lag (updates) of the rows ingested since the last call."""
        self._fold_policy_lag()
        lag = self._lag_sum / self._lag_rows if self._lag_rows else 0.0
        self._lag_sum, self._lag_rows = 0.0, 0
        return lag

    def counters(self) -> dict[str, int]:
        """Flat ``name -> int`` accounting (saved with checkpoints)."""
        flat = {"rejected": self.rejected}
        flat.update({f"rejected.{reason}": n for reason, n in self.reject_reasons.items()})
        for i, acct in self.accounts.items():
            flat.update({f"actor.{i}.{k}": v for k, v in asdict(acct).items()})
        return flat

    @staticmethod
    def totals_of(flat: dict[str, int]) -> dict[str, int]:
        """:meth:`totals` of saved :meth:`counters` (a checkpoint's), without a buffer."""
        return _totals(_parse_counters(flat)[2], int(flat.get("rejected", 0)))

    def restore(self, flat: dict[str, int]) -> None:
        """Inverse of :meth:`counters`."""
        self.rejected, self.reject_reasons, self.accounts = _parse_counters(flat)

    def totals(self) -> dict[str, int]:
        """The accounting summed over actors: received, sent seen, lost, gaps, rejected."""
        return _totals(self.accounts, self.rejected)

    def metrics(self) -> dict[str, int]:
        """Totals and per-actor figures for ``metrics/learner``."""
        values = self.totals()
        values.update({f"rejected_{r}": n for r, n in self.reject_reasons.items()})
        for i, a in self.accounts.items():
            values.update({f"actor{i}_received": a.received, f"actor{i}_next_step": a.next_step,
                           f"actor{i}_gaps": a.gaps, f"actor{i}_lost": a.lost,
                           f"actor{i}_rejected": a.rejected, f"actor{i}_restarts": a.restarts})
        return values
