"""Replay a recording: republish its raw zenav messages on Zenoh under their keys.

Only raw channels (``message_encoding="msgpack"``, topic ``zenav/<run>/...``) are
republished, byte for byte; the Foxglove channels are derived data and stay in the file.
Each key gets a publisher with the QoS of its kind (:data:`deploy.runtime.session.QOS`):
transitions and episodes are reliable with BLOCK congestion control, so a listening
learner receives every batch. Pacing follows the recorded receive times (log time):
``rate=1`` is recorded speed, ``rate=2`` twice as fast, ``rate=None`` as fast as
possible. A damaged file replays everything before the damage (see
:class:`recorder.reader.LogReader`).
"""

from __future__ import annotations

import fnmatch
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from deploy.runtime.config import RunConfig
from protocol.keys import ROOT, Keys
from recorder.reader import LogMessage, LogReader, ReadReport
from recorder.recorder import RAW_ENCODING, key_kind
from deploy.runtime.session import declare_publisher, open_session, wait_matching

_PUBLISHER_KIND = {"transitions": "transitions", "episodes": "episodes", "weights": "weights"}
"""QoS kind per key kind; everything else (metrics, camera, unknown) gets ``metrics``."""


@dataclass
class ReplayReport:
    """What a replay did: ``read`` (how much of the file was readable), ``published``
    messages per output key, ``filtered`` raw messages left out by the topic filter,
    ``elapsed_s`` wall time (s), ``subscriber_matched`` whether a transitions subscriber
    matched within the wait (None when not waited)."""

    read: ReadReport
    published: dict[str, int] = field(default_factory=dict)
    filtered: int = 0
    elapsed_s: float = 0.0
    subscriber_matched: bool | None = None

    @property
    def total_published(self) -> int:
        return sum(self.published.values())

    @property
    def messages_per_s(self) -> float:
        return self.total_published / self.elapsed_s if self.elapsed_s > 0 else 0.0


def topic_matcher(patterns: list[str] | None) -> Callable[[str], bool]:
    """``match(topic) -> bool`` for shell globs, each tried on the full key
    (``zenav/run/transitions/3``) and on the part after ``zenav/<run>/``
    (``transitions/3``, so ``transitions/*`` selects every actor). None matches all."""
    if not patterns:
        return lambda topic: True

    def match(topic: str) -> bool:
        rel = topic.split("/", 2)[2] if topic.count("/") >= 2 else topic
        return any(fnmatch.fnmatchcase(topic, p) or fnmatch.fnmatchcase(rel, p)
                   for p in patterns)
    return match


def _is_raw(m: LogMessage) -> bool:
    return m.channel.message_encoding == RAW_ENCODING and m.topic.startswith(ROOT + "/")


def _rename(topic: str, run_name: str | None) -> str:
    if run_name is None:
        return topic
    _, _, rest = topic.split("/", 2)
    return f"{ROOT}/{run_name}/{rest}"


class _Publishers:
    """One publisher per output key, QoS by key kind; waits once for a subscriber."""

    def __init__(self, session: zenoh.Session, wait_s: float) -> None:
        self._session = session
        self._wait_s = wait_s
        self._by_key: dict[str, zenoh.Publisher] = {}
        self.matched: bool | None = None

    def get(self, key: str) -> zenoh.Publisher:
        pub = self._by_key.get(key)
        if pub is None:
            run = key.split("/", 2)[1]
            kind, _ = key_kind(Keys(run), key)
            pub = declare_publisher(self._session, key, _PUBLISHER_KIND.get(kind, "metrics"))
            if self._wait_s > 0 and kind == "transitions":
                self.matched = wait_matching(pub, self._wait_s)  # a learner may be starting
                self._wait_s = 0.0
            self._by_key[key] = pub
        return pub

    def close(self) -> None:
        for pub in self._by_key.values():
            pub.undeclare()
        self._by_key.clear()


def replay(path: str | Path, cfg: RunConfig, rate: float | None = 1.0,
           topics: list[str] | None = None, run_name: str | None = None, *,
           session: zenoh.Session | None = None, wait_subscriber_s: float = 0.0,
           stop: threading.Event | None = None) -> ReplayReport:
    """Republish the raw messages of ``path``.

    Args:
        path: an MCAP file written by the recorder (damaged files replay up to the damage).
        cfg: run configuration; its ``[zenoh]`` section opens the session.
        rate: speed factor over the recorded receive times (1 = recorded speed); None =
            as fast as possible.
        topics: shell globs selecting topics (see :func:`topic_matcher`); None = all.
        run_name: republish under ``zenav/<run_name>/`` instead of the recorded run.
        session: an open session to publish with (kept open); None opens a ``replay``
            session from ``cfg`` and closes it at the end.
        wait_subscriber_s: before the first transitions, wait up to this long (s) for a
            subscriber (a learner) to match, so nothing is published to nobody.
        stop: set it to end the replay early.
    """
    if rate is not None and not rate > 0:
        raise ValueError(f"replay rate must be > 0 (or None for as fast as possible), got "
                         f"{rate!r}")
    if run_name is not None:
        Keys(run_name)  # a clear error for a bad name before anything is sent
    reader = LogReader(path)
    report = ReplayReport(reader.report)
    match = topic_matcher(topics)
    own = session is None
    session = session if session is not None else open_session(cfg, "replay")
    publishers = _Publishers(session, wait_subscriber_s)
    t_start = time.monotonic()
    first_log: int | None = None
    try:
        for m in reader.messages(lambda t: t.startswith(ROOT + "/")):
            if stop is not None and stop.is_set():
                break
            if not _is_raw(m):
                continue
            if not match(m.topic):
                report.filtered += 1
                continue
            if rate is not None:
                first_log = m.log_time_ns if first_log is None else first_log
                delay = t_start + (m.log_time_ns - first_log) / 1e9 / rate - time.monotonic()
                if delay > 0:
                    (stop.wait if stop is not None else time.sleep)(delay)
            key = _rename(m.topic, run_name)
            publishers.get(key).put(m.data)
            report.published[key] = report.published.get(key, 0) + 1
    finally:
        report.elapsed_s = time.monotonic() - t_start
        report.subscriber_matched = publishers.matched
        publishers.close()
        if own:
            session.close()
    return report
