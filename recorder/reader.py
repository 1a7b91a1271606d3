"""Read a recorded MCAP file front to back, tolerant of damage.

A file the recorder closed ends with a summary and a footer. A killed recorder leaves a
file that stops inside a chunk; a disk or copy fault may flip bytes anywhere. This
reader walks the top-level records itself (opcode, 8-byte length, body: the MCAP
framing) and parses each body with the ``mcap`` library's record classes, so it knows
the byte offset of every record and can stop or skip exactly where the damage is:

- a record whose length runs past the end of the file: reading stops there (truncated,
  or a corrupt length field); everything before it has been read;
- a chunk that fails to decompress or whose CRC does not match: that chunk is skipped
  and counted, reading goes on with the next record;
- a record with an opcode that MCAP does not define (a flipped opcode byte), or whose
  body does not parse: skipped and counted.

Messages are yielded in file order. Channels come from Channel records (in chunks or
the summary) and from the recorder's ``zenav.channel`` Metadata records, so messages
after a damaged first chunk still have their topics.

Usage::

    reader = LogReader("run.mcap")
    for m in reader.messages():
        ...                                   # m.topic, m.log_time_ns, m.data
    print(reader.report.describe())
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema, Statistics,
)
from mcap.stream_reader import breakup_chunk

from protocol.codec import ProtocolError
from recorder.dedupe import SeenBatches
from recorder.writer import CHANNEL_METADATA
from protocol.messages import TransitionBatch, decode_transitions

MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 1 << 30
"""Largest uncompressed chunk this reader inflates (bytes); a bigger claim is damage."""

_PARSED = {Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema,
           Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk, Opcode.METADATA: Metadata,
           Opcode.STATISTICS: Statistics, Opcode.DATA_END: DataEnd, Opcode.MESSAGE: Message}
"""Top-level records this reader parses; indexes are skipped (it never seeks)."""
_KNOWN = frozenset(int(o) for o in Opcode)


@dataclass
class ChannelInfo:
    """One channel: MCAP id, topic, message encoding, schema name ('' = none)."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str = ""
    schema_data: bytes = b""


@dataclass
class LogMessage:
    """One recorded message: its channel, per-channel ``sequence``, ``log_time_ns``
    (receive time), ``publish_time_ns`` and payload ``data``."""

    channel: ChannelInfo
    sequence: int
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    @property
    def topic(self) -> str:
        return self.channel.topic


@dataclass
class ReadReport:
    """How a read went.

    ``complete``: the footer was reached (the recorder closed the file); ``has_summary``:
    the summary section was read; ``stopped_at``: byte offset where reading stopped early
    (None when complete), with ``stop_reason``; ``bad_chunks``: (offset, why) of chunks
    skipped; ``skipped_records``: (offset, why) of unknown or unreadable records skipped;
    ``messages``: messages read (all channels, before any topic filter); ``orphans``:
    messages of channels never defined (skipped); ``statistics``: the summary's counts.
    """

    path: str
    file_bytes: int
    complete: bool = False
    has_summary: bool = False
    stopped_at: int | None = None
    stop_reason: str = ""
    read_bytes: int = 0
    chunks: int = 0
    bad_chunks: list[tuple[int, str]] = field(default_factory=list)
    skipped_records: list[tuple[int, str]] = field(default_factory=list)
    messages: int = 0
    orphans: int = 0
    statistics: Statistics | None = None

    @property
    def damaged(self) -> bool:
        return bool(not self.complete or self.bad_chunks or self.skipped_records
                    or self.orphans)

    def describe(self) -> str:
        """One human line: complete, or how much was recovered and where it stopped."""
        if not self.damaged:
            return (f"{self.path}: complete ({self.messages} messages, {self.chunks} chunks, "
                    f"summary {'present' if self.has_summary else 'absent'})")
        parts = [f"{self.path}: recovered {self.messages} messages from "
                 f"{self.chunks - len(self.bad_chunks)} of {self.chunks} chunks"]
        if self.stopped_at is not None:
            parts.append(f"stopped at byte {self.stopped_at} of {self.file_bytes} "
                         f"({100.0 * self.stopped_at / max(self.file_bytes, 1):.1f}%): "
                         f"{self.stop_reason}")
        elif not self.complete:
            parts.append("no footer")
        for off, why in self.bad_chunks[:5]:
            parts.append(f"skipped damaged chunk at byte {off}: {why}")
        if len(self.bad_chunks) > 5:
            parts.append(f"... {len(self.bad_chunks) - 5} more damaged chunks")
        if self.skipped_records:
            off, why = self.skipped_records[0]
            parts.append(f"skipped {len(self.skipped_records)} damaged records (first at "
                         f"byte {off}: {why})")
        if self.orphans:
            parts.append(f"{self.orphans} messages of undefined channels skipped")
        return "; ".join(parts)


class LogReader:
    """Front-to-back reader of one MCAP file (see the module doc); single pass.

    After iterating: :attr:`report` (how much was readable), :attr:`channels` (id ->
    ChannelInfo), :attr:`metadata` (name -> dict, e.g. ``zenav``: run name and config);
    after :meth:`transitions`, :attr:`invalid_transitions` and
    :attr:`duplicate_transitions`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such MCAP file")
        self.report = ReadReport(str(self.path), self.path.stat().st_size)
        self.channels: dict[int, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.invalid_transitions = 0
        self.duplicate_transitions = 0
        self._schemas: dict[int, Schema] = {}

    def messages(self, topic_filter: Callable[[str], bool] | None = None
                 ) -> Iterator[LogMessage]:
        """Every readable message in file order; ``topic_filter(topic)`` False skips
        (counted in the report anyway). The report is final once this is exhausted."""
        with open(self.path, "rb") as f:
            for offset, record in self._records(f):
                if isinstance(record, Chunk):
                    yield from self._chunk(offset, record, topic_filter)
                elif isinstance(record, Message):
                    yield from self._message(record, topic_filter)
                else:
                    self._definition(record)

    def _records(self, f: io.BufferedReader) -> Iterator[tuple[int, object]]:
        rep = self.report
        size = rep.file_bytes
        if f.read(len(MAGIC)) != MAGIC:
            self._stop(0, "not an MCAP file (bad magic)")
            return
        offset = len(MAGIC)
        while True:
            rep.read_bytes = offset
            head = f.read(9)
            if not head:
                self._stop(offset, "file ends without a footer")
                return
            if len(head) < 9:
                self._stop(offset, f"truncated record header ({len(head)} of 9 bytes)")
                return
            opcode, length = struct.unpack("<BQ", head)
            end = offset + 9 + length
            if end > size:
                self._stop(offset, f"record (opcode 0x{opcode:02x}) of {length} bytes "
                                   f"runs past the end of the file: truncated or corrupt")
                return
            body = f.read(length)
            record = self._parse(offset, opcode, body) if opcode in _PARSED else None
            if record is not None:
                if isinstance(record, Chunk):
                    rep.chunks += 1
                yield offset, record
                if isinstance(record, Footer):
                    rep.read_bytes = end
                    rep.complete = f.read(len(MAGIC)) == MAGIC
                    if not rep.complete:
                        self._stop(end, "footer not followed by the closing magic")
                    return
            elif opcode not in _KNOWN:
                rep.skipped_records.append((offset, f"unknown opcode 0x{opcode:02x}"))
            offset = end

    def _parse(self, offset: int, opcode: int, body: bytes) -> object | None:
        """The record in ``body``, or None (counted as skipped) when it does not parse."""
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == Opcode.MESSAGE:
                return Message.read(stream, len(body))
            return _PARSED[opcode].read(stream)  # type: ignore[attr-defined]
        except Exception as exc:  # a damaged body: mcap raises struct / EOF / Unicode...
            self.report.skipped_records.append(
                (offset, f"unreadable {Opcode(opcode).name} ({type(exc).__name__})"))
            return None

    def _stop(self, offset: int, reason: str) -> None:
        """Record where and why reading stopped early."""
        self.report.stopped_at = offset
        self.report.stop_reason = reason
        self.report.read_bytes = offset

    def _chunk(self, offset: int, chunk: Chunk, topic_filter: Callable[[str], bool] | None
               ) -> Iterator[LogMessage]:
        try:
            if chunk.uncompressed_size > MAX_CHUNK_BYTES:
                raise ValueError(f"claims {chunk.uncompressed_size} uncompressed bytes")
            records = breakup_chunk(chunk, validate_crc=True)
        except Exception as exc:  # zstd / lz4 / CRC errors, a damaged record inside
            self.report.bad_chunks.append((offset, f"{type(exc).__name__}: {exc}"))
            return
        for record in records:
            if isinstance(record, Message):
                yield from self._message(record, topic_filter)
            else:
                self._definition(record)

    def _definition(self, record: object) -> None:
        if isinstance(record, Schema):
            self._schemas[record.id] = record
        elif isinstance(record, Channel):
            schema = self._schemas.get(record.schema_id)
            self.channels[record.id] = ChannelInfo(
                record.id, record.topic, record.message_encoding,
                schema.name if schema else "", schema.data if schema else b"")
        elif isinstance(record, Metadata):
            if record.name == CHANNEL_METADATA:
                self._channel_from_metadata(record.metadata)
            else:
                self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Statistics):
            self.report.statistics = record
            self.report.has_summary = True

    def _channel_from_metadata(self, meta: dict[str, str]) -> None:
        try:
            cid = int(meta["id"])
            if cid not in self.channels:
                self.channels[cid] = ChannelInfo(cid, meta["topic"], meta["message_encoding"],
                                                 meta.get("schema_name", ""))
        except (KeyError, ValueError):
            pass  # not a record of ours: nothing to learn from it

    def _message(self, record: Message, topic_filter: Callable[[str], bool] | None
                 ) -> Iterator[LogMessage]:
        self.report.messages += 1
        channel = self.channels.get(record.channel_id)
        if channel is None:
            self.report.orphans += 1
            return
        if topic_filter is None or topic_filter(channel.topic):
            yield LogMessage(channel, record.sequence, record.log_time, record.publish_time,
                             record.data)

    def transitions(self) -> Iterator[TransitionBatch]:
        """Every valid TransitionBatch in the file once, in file order: invalid payloads,
        damaged parts and repeats of an ``(actor_id, stream, seq)`` already yielded (an
        older recorder wrote resent batches again) are skipped, see :attr:`report`,
        :attr:`invalid_transitions` and :attr:`duplicate_transitions`."""
        seen = SeenBatches()
        for m in self.messages(_is_transitions_topic):
            try:
                batch = decode_transitions(m.data)
            except ProtocolError:
                self.invalid_transitions += 1
                continue
            if seen.first(batch.actor_id, batch.stream, batch.seq):
                yield batch
            else:
                self.duplicate_transitions += 1


def _is_transitions_topic(topic: str) -> bool:
    head, _, last = topic.rpartition("/")
    return head.endswith("/transitions") and last.isdigit()


def load_transitions(path: str | Path) -> Iterator[TransitionBatch]:
    """The recorded TransitionBatch messages of ``path`` for a warm start (``learner.
    warm_start``), each batch once; tolerant of damage. Use :class:`LogReader` to also get the report."""
    return LogReader(path).transitions()


def damage_exit_code(report: ReadReport, strict: bool) -> int:
    """0, or 1 when the file is damaged and ``strict`` is set or nothing could be read."""
    if report.damaged and (strict or report.messages == 0):
        return 1
    return 0
