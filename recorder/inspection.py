"""What is in a recording: topics, counts, time range, rates, per-actor transitions
(batches, rows, sequence gaps) and episodes, and whether the file is complete.

The per-actor accounting uses, per actor stream (a restarted actor starts a new one),
the TransitionBatch ``seq`` (+1 per batch from 0) and ``first_step`` (the stream's
env-step counter of row 0): missing sequence numbers are batches the recorder never saw;
``steps_missing`` are env steps inside the recorded span that no received batch covers.
A batch whose ``(stream, seq)`` is in the file already (a resend an older recorder
wrote again) counts once, as a duplicate.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.codec import ProtocolError
from recorder.reader import LogReader, ReadReport
from recorder.writer import RECORDER_METADATA
from protocol.messages import EpisodeStats, Metrics, TransitionBatch, decode

MAX_GAPS_LISTED = 10


@dataclass
class TopicStats:
    """One channel: messages, payload bytes, first / last log time (Unix ns)."""

    topic: str
    encoding: str
    schema: str
    messages: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def rate_hz(self) -> float:
        """Messages per second over the channel's own time span (0 for one message)."""
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.messages - 1) / span if span > 0 else 0.0


@dataclass
class ActorStats:
    """Transitions and episodes of one actor as recorded.

    ``batches`` / ``transitions`` count each ``(stream, seq)`` once, ``duplicates`` the
    repeats; ``streams`` distinct streams; ``seq_first`` / ``seq_last`` over all of
    them; ``missing_batches``, ``gaps`` (first, last) missing seq ranges and
    ``steps_missing`` within each stream, summed; ``steps_first`` / ``steps_end`` the
    env steps spanned (end exclusive); ``outcomes`` episode outcome counts."""

    actor_id: int
    batches: int = 0
    transitions: int = 0
    streams: int = 0
    seq_first: int | None = None
    seq_last: int | None = None
    missing_batches: int = 0
    duplicates: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)
    steps_first: int | None = None
    steps_end: int | None = None
    steps_missing: int = 0
    episodes: int = 0
    return_sum: float = 0.0
    goals: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)

    @property
    def mean_return(self) -> float | None:
        return self.return_sum / self.episodes if self.episodes else None


@dataclass
class Inspection:
    """Everything :func:`inspect_log` found; ``read`` says how complete the file is,
    ``recorder`` the recorder's own account written at close (absent after a crash)."""

    read: ReadReport
    topics: dict[str, TopicStats]
    actors: dict[int, ActorStats]
    invalid: int
    start_ns: int | None
    end_ns: int | None
    metrics: dict[str, dict[str, Any]]
    recorder: dict[str, str] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.start_ns is not None else 0.0

    @property
    def summary_matches(self) -> bool | None:
        """Whether the message count in the file's summary equals what was read (None
        without a summary)."""
        s = self.read.statistics
        return None if s is None else s.message_count == self.read.messages

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (``zenav inspect --json``)."""
        read = dataclasses.asdict(self.read)
        read.pop("statistics")
        read["damaged"] = self.read.damaged
        read["summary_message_count"] = (self.read.statistics.message_count
                                         if self.read.statistics else None)
        return {
            "file": read, "summary_matches": self.summary_matches, "invalid": self.invalid,
            "start_ns": self.start_ns, "end_ns": self.end_ns, "duration_s": self.duration_s,
            "topics": {t: dataclasses.asdict(s) | {"rate_hz": s.rate_hz}
                       for t, s in self.topics.items()},
            "actors": {str(a): dataclasses.asdict(s) | {"mean_return": s.mean_return}
                       for a, s in self.actors.items()},
            "metrics": self.metrics, "recorder": self.recorder,
        }


def inspect_log(path: str | Path) -> Inspection:
    """Read ``path`` once (tolerant of damage) and account for everything in it."""
    reader = LogReader(path)
    topics: dict[str, TopicStats] = {}
    actors: dict[int, ActorStats] = {}
    seqs: dict[int, dict[int, set[int]]] = {}  # actor -> stream -> seqs
    spans: dict[int, dict[int, list[tuple[int, int]]]] = {}  # ... -> (first_step, rows)
    metrics: dict[str, dict[str, Any]] = {}
    invalid = 0
    start = end = None
    for m in reader.messages():
        ts = topics.get(m.topic)
        if ts is None:
            ts = topics[m.topic] = TopicStats(m.topic, m.channel.message_encoding,
                                              m.channel.schema_name, first_ns=m.log_time_ns)
        ts.messages += 1
        ts.bytes += len(m.data)
        ts.first_ns = min(ts.first_ns, m.log_time_ns)
        ts.last_ns = max(ts.last_ns, m.log_time_ns)
        start = m.log_time_ns if start is None else min(start, m.log_time_ns)
        end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        if m.channel.message_encoding != "msgpack":
            continue
        try:
            msg = decode(m.data)
        except ProtocolError:
            invalid += 1
            continue
        if isinstance(msg, TransitionBatch):
            a = actors.setdefault(msg.actor_id, ActorStats(msg.actor_id))
            got = seqs.setdefault(msg.actor_id, {}).setdefault(msg.stream, set())
            if msg.seq in got:
                a.duplicates += 1
                continue
            got.add(msg.seq)
            a.batches += 1
            a.transitions += len(msg)
            spans.setdefault(msg.actor_id, {}).setdefault(msg.stream, []).append(
                (msg.first_step, len(msg)))
        elif isinstance(msg, EpisodeStats):
            a = actors.setdefault(msg.actor_id, ActorStats(msg.actor_id))
            a.episodes += 1
            a.return_sum += msg.episode_return
            a.goals += msg.goals_reached
            a.outcomes[msg.outcome] = a.outcomes.get(msg.outcome, 0) + 1
        elif isinstance(msg, Metrics):
            metrics[msg.component] = dict(msg.values)
    for aid, streams in seqs.items():
        _account(actors[aid], streams, spans[aid])
    return Inspection(reader.report, topics, dict(sorted(actors.items())), invalid, start,
                      end, metrics, reader.metadata.get(RECORDER_METADATA, {}))


def _account(a: ActorStats, streams: dict[int, set[int]],
             spans: dict[int, list[tuple[int, int]]]) -> None:
    """Fill the sequence and env-step accounting of one actor from its streams' distinct
    seqs and (first_step, rows) spans."""
    a.streams = len(streams)
    a.seq_first = min(min(got) for got in streams.values())
    a.seq_last = max(max(got) for got in streams.values())
    a.steps_first = min(s for sp in spans.values() for s, _ in sp)
    a.steps_end = max(s + n for sp in spans.values() for s, n in sp)
    for stream in sorted(streams):
        ordered = sorted(streams[stream])
        a.missing_batches += (ordered[-1] - ordered[0] + 1) - len(ordered)
        for prev, cur in zip(ordered, ordered[1:]):
            if cur > prev + 1 and len(a.gaps) < MAX_GAPS_LISTED:
                a.gaps.append((prev + 1, cur - 1))
        sp = spans[stream]
        span = max(s + n for s, n in sp) - min(s for s, _ in sp)
        a.steps_missing += max(span - sum(n for _, n in sp), 0)


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def format_text(ins: Inspection) -> str:
    """The human report of ``zenav inspect``."""
    r = ins.read
    lines = [r.describe()]
    if r.statistics is not None:
        lines.append(f"summary: {r.statistics.message_count} messages, "
                     f"{r.statistics.channel_count} channels, {r.statistics.chunk_count} "
                     f"chunks; {'matches' if ins.summary_matches else 'DOES NOT match'} "
                     f"what was read")
    lines.append(f"time: {ins.duration_s:.1f} s ({ins.start_ns} .. {ins.end_ns} ns); "
                 f"{_fmt_bytes(r.file_bytes)}; {ins.invalid} invalid payloads")
    width = max((len(t) for t in ins.topics), default=5)
    lines.append(f"\n{'topic':<{width}}  {'messages':>9}  {'bytes':>10}  {'rate/s':>8}  "
                 f"schema")
    for t, s in sorted(ins.topics.items()):
        lines.append(f"{t:<{width}}  {s.messages:>9}  {_fmt_bytes(s.bytes):>10}  "
                     f"{s.rate_hz:>8.1f}  {s.schema}")
    if ins.actors:
        lines.append(f"\n{'actor':>5}  {'batches':>7}  {'transitions':>11}  {'seq':>11}  "
                     f"{'missing':>7}  {'dup':>4}  {'episodes':>8}  {'mean return':>11}  "
                     f"{'goals':>5}  outcomes")
        for a in ins.actors.values():
            seq = f"{a.seq_first}..{a.seq_last}" if a.seq_first is not None else "-"
            ret = f"{a.mean_return:.1f}" if a.mean_return is not None else "-"
            outcomes = ", ".join(f"{k} {v}" for k, v in sorted(a.outcomes.items())) or "-"
            lines.append(f"{a.actor_id:>5}  {a.batches:>7}  {a.transitions:>11}  {seq:>11}  "
                         f"{a.missing_batches:>7}  {a.duplicates:>4}  {a.episodes:>8}  "
                         f"{ret:>11}  {a.goals:>5}  {outcomes}")
            if a.gaps:
                lines.append("       gaps (seq): " + ", ".join(
                    f"{lo}" if lo == hi else f"{lo}-{hi}" for lo, hi in a.gaps))
    if ins.metrics:
        lines.append("")
    for comp, values in sorted(ins.metrics.items()):
        shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                          for k, v in list(values.items())[:16])
        lines.append(f"last metrics/{comp}: {shown}")
    if ins.recorder:
        lines.append("\nrecorder: " + ", ".join(f"{k}={v}" for k, v in ins.recorder.items()))
    return "\n".join(lines)
