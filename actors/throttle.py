"""The actor's half of the rate limiter: whether it may step on, from the learner's
receipts.

The learner's half, :class:`learner.credit.CreditLedger`, grants each live actor a
*credit*: transitions it may send beyond the learner's receipt of it (``next_step``).
This actor steps only up to that limit; once held, it waits until it has credit for a
chunk (half its share, at most a batch) again, so it sends full batches, not slivers.
It also waits while more than ``actors.max_in_flight`` of its transitions are sent but
unconfirmed.

A learner that restarts (from its newest checkpoint) is a new *incarnation*: its
receipts count from the checkpoint's state, so what this actor sent before the new
learner came up is no longer counted as in flight (else the actor would wait for
receipts that can never come).

Pure: no Zenoh, no threads, no clock (the caller passes ``now``). Counts are this
actor's env steps: ``sent`` is how many it has published (the next batch's
``first_step``), ``pending`` how many wait in its open batch.
"""

from __future__ import annotations

from protocol.messages import NO_LIMIT, Receipts


class Throttle:
    """The rate-limiter state of actor ``actor_id``, fed with the learner's receipts.

    ``batch_capacity``: transitions per batch (the longest chunk); ``max_in_flight``:
    the most transitions sent but unconfirmed (0: no such limit); ``credit_limited``:
    whether the learner limits credit at all (``learner.max_behind`` > 0); ``now``:
    the caller's clock (s), the time of the "newest receipt" until one comes."""

    def __init__(self, actor_id: int, batch_capacity: int, max_in_flight: int,
                 credit_limited: bool, now: float) -> None:
        self.actor_id, self.batch_capacity = actor_id, batch_capacity
        self.max_in_flight, self.credit_limited = max_in_flight, credit_limited
        self.acked = 0  # the learner's next expected step of ours (its receipts)
        self.floor = 0  # our sent count when the current learner came up: what was sent
        # before that is received or lost, never in flight to it
        self.limit: int | None = 0  # step we may go up to (credit); None: no limit
        self.chunk = 1  # a held actor resumes once it has credit for this many steps
        self.holding = False  # the credit limit holds us (hysteresis)
        self.incarnation: int | None = None  # of the learner whose receipts we hold
        self.incarnations = 0  # distinct learner incarnations seen
        self.last_receipt = now  # when the newest receipt came (caller's clock)

    @property
    def active(self) -> bool:
        """Whether anything can ever hold this actor."""
        return bool(self.max_in_flight or self.credit_limited)

    @property
    def confirmed(self) -> int:
        """Our steps that are received, or lost, and no longer in flight."""
        return max(self.acked, self.floor)

    def on_receipts(self, receipts: Receipts, sent: int, now: float) -> bool:
        """Take the learner's newest receipts (validated); True when they come from a
        learner incarnation other than the one known so far (a restarted learner: take
        its next weights whatever their version)."""
        restarted = False
        if receipts.incarnation != self.incarnation:
            restarted = self.incarnation is not None
            self.incarnation = receipts.incarnation
            self.incarnations += 1
            if restarted:
                self.floor = sent
        acked, credit = receipts.of(self.actor_id)
        self.acked = acked
        if receipts.headroom != NO_LIMIT:
            # A learner count above ours is an earlier incarnation's stream: then what we
            # sent is not counted, and the credit goes on top of all of it. No credit
            # for us: the learner has not seen our liveliness token yet.
            self.limit = max(min(acked, sent), self.floor) + credit
            self.chunk = max(1, min(self.batch_capacity, receipts.credit_cap // 2))
        else:
            self.limit = None
        self.last_receipt = now
        return restarted

    def learner_joined(self, sent: int) -> None:
        """A learner came up while none was alive: nothing sent so far is in flight to
        it, and it grants no credit before its receipts."""
        self.floor = sent
        if self.limit is not None:
            self.limit = sent

    def held(self, sent: int, pending: int) -> bool:
        """True while this actor must wait: it is out of credit (its steps, sent or
        pending, reached the limit of the newest receipt; once held, until it has credit
        for ``chunk`` steps again), or more than ``max_in_flight`` of its transitions are
        sent but unconfirmed."""
        if self.max_in_flight and sent - self.confirmed > self.max_in_flight:
            return True
        if not self.credit_limited or self.limit is None:
            self.holding = False
            return False
        ahead = self.limit - (sent + pending)  # steps we may still take
        self.holding = ahead < (self.chunk if self.holding else 1)
        return self.holding


__all__ = ["Throttle"]
