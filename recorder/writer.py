"""An MCAP file being written: channels by topic, schemas by name, per-channel sequence
numbers, zstd chunks closed at ``chunk_size`` bytes or at least every
``flush_interval_s`` seconds.

Crash safety: the ``mcap`` Writer closes a chunk only when it outgrows ``chunk_size``;
:meth:`LogWriter.maybe_flush` also closes it on a timer (``Writer.flush()``, mcap >= 1.6)
and flushes the file, so a killed process loses at most the last interval. Every new
channel is also announced in a top-level Metadata record ``zenav.channel`` (outside any
chunk), so a reader can still name the messages of later chunks when the chunk that
carried the Channel record is damaged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

CHANNEL_METADATA = "zenav.channel"
"""Name of the Metadata record that repeats each Channel record outside the chunks."""
RECORDER_METADATA = "zenav.recorder"
"""Name of the Metadata record with the recorder's counts and CPU time, written at close."""

LIBRARY = "zenav recorder (mcap python)"


@dataclass
class WriteStats:
    """What a :class:`LogWriter` wrote: messages and payload bytes per topic, chunks
    closed by the timer, the file size at close (bytes)."""

    messages: dict[str, int] = field(default_factory=dict)
    payload_bytes: dict[str, int] = field(default_factory=dict)
    timed_flushes: int = 0
    file_bytes: int = 0

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    @property
    def total_payload_bytes(self) -> int:
        return sum(self.payload_bytes.values())


class LogWriter:
    """Write messages to a new MCAP file at ``path`` (overwritten).

    Args:
        path: output file.
        chunk_size: close a chunk once its uncompressed records exceed this (bytes).
        flush_interval_s: close the open chunk and flush the file at least this often
            (checked whenever :meth:`write` or :meth:`maybe_flush` runs).
        metadata: written as a Metadata record ``zenav`` (e.g. the run configuration).
    """

    def __init__(self, path: str | Path, chunk_size: int, flush_interval_s: float,
                 metadata: dict[str, str] | None = None) -> None:
        if not hasattr(Writer, "flush"):
            raise RuntimeError("the recorder needs mcap >= 1.6 (Writer.flush)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=LIBRARY)
        if metadata:
            self._writer.add_metadata("zenav", metadata)
        self._flush_interval_s = flush_interval_s
        self._oldest_unflushed: float | None = None  # monotonic s of the oldest message
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._channels: dict[str, int] = {}
        self._next_seq: dict[int, int] = {}
        self.stats = WriteStats()
        self.closed = False

    def _schema_id(self, name: str, data: bytes) -> int:
        key = (name, data)
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(name, "jsonschema", data)
        return self._schemas[key]

    def channel(self, topic: str, message_encoding: str, schema_name: str | None,
                schema_data: bytes = b"", metadata: dict[str, str] | None = None) -> int:
        """The id of the channel ``topic`` (registered on first use with its encoding and
        jsonschema ``schema_name`` / ``schema_data``; None = no schema)."""
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema_id(schema_name, schema_data) if schema_name else 0
            cid = self._writer.register_channel(topic, message_encoding, sid, metadata or {})
            self._channels[topic] = cid
            self._next_seq[cid] = 0
            self._writer.add_metadata(CHANNEL_METADATA, {
                "id": str(cid), "topic": topic, "message_encoding": message_encoding,
                "schema_name": schema_name or ""})
        return cid

    def write(self, topic: str, channel_id: int, data: bytes, log_time_ns: int,
              publish_time_ns: int) -> None:
        """Append one message; its sequence number is its index in the channel (0, 1, ...)."""
        seq = self._next_seq[channel_id]
        self._next_seq[channel_id] = seq + 1
        self._writer.add_message(channel_id, log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=seq & 0xFFFFFFFF)
        self.stats.messages[topic] = self.stats.messages.get(topic, 0) + 1
        self.stats.payload_bytes[topic] = self.stats.payload_bytes.get(topic, 0) + len(data)
        if self._oldest_unflushed is None:
            self._oldest_unflushed = time.monotonic()
        self.maybe_flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A top-level Metadata record ``name`` (string keys and values)."""
        self._writer.add_metadata(name, data)

    def maybe_flush(self) -> None:
        """Close the open chunk and flush the file once its oldest message has waited
        ``flush_interval_s``: no message stays only in memory longer than that."""
        oldest = self._oldest_unflushed
        if oldest is not None and time.monotonic() - oldest >= self._flush_interval_s:
            self._writer.flush()
            self.stats.timed_flushes += 1
            self._oldest_unflushed = None

    def close(self) -> WriteStats:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        if not self.closed:
            self.closed = True
            self._writer.finish()
            self._file.close()
            self.stats.file_bytes = self.path.stat().st_size
        return self.stats
