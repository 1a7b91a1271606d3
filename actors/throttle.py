"""The actor's half of the rate limiter: whether it may step on, and send, from the
learner's receipts.

The learner's half, :class:`learner.credit.CreditLedger`, grants each live actor a
*credit*: transitions it may send beyond the learner's receipt of it (``next_step``).
This actor steps, and publishes, only up to that limit; once held, it waits until it
has credit for a chunk (half its share, at most a batch) again, so it sends full
batches, not slivers. It also waits while more than ``actors.max_in_flight`` of its
transitions are made but not yet received.

A receipt row counts one actor *stream* (:attr:`protocol.messages.TransitionBatch.
stream`): a row of another stream (the learner still holds an earlier process of this
actor id) means the learner has nothing of ours yet. A learner that restarts (from its
newest checkpoint) is a new *incarnation*: its ``next_step`` of us is where its
checkpoint left our stream, and the actor sends again from there
(:class:`actors.outbox.Outbox`).

Pure: no Zenoh, no threads, no clock (the caller passes ``now``). Counts are this
actor's env steps of its stream: ``made`` is how many it has put in batches (sent or
kept to send), ``pending`` how many wait in its open batch.
"""

from __future__ import annotations

from protocol.messages import NO_LIMIT, Receipts


class Throttle:
    """The rate-limiter state of actor ``actor_id`` (stream ``stream``), fed with the
    learner's receipts.

    ``batch_capacity``: transitions per batch (the longest chunk); ``max_in_flight``:
    the most transitions made but not received (0: no such limit); ``credit_limited``:
    whether the learner limits credit at all (``learner.max_behind`` > 0); ``now``:
    the caller's clock (s), the time of the "newest receipt" until one comes."""

    def __init__(self, actor_id: int, batch_capacity: int, max_in_flight: int,
                 credit_limited: bool, now: float, stream: int = 0) -> None:
        self.actor_id, self.stream, self.batch_capacity = actor_id, stream, batch_capacity
        self.max_in_flight, self.credit_limited = max_in_flight, credit_limited
        self.acked = 0  # the learner's next expected step of our stream (its receipts)
        self.durable = 0  # our steps its newest checkpoint holds
        self.seen = False  # the newest receipts have a row of ours
        self.limit: int | None = 0  # step we may go up to (credit); None: no limit
        self.chunk = 1  # a held actor resumes once it has credit for this many steps
        self.holding = False  # the credit limit holds us (hysteresis)
        self.incarnation: int | None = None  # of the learner whose receipts we hold
        self.incarnations = 0  # distinct learner incarnations seen
        self._gone: set[int] = set()  # incarnations replaced by a newer one
        self.last_receipt = now  # when the newest receipt came (caller's clock)

    @property
    def active(self) -> bool:
        """Whether anything can ever hold this actor."""
        return bool(self.max_in_flight or self.credit_limited)

    @property
    def confirmed(self) -> int:
        """Our steps the learner has received."""
        return self.acked

    def on_receipts(self, receipts: Receipts, made: int, now: float) -> bool:
        """Take the learner's newest receipts (validated); True when they come from a
        learner incarnation other than the one known so far (a restarted learner: send
        again from its ``next_step`` and take its next weights whatever their version).
        Late receipts of an incarnation already replaced are ignored."""
        restarted = fresh = False
        if receipts.incarnation in self._gone:
            return False
        if receipts.incarnation != self.incarnation:
            restarted, fresh = self.incarnation is not None, True
            if restarted:
                self._gone.add(self.incarnation)
            self.incarnation = receipts.incarnation
            self.incarnations += 1
        row = receipts.row(self.actor_id)
        self.seen = row is not None
        next_step, credit, durable, stream = row if row is not None else (0, 0, 0, 0)
        if stream == self.stream:  # (never more than we made, whatever a row says)
            self.acked = min(next_step, made)
            self.durable = min(durable, self.acked)
        elif fresh:
            self.acked = self.durable = 0  # the learner has nothing of this stream yet
        # else another stream's row (or none) from a learner that had ours: a forged batch
        # on our id, which our next batch undoes; keep what it told us of ours
        if receipts.headroom != NO_LIMIT:
            # Never more than the cap, from no further than what we made.
            self.limit = self.acked + min(credit, receipts.credit_cap)
            self.chunk = max(1, min(self.batch_capacity, receipts.credit_cap // 2))
        else:
            self.limit = None
        self.last_receipt = now
        return restarted

    def learner_joined(self) -> None:
        """A learner came up while none was alive: nothing is sent to it before its
        receipts show a row of ours."""
        self.seen = False

    def may_send(self, end: int) -> bool:
        """Whether the learner's credit covers our steps up to ``end`` (a batch's)."""
        return self.seen and (self.limit is None or not self.credit_limited
                              or end <= self.limit)

    def held(self, made: int, pending: int) -> bool:
        """True while this actor must not step: it is out of credit (its steps, made or
        pending, reached the limit of the newest receipt; once held, until it has credit
        for ``chunk`` steps again), or more than ``max_in_flight`` of its transitions
        are made but not received."""
        if self.max_in_flight and made - self.acked > self.max_in_flight:
            return True
        if not self.credit_limited or self.limit is None:
            self.holding = False
            return False
        ahead = self.limit - (made + pending)  # steps we may still take
        self.holding = ahead < (self.chunk if self.holding else 1)
        return self.holding


__all__ = ["Throttle"]
