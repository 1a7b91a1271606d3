"""The recorder: every message under ``zenav/<run>/**`` into one MCAP file.

A Zenoh subscriber with a FIFO handler queues samples; one writer thread drains it,
so Zenoh's threads never wait on the disk unless the queue is full (then the FIFO
pushes back on the publishers: nothing is dropped). Per sample:

- a TransitionBatch whose ``(actor_id, stream, seq)`` was recorded already (an actor
  resending after a learner crash, :mod:`recorder.dedupe`) is counted in
  ``duplicates`` and not written again, raw or derived;
- the raw payload goes to channel ``<key expression>`` (``message_encoding="msgpack"``,
  jsonschema ``zenav.<MessageType>``), log time = receive time, publish time = the
  message's own ``sent_time_ns`` / ``time_ns`` (else the Zenoh timestamp, else receive
  time), all Unix ns; an undecodable payload is recorded anyway and counted;
- with ``recorder.foxglove`` Foxglove JSON channels are derived (see
  :mod:`recorder.foxglove`): ``/actor<id>/pose`` / ``tf`` / ``scan`` from the
  ``pose`` / ``ranges_m`` columns of each TransitionBatch (at most ``viz_hz`` rows per
  second per actor; log time = the row's estimated wall time), ``/actor<id>/camera``
  from camera frames, ``/episodes`` and ``/metrics/<component>``.

Camera frames: the depth service is queried (``depth/infer``), and a subscriber never
sees queries, so an actor that wants its camera recorded puts a DepthRequest on
``zenav/<run>/camera/<actor_id>`` (``Keys.camera``) every
``recorder.camera_every`` env steps; the recorder stores it raw and as a JPEG / PNG
``foxglove.CompressedImage``.

Usage::

    with Recorder(cfg, "runs/x/run.mcap") as rec:
        ...                      # the run
    print(rec.stats.total_messages)
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from protocol.codec import ProtocolError
from deploy.runtime.config import RunConfig, config_from_toml
from protocol.keys import Keys
from recorder import foxglove as fg
from recorder.dedupe import SeenBatches
from recorder.schemas import (
    EPISODE_JSON_SCHEMA, METRICS_JSON_SCHEMA, json_schema, message_schemas,
)
from recorder.writer import RECORDER_METADATA, LogWriter, WriteStats
from protocol.messages import (
    DepthRequest, EpisodeStats, Message, Metrics, TransitionBatch, decode,
)
from deploy.runtime.session import declare_alive, open_session, stop_on_signals

log = logging.getLogger(__name__)

RAW_ENCODING = "msgpack"
QUEUE_CAPACITY = 1024
"""Samples the FIFO holds before it blocks Zenoh (and, through BLOCK, the publishers):
about 12 MB of 64-row batches, seconds of a 4-actor run."""
_IDLE_SLEEP_S = 0.005

_KIND_SCHEMA = {"transitions": "transitions", "episodes": "episode", "metrics": "metrics",
                "weights": "weights", "receipts": "receipts", "camera": "depth_request"}
"""Message TYPE expected on each key kind, which fixes the schema of its channel."""


def key_kind(keys: Keys, key: str) -> tuple[str, Any]:
    """``(kind, id)`` as :meth:`Keys.parse`; keys of no known layout give
    ``("other", None)`` (recorded raw all the same)."""
    try:
        return keys.parse(key)
    except ProtocolError:
        return "other", None


def message_time_ns(msg: Message) -> int | None:
    """The message's own Unix timestamp (ns): ``sent_time_ns`` or ``time_ns``."""
    t = getattr(msg, "sent_time_ns", None)
    return t if t is not None else getattr(msg, "time_ns", None)


@dataclass
class RecordStats:
    """Counts of a recording: ``write`` (messages / bytes per channel, file size),
    ``received`` samples, ``invalid`` payloads that failed to decode (recorded raw
    anyway), ``duplicates`` transition batches received again (a resend: not written),
    ``errors`` samples that raised while being recorded (logged, skipped)."""

    write: WriteStats = field(default_factory=WriteStats)
    received: int = 0
    invalid: int = 0
    duplicates: int = 0
    errors: int = 0

    @property
    def total_messages(self) -> int:
        return self.write.total_messages


class Recorder:
    """Record run ``cfg.run.name`` to ``out_path`` until :meth:`stop`.

    Args:
        cfg: the run configuration (``[recorder]``, ``[zenoh]``, ``[env]`` for the scan
            geometry, ``run.name``).
        out_path: the MCAP file to write (parent folders are created).
        session: an open Zenoh session to subscribe with; None opens one of role
            ``recorder`` from ``cfg`` (and closes it on stop).
    """

    def __init__(self, cfg: RunConfig, out_path: str | Path,
                 session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.run.name)
        self.out_path = Path(out_path)
        self._session = session
        self._own_session = session is None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscriber: zenoh.Subscriber | None = None
        self._writer: LogWriter | None = None
        self._scan = fg.ScanGeometry.from_config(cfg)
        self._prev_sent: dict[int, tuple[int, int]] = {}  # actor -> (seq, sent_time_ns)
        self._last_viz: dict[int, int] = {}  # actor -> row time (ns) last drawn
        self._seen = SeenBatches()
        self.stats = RecordStats()

    def start(self) -> Recorder:
        """Open the file, subscribe, start the writer thread; returns self."""
        rc = self.cfg.recorder
        self._writer = LogWriter(self.out_path, rc.chunk_size, rc.flush_interval_s,
                                 metadata={"run": self.cfg.run.name,
                                           "config_toml": self.cfg.to_toml()})
        self.stats.write = self._writer.stats
        self._t_start, self._cpu_start = time.monotonic(), time.process_time()
        if self._session is None:
            self._session = open_session(self.cfg, "recorder")
        self._subscriber = self._session.declare_subscriber(
            self.keys.root_all, zenoh.handlers.FifoChannel(QUEUE_CAPACITY))
        self._thread = threading.Thread(target=self._loop, name="zenav-recorder", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> RecordStats:
        """Stop after writing what has arrived, write the recorder's own account (Metadata
        ``zenav.recorder``: counts, wall and CPU seconds of this process, all threads),
        the summary and the footer; close the file (and the session if this recorder
        opened it). Idempotent."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
        if self._writer is not None and not self._writer.closed:
            s = self.stats
            self._writer.add_metadata(RECORDER_METADATA, {
                "received": str(s.received), "invalid": str(s.invalid),
                "duplicates": str(s.duplicates), "errors": str(s.errors),
                "wall_s": f"{time.monotonic() - self._t_start:.3f}",
                "process_cpu_s": f"{time.process_time() - self._cpu_start:.3f}"})
            self._writer.close()
        if self._own_session and self._session is not None:
            self._session.close()
            self._session = None
        return self.stats

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _loop(self) -> None:
        sub, writer = self._subscriber, self._writer
        assert sub is not None and writer is not None
        while True:
            sample = sub.try_recv()
            if sample is None:
                if self._stop.is_set():
                    return  # queue drained after the stop request
                writer.maybe_flush()
                time.sleep(_IDLE_SLEEP_S)
                continue
            try:
                self._record(sample, writer)
            except Exception:  # a bad sample must never end the recording
                self.stats.errors += 1
                log.exception("recorder: failed to record a sample on %s", sample.key_expr)

    def _record(self, sample: zenoh.Sample, writer: LogWriter) -> None:
        recv_ns = time.time_ns()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        self.stats.received += 1
        try:
            msg: Message | None = decode(payload)
        except ProtocolError as exc:
            msg = None
            self.stats.invalid += 1
            log.warning("recorder: %s: undecodable payload recorded raw (%s)", key, exc)
        if isinstance(msg, TransitionBatch) and not self._seen.first(
                msg.actor_id, msg.stream, msg.seq):
            self.stats.duplicates += 1
            return
        kind, _ = key_kind(self.keys, key)
        publish_ns = (message_time_ns(msg) if msg is not None else None) or _zenoh_time_ns(
            sample) or recv_ns
        mtype = _KIND_SCHEMA.get(kind) or (msg.TYPE if msg is not None else None)
        schema_name, schema_data = message_schemas().get(mtype, (None, b""))
        cid = writer.channel(key, RAW_ENCODING, schema_name, schema_data,
                             {"zenoh_encoding": str(sample.encoding)})
        writer.write(key, cid, payload, recv_ns, publish_ns)
        if msg is not None and self.cfg.recorder.foxglove:
            self._foxglove(msg, kind, writer)

    def _json(self, writer: LogWriter, topic: str, schema: str, obj: dict[str, Any],
              time_ns: int) -> None:
        cid = writer.channel(topic, "json", schema, json_schema(schema))
        writer.write(topic, cid, json.dumps(obj, separators=(",", ":")).encode(), time_ns,
                     time_ns)

    def _foxglove(self, msg: Message, kind: str, writer: LogWriter) -> None:
        if isinstance(msg, TransitionBatch):
            self._transitions(msg, writer)
        elif isinstance(msg, EpisodeStats):
            self._json(writer, "/episodes", EPISODE_JSON_SCHEMA["title"], fg.episode_json(msg),
                       msg.time_ns)
        elif isinstance(msg, Metrics):
            self._json(writer, f"/metrics/{msg.component}", METRICS_JSON_SCHEMA["title"],
                       fg.metrics_json(msg), msg.time_ns)
        elif isinstance(msg, DepthRequest) and kind == "camera":
            image = fg.compressed_image(msg.sent_time_ns, msg, self.cfg.recorder.image_format)
            self._json(writer, fg.topic(msg.actor_id, "camera"), "foxglove.CompressedImage",
                       image, msg.sent_time_ns)

    def _viz_rows(self, actor_id: int, times: list[int]) -> list[int]:
        """Rows to draw: at most ``viz_hz`` per actor by row time (every row when it is
        0), so the recorder's cost stays bounded however fast the simulator runs."""
        hz = self.cfg.recorder.viz_hz
        if hz <= 0:
            return list(range(len(times)))
        period = int(1e9 / hz)
        last = self._last_viz.get(actor_id, -period)
        rows = []
        for i, t in enumerate(times):
            if t - last >= period:
                rows.append(i)
                last = t
        self._last_viz[actor_id] = last
        return rows

    def _transitions(self, batch: TransitionBatch, writer: LogWriter) -> None:
        aid, n = batch.actor_id, len(batch)
        prev = self._prev_sent.get(aid)
        self._prev_sent[aid] = (batch.seq, batch.sent_time_ns)
        if batch.pose is None:
            return
        prev_sent = prev[1] if prev is not None and prev[0] == batch.seq - 1 else None
        times = fg.row_times(prev_sent, batch.sent_time_ns, n).tolist()
        rows = self._viz_rows(aid, times)
        if not rows:
            return
        pose = batch.pose[rows].astype(float).round(5).tolist()
        ranges = (batch.ranges_m[rows].astype(float).round(4).tolist()
                  if batch.ranges_m is not None else None)
        for j, i in enumerate(rows):
            t = times[i]
            x, y, yaw = pose[j]
            self._json(writer, fg.topic(aid, "pose"), "foxglove.PoseInFrame",
                       fg.pose_in_frame(t, x, y, yaw), t)
            self._json(writer, fg.topic(aid, "tf"), "foxglove.FrameTransform",
                       fg.frame_transform(t, aid, x, y, yaw), t)
            if ranges is not None:
                self._json(writer, fg.topic(aid, "scan"), "foxglove.LaserScan",
                           fg.laser_scan(t, aid, ranges[j], self._scan), t)


def record_until_stopped(cfg: RunConfig, out_path: str | Path, listen: list[str] | None = None,
                         duration_s: float | None = None,
                         progress: Callable[[float, RecordStats], None] | None = None,
                         progress_every_s: float = 10.0,
                         stop_signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)
                         ) -> RecordStats:
    """Record in this process until one of ``stop_signals`` arrives (or ``duration_s``
    seconds pass), then close the file cleanly: the loop of ``zenav record`` and of
    :func:`run_recorder`. Once subscribed, the recorder holds the liveliness token
    ``alive/recorder/<pid>``, so a launcher can wait for it before starting actors.

    ``listen``: endpoints of the recorder's own session; ``progress(elapsed_s, stats)``
    is called every ``progress_every_s`` seconds."""
    stop = threading.Event()
    previous = stop_on_signals(stop, stop_signals)
    session = open_session(cfg, "recorder", listen)
    try:
        recorder = Recorder(cfg, out_path, session=session).start()
        token = declare_alive(session, recorder.keys, "recorder", os.getpid())
        try:
            t0 = time.monotonic()
            next_progress = t0 + progress_every_s
            while not stop.wait(0.1):
                now = time.monotonic()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                if progress is not None and now >= next_progress:
                    next_progress = now + progress_every_s
                    progress(now - t0, recorder.stats)
        finally:
            token.undeclare()
            stats = recorder.stop()
    finally:
        session.close()
        for sig, h in previous.items():
            signal.signal(sig, h)
    return stats


def run_recorder(config_toml: str, out_path: str) -> None:
    """Child-process entry of ``zenav up`` (``spawn`` target): record the run described
    by ``config_toml`` to ``out_path`` until SIGTERM. SIGINT is ignored: on Ctrl-C the
    launcher stops the actors first and the recorder last, so it keeps their final
    batches."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cfg = config_from_toml(config_toml, "zenav up recorder config")
    stats = record_until_stopped(cfg, out_path, stop_signals=(signal.SIGTERM,))
    log.info("recorder: %s: %d messages, %d bytes, %d duplicate batches not written",
             out_path, stats.total_messages, stats.write.file_bytes, stats.duplicates)


def _zenoh_time_ns(sample: zenoh.Sample) -> int | None:
    ts = sample.timestamp
    return ts.get_time_as_ntp64().as_nanos() if ts is not None else None
