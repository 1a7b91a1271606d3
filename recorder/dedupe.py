"""Which transition batches were seen already: an actor resends its batches after a
learner crash (``actors/outbox.py``) with the same ``(actor_id, stream, seq)``, so a
recording, a warm start or an inspection keeps the first copy of each and skips the rest.

Bounded memory: per ``(actor_id, stream)`` the highest seq up to which every batch was
seen, plus the seqs seen above it (a gap keeps them there) up to ``max_above``; beyond
that the oldest gap is given up (a batch in it would count as seen). A resend rewinds at
most an outbox (``actors.resend_buffer`` transitions), far fewer batches than the
default 4096. At most ``max_streams`` streams are held, the least recently seen dropped
first (a restarted actor's old stream is never resent: its outbox died with it).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field


@dataclass(slots=True)
class _Stream:
    floor: int = -1  # every seq <= floor was seen
    above: set[int] = field(default_factory=set)  # seqs seen beyond a gap at floor + 1


class SeenBatches:
    """``first(actor_id, stream, seq)``: True the first time, False for a repeat."""

    def __init__(self, max_above: int = 4096, max_streams: int = 1024) -> None:
        self.max_above = max_above
        self.max_streams = max_streams
        self._streams: OrderedDict[tuple[int, int], _Stream] = OrderedDict()
        self.duplicates = 0

    def first(self, actor_id: int, stream: int, seq: int) -> bool:
        """Whether this batch is new (and remember it); a repeat is counted in
        :attr:`duplicates`."""
        key = (actor_id, stream)
        s = self._streams.get(key)
        if s is None:
            s = self._streams[key] = _Stream()
            if len(self._streams) > self.max_streams:
                self._streams.popitem(last=False)
        else:
            self._streams.move_to_end(key)
        if seq <= s.floor or seq in s.above:
            self.duplicates += 1
            return False
        if seq == s.floor + 1:
            s.floor = seq
        else:
            s.above.add(seq)
            if len(s.above) > self.max_above:
                s.floor = min(s.above)  # give the oldest gap up
                s.above.discard(s.floor)
        while s.floor + 1 in s.above:
            s.floor += 1
            s.above.discard(s.floor)
        return True
