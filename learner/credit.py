"""The learner's half of the rate limiter: how much each live actor may send, as Receipts.

The headroom is how many more transitions the learner can take before it owes more
than ``learner.max_behind`` updates. :class:`CreditLedger` hands it out to the live
actors as *credit*, transitions an actor may send beyond what the learner has received
from it (its ``next_step``), such that all of them together, in flight or not, never
exceed the headroom however stale a receipt is (staleness only costs throughput, never
overshoot). The actor's half, which steps only within that credit, is
:class:`actors.throttle.Throttle`. No Zenoh, no clock: ``tests/test_learner_process.py``
drives both halves together through encoded receipts.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from protocol.messages import MAX_ACTORS, NO_LIMIT, Receipts


class StreamAccount(Protocol):
    """What the ledger reads of an actor's account (``learner.ingest.ActorAccount``)."""

    stream: int  # the actor stream counted (a new one is a restarted actor, from step 0)
    next_step: int  # the stream's step the learner expects next
    durable_step: int  # the stream's step up to which the newest checkpoint holds it


class CreditLedger:
    """The rate limiter's credit per actor id.

    A grant is kept per actor id as an absolute step (in the learner's ``next_step``
    units); the credit is grant minus ``next_step``. Each allocation hands out what is
    free (headroom minus the credit outstanding) in equal parts, each actor's credit
    capped at ``cap`` (its 1/N share of the budget: an idle actor cannot hoard it all).
    A grant falls back to ``next_step`` when the actor's stream changed (a restarted
    actor: its steps count from 0 again) and is forgotten when the actor leaves. The
    credit reported never exceeds ``cap``, whatever the accounts say: a grant above it
    (a cap that shrank as actors joined) stays counted as outstanding, so the ledger
    only ever overestimates what is in flight."""

    def __init__(self) -> None:
        self.grants: dict[int, int] = {}
        self._streams: dict[int, int] = {}

    def allocate(self, live: list[int], accounts: dict[int, StreamAccount], headroom: int,
                 cap: int) -> dict[int, int]:
        """Credit (transitions, each <= ``cap``) per live actor id after handing out
        what is free."""
        live_set = set(live)
        for i in [i for i in self.grants if i not in live_set]:
            del self.grants[i]
            self._streams.pop(i, None)
        outstanding: dict[int, int] = {}
        for i in live:
            acct = accounts.get(i)
            nxt, stream = (acct.next_step, acct.stream) if acct is not None else (0, 0)
            grant = self.grants.get(i)
            if grant is None or self._streams.get(i) != stream:
                grant = nxt
            self.grants[i], self._streams[i] = max(grant, nxt), stream
            outstanding[i] = self.grants[i] - nxt
        free = headroom - sum(outstanding.values())
        if live and free > 0:
            share = max(free // len(live), 1)
            for i in live:
                more = min(share, cap - outstanding[i], free)
                if more > 0:
                    self.grants[i] += more
                    outstanding[i] += more
                    free -= more
        return {i: max(0, min(c, cap)) for i, c in outstanding.items()}

    def receipts(self, *, incarnation: int, updates: int, owed_updates: int, headroom: int,
                 budget: int, live: list[int], accounts: dict[int, StreamAccount]
                 ) -> Receipts:
        """The receipts to put now: a row per accounted or live actor (its stream, next
        step expected, durable step, its credit after an allocation); under a limit
        (``headroom`` >= 0) each actor's credit is capped at ``budget`` (the headroom of
        a learner that owes nothing) over the live actors. ``headroom`` NO_LIMIT (-1): no
        credit at all."""
        live = [i for i in live if i not in accounts][:MAX_ACTORS - len(accounts)] + [
            i for i in live if i in accounts]  # a flood of tokens cannot void the accounts
        credit: dict[int, int] = {}
        cap = 0
        if headroom != NO_LIMIT:
            cap = max(1, budget // max(len(live), 1))
            credit = self.allocate(live, accounts, headroom, cap)
        ids = sorted(accounts.keys() | set(live))
        rows = [accounts.get(i) for i in ids]
        return Receipts(
            incarnation=incarnation, updates=updates, owed_updates=owed_updates,
            headroom=headroom, credit_cap=cap, actors_alive=len(live),
            actor_id=np.array(ids, np.int64),
            next_step=np.array([a.next_step if a else 0 for a in rows], np.int64),
            credit=np.array([credit.get(i, 0) for i in ids], np.int64),
            durable_step=np.array([min(a.durable_step, a.next_step) if a else 0
                                   for a in rows], np.int64),
            stream=np.array([a.stream if a else 0 for a in rows], np.int64))


__all__ = ["CreditLedger", "StreamAccount"]
