"""Resent transition batches are recorded, inspected, plotted and warm-started once.

An actor resends its outbox after a learner crash with the same ``(actor_id, stream,
seq)`` and the same bytes; the recorder (real Zenoh on loopback, real MCAP file) must
write each batch once, and readers of an older file that holds a batch twice must count
it once. A genuine gap is still a gap.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from deploy.runtime.config import load_config
from deploy.runtime.session import open_session, transitions_publisher, wait_for
from protocol.keys import Keys
from protocol.messages import TransitionBatch
from recorder import LogReader, Recorder, inspect_log, load_transitions
from recorder.dedupe import SeenBatches
from recorder.plot import load_curves
from recorder.schemas import message_schemas
from recorder.writer import LogWriter

RUN = "deduptest"
ROWS = 16
STREAM, STREAM2 = 1_000_000, 2_000_000


@functools.cache  # one encoding per batch: a resend is the same bytes (actors/outbox.py)
def _batch(actor: int, stream: int, seq: int) -> bytes:
    rng = np.random.default_rng([actor, stream, seq])
    return TransitionBatch(
        actor_id=actor, stream=stream, seq=seq, first_step=seq * ROWS, policy_version=-1,
        obs=rng.random((ROWS, 14), dtype=np.float32), action=rng.uniform(-1, 1, (ROWS, 2)),
        reward=rng.normal(size=ROWS).astype(np.float32),
        next_obs=rng.random((ROWS, 14), dtype=np.float32),
        terminated=np.zeros(ROWS, bool), truncated=np.zeros(ROWS, bool),
        pose=rng.uniform(-3, 3, (ROWS, 3)), ranges_m=rng.uniform(0.1, 3, (ROWS, 10))).encode()


# What an actor puts: actor 0 sends seq 0-7, a learner crash rewinds it to seq 4 (a
# resend of 4-7, byte for byte), it goes on to 9, then restarts (a new stream from 0);
# actor 1 never sends seq 3 (a genuine gap) and is never resent.
SENT: list[tuple[int, int, int]] = (
    [(0, STREAM, s) for s in range(8)] + [(0, STREAM, s) for s in range(4, 10)]
    + [(0, STREAM2, s) for s in range(3)] + [(1, STREAM, s) for s in range(8) if s != 3])
RESENT = 4
UNIQUE = {0: 10 + 3, 1: 7}  # distinct batches per actor


def _inspect_expectations(path: Path, duplicates: int) -> None:
    ins = inspect_log(path)
    a0, a1 = ins.actors[0], ins.actors[1]
    assert (a0.batches, a0.transitions, a0.duplicates, a0.streams) == (
        UNIQUE[0], UNIQUE[0] * ROWS, duplicates, 2)
    assert (a0.missing_batches, a0.gaps, a0.steps_missing) == (0, [], 0)
    assert (a1.batches, a1.duplicates, a1.missing_batches, a1.gaps, a1.steps_missing) == (
        UNIQUE[1], 0, 1, [(3, 3)], ROWS)


def test_recorder_writes_a_resent_batch_once(endpoint, tmp_path):
    cfg = load_config(None, [f'zenoh.connect=["{endpoint}"]', f"run.name={RUN}",
                             "recorder.viz_hz=0", "recorder.flush_interval_s=0.05"])
    keys = Keys(RUN)
    path = tmp_path / "run.mcap"
    rec = Recorder(cfg, path).start()
    session = open_session(cfg, "actor")
    try:
        pubs = [transitions_publisher(session, keys, a) for a in (0, 1)]
        for p in pubs:
            assert wait_for(lambda: p.matching_status.matching, 5.0)
        for actor, stream, seq in SENT:
            pubs[actor].put(_batch(actor, stream, seq))
        assert wait_for(lambda: rec.stats.received >= len(SENT), 10.0)
    finally:
        stats = rec.stop()
        session.close()
    assert (stats.received, stats.duplicates, stats.errors) == (len(SENT), RESENT, 0)

    counts: dict[str, int] = {}
    payloads: dict[int, list[bytes]] = {0: [], 1: []}
    with open(path, "rb") as f:  # the mcap library as an independent reader
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if "/transitions/" in channel.topic:
                payloads[int(channel.topic.rsplit("/", 1)[1])].append(message.data)
    first_copies = {a: list(dict.fromkeys(_batch(*k) for k in SENT if k[0] == a))
                    for a in (0, 1)}
    assert payloads == first_copies  # each batch once, in the order first received
    assert counts["/actor0/pose"] == counts["/actor0/scan"] == UNIQUE[0] * ROWS
    assert counts["/actor1/pose"] == UNIQUE[1] * ROWS

    _inspect_expectations(path, duplicates=0)
    assert inspect_log(path).recorder["duplicates"] == str(RESENT)
    batches = list(load_transitions(path))
    assert sorted((b.actor_id, b.stream, b.seq) for b in batches) == sorted(set(SENT))


@pytest.fixture
def older_file(tmp_path) -> Path:
    """A recording as a recorder without deduplication wrote it: every put, resends
    included, on the raw transitions channels."""
    path = tmp_path / "old.mcap"
    writer = LogWriter(path, 1 << 16, 1.0, metadata={"run": RUN})
    schema_name, schema_data = message_schemas()["transitions"]
    t = 1_700_000_000_000_000_000
    for i, (actor, stream, seq) in enumerate(SENT):
        topic = f"zenav/{RUN}/transitions/{actor}"
        cid = writer.channel(topic, "msgpack", schema_name, schema_data)
        writer.write(topic, cid, _batch(actor, stream, seq), t + i * 10**6, t + i * 10**6)
    writer.close()
    return path


def test_readers_of_an_older_file_count_a_resent_batch_once(older_file):
    _inspect_expectations(older_file, duplicates=RESENT)
    reader = LogReader(older_file)
    batches = list(reader.transitions())
    assert [(b.actor_id, b.stream, b.seq) for b in batches] == list(dict.fromkeys(SENT))
    assert reader.duplicate_transitions == RESENT
    assert load_curves(older_file).step_total[-1] == sum(UNIQUE.values()) * ROWS


def test_warm_start_loads_a_resent_batch_once(endpoint, older_file, tmp_path):
    from learner.process import Learner, warm_start

    cfg = load_config(None, ["zenoh.mode=client", f'zenoh.connect=["{endpoint}"]',
                             f"run.name={RUN}-learner", "sac.hidden=[16, 16]"])
    session = open_session(cfg, "learner")
    try:
        learner = Learner(cfg, session, tmp_path / "fresh")
        try:
            added = warm_start(learner, load_transitions(older_file))
            assert added == len(learner.buffer) == sum(UNIQUE.values()) * ROWS
            assert learner.ingest.rejected == 0
        finally:
            learner.close()
    finally:
        session.close()


def test_seen_batches_memory_stays_bounded():
    seen = SeenBatches(max_above=4, max_streams=2)
    assert [seen.first(0, 7, s) for s in (0, 1, 2, 1, 0)] == [True] * 3 + [False] * 2
    assert [seen.first(0, 7, s) for s in (4, 5, 3, 4)] == [True] * 3 + [False]
    s = seen._streams[(0, 7)]
    assert (s.floor, s.above) == (5, set())  # contiguous again: nothing held above it
    # A gap at 6 that never fills: past max_above seqs above it, it is given up.
    assert all(seen.first(0, 7, q) for q in range(7, 12))
    assert (s.floor, s.above) == (11, set())
    # Streams: the least recently seen goes first.
    seen.first(1, 1, 0)
    seen.first(2, 1, 0)
    assert set(seen._streams) == {(1, 1), (2, 1)}
    assert seen.duplicates == 3
