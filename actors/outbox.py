"""An actor's outbox: its encoded transition batches, from the first one the learner's
newest checkpoint does not hold (the receipts' ``durable_step``) to the newest.

A batch stays here after it is sent until the learner reports it durable, so that a
learner restarted from its checkpoint (or one that missed batches while the router was
down) gets them again: the actor rewinds the outbox to the learner's ``next_step`` and
sends from there, in order, with the batches' own sequence numbers, so the learner
sees one continuous stream. Bounded: at most ``capacity`` transitions (the actor
pauses while it is full, :meth:`full`); about 200 bytes each with zenav's 14-float
observations.

Pure: no Zenoh, no threads (the actor calls it under its lock).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(slots=True)
class Entry:
    """One batch: its sequence number, first step, rows, payload and times sent."""

    seq: int
    first: int
    rows: int
    payload: bytes
    sends: int = 0

    @property
    def end(self) -> int:
        """The step after the batch's last row."""
        return self.first + self.rows


class Outbox:
    """The batches of one actor stream that are not durable yet, oldest first."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._entries: deque[Entry] = deque()
        self._next = 0  # index of the next entry to send
        self.rows = 0  # transitions held
        self.nbytes = 0  # payload bytes held

    def __len__(self) -> int:
        return len(self._entries)

    def add(self, seq: int, first: int, rows: int, payload: bytes) -> None:
        """Keep a new batch (steps ``first`` .. ``first + rows``), to send next."""
        self._entries.append(Entry(seq, first, rows, payload))
        self.rows += rows
        self.nbytes += len(payload)

    def full(self, pending: int = 0) -> bool:
        """Whether ``pending`` more transitions would exceed the capacity."""
        return self.rows + pending > self.capacity

    def prune(self, durable: int) -> int:
        """Forget the batches that end at or before step ``durable`` (only ones sent: a
        receipt cannot make the actor drop what it never sent); returns how many."""
        dropped = 0
        while self._entries and self._entries[0].end <= durable and self._entries[0].sends:
            e = self._entries.popleft()
            self.rows -= e.rows
            self.nbytes -= len(e.payload)
            self._next = max(0, self._next - 1)
            dropped += 1
        return dropped

    def rewind(self, step: int) -> None:
        """Send again from the batch that holds step ``step`` (the learner's next step):
        every batch that ends after it is unsent again."""
        self._next = next((i for i, e in enumerate(self._entries) if e.end > step),
                          len(self._entries))

    def next_unsent(self) -> Entry | None:
        """The next batch to send, or None."""
        return self._entries[self._next] if self._next < len(self._entries) else None

    def sent(self, entry: Entry) -> bool:
        """Record that ``entry`` (the one :meth:`next_unsent` gave) went out; True when it
        went out before (a resend)."""
        if self.next_unsent() is entry:
            self._next += 1
        entry.sends += 1
        return entry.sends > 1

    @property
    def unsent_rows(self) -> int:
        """Transitions held that wait to be sent (again)."""
        return sum(e.rows for i, e in enumerate(self._entries) if i >= self._next)

    @property
    def oldest(self) -> int | None:
        """The first step held, or None when empty."""
        return self._entries[0].first if self._entries else None


__all__ = ["Entry", "Outbox"]
