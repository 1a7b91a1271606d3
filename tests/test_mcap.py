"""MCAP recording, replay, inspection and damage recovery over real Zenoh sessions.

One module-scoped recording: an in-process router on a free loopback port, a Recorder
in its own session, and publisher sessions putting real zenav messages (two actors'
TransitionBatch with pose / ranges, one deliberately skipped batch, episodes, learner
metrics, camera frames and one undecodable payload). Files are read back with the
``mcap`` library as an independent client wherever a test checks content.
"""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.records import Chunk, Message as McapMessage
from PIL import Image

from protocol.camera import beam_angles
from deploy.runtime.config import load_config
from protocol.keys import Keys
from recorder import (
    LogReader, Recorder, inspect_log, load_transitions, replay,
)
from deploy.commands.common import damage_exit_code
from recorder.foxglove import ScanGeometry
from recorder.inspection import format_text
from recorder.plot import load_curves, plot
from protocol.messages import (
    DepthRequest, EpisodeStats, Metrics, TransitionBatch, decode, decode_transitions,
)
from deploy.runtime.session import (
    declare_publisher, episodes_publisher, metrics_publisher,
    open_session, transitions_publisher, wait_for,
)

ROOT = Path(__file__).resolve().parents[1]
FOXGLOVE = ROOT / "tests" / "data" / "foxglove"
RUN = "mcaptest"
ACTORS, BATCHES, ROWS = 2, 40, 32
SKIPPED = (1, 5)  # actor 1 never publishes its batch seq 5: a gap inspect must report
EPISODES, METRICS, FRAMES = 3, 5, 2


def _batch(rng: np.random.Generator, actor: int, seq: int) -> TransitionBatch:
    n = ROWS
    return TransitionBatch(
        actor_id=actor, seq=seq, first_step=seq * n, policy_version=seq // 10,
        obs=rng.random((n, 14), dtype=np.float32), action=rng.uniform(-1, 1, (n, 2)),
        reward=rng.normal(size=n).astype(np.float32), next_obs=rng.random((n, 14)),
        terminated=rng.random(n) < 0.05, truncated=np.zeros(n, bool),
        pose=np.column_stack([rng.uniform(-4, 4, (n, 2)), rng.uniform(-3, 3, n)]),
        ranges_m=rng.uniform(0.12, 3.5, (n, 10)))




def _cfg(endpoint: str, *extra: str):
    return load_config(None, [f'zenoh.connect=["{endpoint}"]', f"run.name={RUN}", *extra])


@pytest.fixture(scope="module")
def recording(endpoint, tmp_path_factory):
    """Record one short run; returns (path, cfg, published) where ``published`` maps
    each raw key to the payloads put on it, in order."""
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    cfg = _cfg(endpoint, "recorder.chunk_size=4096", "recorder.flush_interval_s=0.05",
               "recorder.viz_hz=0", "recorder.image_format=png")
    keys = Keys(RUN)
    rng = np.random.default_rng(7)
    published: dict[str, list[bytes]] = {}
    rec = Recorder(cfg, path).start()
    session = open_session(cfg, "actor")
    try:
        tpubs = [transitions_publisher(session, keys, a) for a in range(ACTORS)]
        epubs = [episodes_publisher(session, keys, a) for a in range(ACTORS)]
        mpub = metrics_publisher(session, keys, "learner")
        cpub = declare_publisher(session, keys.camera(0), "metrics")
        bogus = declare_publisher(session, keys.metrics("bogus"), "metrics")
        for p in (*tpubs, *epubs, mpub, cpub, bogus):
            assert wait_for(lambda: p.matching_status.matching, 5.0)

        def put(pub, key: str, payload: bytes) -> None:
            pub.put(payload)
            published.setdefault(key, []).append(payload)

        for seq in range(BATCHES):
            for a in range(ACTORS):
                if (a, seq) != SKIPPED:
                    put(tpubs[a], keys.transitions(a), _batch(rng, a, seq).encode())
            if seq % (BATCHES // EPISODES) == 0 and seq:
                for a in range(ACTORS):
                    put(epubs[a], keys.episodes(a), EpisodeStats(
                        a, seq, float(rng.normal(50, 20)), 100, int(seq % 3), "collision"
                        if seq % 2 else "timeout", seq // 10, seq * ROWS, 0.5).encode())
            if seq % (BATCHES // METRICS) == 0:
                put(mpub, keys.metrics("learner"), Metrics("learner", {
                    "updates": seq * 50, "alpha": 0.2 * 0.9 ** seq,
                    "critic_loss": 10.0 / (1 + seq),
                    "actor_loss": -1.0 - seq / 10, "buffer_size": seq * ROWS * ACTORS,
                    "updates_per_s": 400.0, "algo": "sac"}).encode())
            if seq % (BATCHES // FRAMES) == 0:
                rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
                put(cpub, f"zenav/{RUN}/camera/0", DepthRequest(0, seq, rgb).encode())
            time.sleep(0.005)  # spread over time: several timed chunk flushes
        put(bogus, keys.metrics("bogus"), b"\xc1 not msgpack")
        total = sum(map(len, published.values()))
        assert wait_for(lambda: rec.stats.received >= total, 10.0)
    finally:
        stats = rec.stop()
        session.close()
    assert stats.received == total and stats.invalid == 1 and stats.errors == 0
    return path, cfg, published


def _mcap_messages(path: Path):
    """(topic, channel, schema, message) of every message, via the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            yield channel.topic, channel, schema, message


def test_every_published_message_is_in_the_file(recording):
    path, _, published = recording
    got: dict[str, list] = {}
    for topic, channel, schema, message in _mcap_messages(path):
        if topic.startswith("zenav/"):
            assert channel.message_encoding == "msgpack"
            got.setdefault(topic, []).append((message, schema))
    assert set(got) == set(published)
    for topic, payloads in published.items():
        records = got[topic]
        assert [m.data for m, _ in records] == payloads, topic  # all, in order, bit-identical
        assert [m.sequence for m, _ in records] == list(range(len(payloads)))
        for m, _ in records:
            assert m.log_time >= m.publish_time > 0
    for (m, schema) in got[f"zenav/{RUN}/transitions/0"]:
        assert m.publish_time == decode_transitions(m.data).sent_time_ns
        assert schema.name == "zenav.TransitionBatch" and schema.encoding == "jsonschema"
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == sum(
        1 for _ in _mcap_messages(path))
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert len(summary.chunk_indexes) > 10  # small chunks + timed flushes
    by_topic = {c.topic: c.id for c in summary.channels.values()}
    for topic, payloads in published.items():
        assert summary.statistics.channel_message_counts[by_topic[topic]] == len(payloads)


def test_raw_messages_validate_against_their_embedded_schema(recording):
    path, _, _ = recording
    validators: dict[str, jsonschema.Draft202012Validator] = {}
    for topic, _, schema, message in _mcap_messages(path):
        if not topic.startswith("zenav/") or topic.endswith("/bogus"):
            continue
        if schema.name not in validators:
            validators[schema.name] = jsonschema.Draft202012Validator(json.loads(schema.data))
        validators[schema.name].validate(msgpack.unpackb(message.data))
    assert set(validators) == {"zenav.TransitionBatch", "zenav.EpisodeStats", "zenav.Metrics",
                       "zenav.DepthRequest"}
    # the schema is not vacuous: a batch with a wrong dtype or a missing field fails
    bad = msgpack.unpackb(next(m.data for t, _, _, m in _mcap_messages(path)
                               if t.endswith("/transitions/0")))
    schema = json.loads(next(s.data for t, _, s, _ in _mcap_messages(path)
                             if t.endswith("/transitions/0")))
    bad["reward"]["dtype"] = "<f8"
    del bad["seq"]
    errors = list(jsonschema.Draft202012Validator(schema).iter_errors(bad))
    assert len(errors) == 2


def test_foxglove_channels_follow_the_official_schemas(recording):
    path, cfg, published = recording
    official = {s["title"]: s
                for s in (json.loads(p.read_text()) for p in FOXGLOVE.glob("*.json"))}
    validators: dict[str, jsonschema.Draft202012Validator] = {}
    counts: dict[str, int] = {}
    first: dict[str, dict] = {}
    for topic, channel, schema, message in _mcap_messages(path):
        if channel.message_encoding != "json":
            continue
        assert schema.encoding == "jsonschema"
        if schema.name not in validators:
            embedded = json.loads(schema.data)
            if schema.name.startswith("foxglove."):
                assert embedded == official[schema.name]  # the official schema, unchanged
            jsonschema.Draft202012Validator.check_schema(embedded)
            validators[schema.name] = jsonschema.Draft202012Validator(
                official.get(schema.name, embedded))
        body = json.loads(message.data)
        validators[schema.name].validate(body)
        counts[topic] = counts.get(topic, 0) + 1
        first.setdefault(topic, body)
    rows = {a: len(published[f"zenav/{RUN}/transitions/{a}"]) * ROWS for a in range(ACTORS)}
    for a in range(ACTORS):
        for what in ("pose", "tf", "scan"):
            assert counts[f"/actor{a}/{what}"] == rows[a]  # viz_hz=0: every row
    assert counts["/episodes"] == EPISODES * ACTORS
    assert counts["/metrics/learner"] == METRICS and "/metrics/bogus" not in counts
    assert counts["/actor0/camera"] == FRAMES
    b0 = decode_transitions(published[f"zenav/{RUN}/transitions/0"][0])
    pose, tf, scan = (first[f"/actor0/{w}"] for w in ("pose", "tf", "scan"))
    x, y, yaw = b0.pose[0].astype(float)
    assert pose["frame_id"] == "world" and tf["parent_frame_id"] == "world"
    assert tf["child_frame_id"] == scan["frame_id"] == "actor0/base"
    assert pose["pose"]["position"]["x"] == pytest.approx(x, abs=1e-4)
    assert tf["translation"]["y"] == pytest.approx(y, abs=1e-4)
    q = tf["rotation"]
    assert 2 * np.arctan2(q["z"], q["w"]) == pytest.approx(yaw, abs=1e-4)
    assert scan["ranges"] == pytest.approx(b0.ranges_m[0].tolist(), abs=1e-3)
    assert (scan["start_angle"], scan["end_angle"]) == pytest.approx((-np.pi / 2, np.pi / 2))
    image = Image.open(io.BytesIO(base64.b64decode(first["/actor0/camera"]["data"])))
    frame = decode(published[f"zenav/{RUN}/camera/0"][0])
    assert np.array_equal(np.asarray(image), frame.rgb)  # png: lossless


def test_scan_geometry_follows_the_sensor_config():
    laser = load_config(None, ["laser.fov_deg=270"])
    g = ScanGeometry.from_config(laser)
    assert (g.start_angle, g.end_angle) == pytest.approx((-3 * np.pi / 4, 3 * np.pi / 4))
    full = load_config(None, ["laser.fov_deg=360", "env.n_beams=4"])
    assert ScanGeometry.from_config(full) == ScanGeometry(-np.pi, np.pi / 2)
    cam = load_config(None, ["env.obs=camera"])
    a = beam_angles(cam.env.n_beams, cam.camera.width, cam.camera.hfov_deg)
    g = ScanGeometry.from_config(cam)
    assert (g.start_angle, g.end_angle) == (a[0], a[-1]) and g.start_angle < 0 < g.end_angle


def test_jpeg_camera_frames_decode_to_the_frame():
    from recorder.foxglove import compressed_image

    y, x = np.mgrid[0:48, 0:64]
    rgb = np.stack([x * 4, y * 5, np.full_like(x, 128)], axis=-1).astype(np.uint8)
    msg = compressed_image(1_500_000_000_123_456_789, DepthRequest(3, 7, rgb))
    validator = jsonschema.Draft202012Validator(
        json.loads((FOXGLOVE / "CompressedImage.json").read_text()))
    validator.validate(msg)
    assert msg["format"] == "jpeg" and msg["frame_id"] == "actor3/camera"
    assert msg["timestamp"] == {"sec": 1_500_000_000, "nsec": 123_456_789}
    image = np.asarray(Image.open(io.BytesIO(base64.b64decode(msg["data"]))))
    assert image.shape == rgb.shape and np.abs(image.astype(int) - rgb).mean() < 3
    with pytest.raises(ValueError, match="format"):
        compressed_image(0, DepthRequest(3, 7, rgb), fmt="bmp")


def test_commands_exit_non_zero_only_when_strict_or_nothing_read(recording, tmp_path,
                                                                 capsys):
    import argparse

    from deploy.commands import inspect as inspect_cli, replay as replay_cli

    path, cfg, _ = recording
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(data[:30])

    def run(module, *argv: str) -> int:
        parser = argparse.ArgumentParser()
        module.add_arguments(parser)
        return module.run(parser.parse_args([*argv]))

    replay_args = ["--max", "--wait", "0", "--connect", cfg.zenoh.connect[0], "--run", "cli"]
    assert run(replay_cli, str(cut), *replay_args) == 0
    out = capsys.readouterr().out
    assert "stopped at byte" in out and "published" in out
    assert run(replay_cli, str(cut), *replay_args, "--strict") == 1
    assert run(inspect_cli, str(cut)) == 0 and run(inspect_cli, str(cut), "--strict") == 1
    assert run(inspect_cli, str(empty)) == 1  # nothing could be read
    assert run(inspect_cli, str(tmp_path / "missing.mcap")) == 1


def test_replay_delivers_the_same_transitions_to_a_fresh_learner(recording, endpoint):
    path, cfg, published = recording
    learner = open_session(cfg, "learner")
    received: dict[str, list[bytes]] = {}
    sub = learner.declare_subscriber(
        "zenav/replayed/**",
        lambda s: received.setdefault(str(s.key_expr), []).append(s.payload.to_bytes()))
    try:
        report = replay(path, cfg, rate=None, run_name="replayed", wait_subscriber_s=5.0)
        expected = {k.replace(f"/{RUN}/", "/replayed/", 1): v for k, v in published.items()}
        total = sum(map(len, expected.values()))
        assert report.total_published == total and report.read.complete
        assert wait_for(lambda: sum(map(len, received.values())) >= total, 10.0)
    finally:
        sub.undeclare()
        learner.close()
    assert received == expected  # every message, per key in order, bit-identical


def test_replay_paces_and_filters(recording):
    path, cfg, published = recording
    times = [m.log_time_ns
             for m in LogReader(path).messages(lambda t: t.endswith("/transitions/1"))]
    span_s = (times[-1] - times[0]) / 1e9
    report = replay(path, cfg, rate=4.0, topics=["transitions/1"])
    assert report.published == {f"zenav/{RUN}/transitions/1": len(times)}
    assert report.filtered == sum(map(len, published.values())) - len(times)
    assert report.elapsed_s >= 0.9 * span_s / 4.0
    with pytest.raises(ValueError, match="rate"):
        replay(path, cfg, rate=0.0)
    with pytest.raises(ValueError, match="run name"):
        replay(path, cfg, rate=None, run_name="bad/name")


def test_load_transitions_returns_every_batch(recording):
    path, _, published = recording
    batches = list(load_transitions(path))
    expected = [decode_transitions(p) for k, v in published.items() if "/transitions/" in k
                for p in v]
    assert len(batches) == len(expected) == ACTORS * BATCHES - 1
    key = lambda b: (b.actor_id, b.seq)  # noqa: E731
    for got, want in zip(sorted(batches, key=key), sorted(expected, key=key)):
        assert got.seq == want.seq and np.array_equal(got.obs, want.obs)
        assert np.array_equal(got.next_obs, want.next_obs)
        assert np.array_equal(got.terminated, want.terminated)


def test_inspect_accounts_for_actors_and_gaps(recording, capsys):
    path, _, published = recording
    ins = inspect_log(path)
    assert ins.read.complete and ins.read.has_summary and ins.summary_matches
    assert ins.invalid == 1
    a0, a1 = ins.actors[0], ins.actors[1]
    assert (a0.batches, a0.transitions, a0.missing_batches, a0.gaps) == (
        BATCHES, BATCHES * ROWS, 0, [])
    assert (a1.batches, a1.missing_batches, a1.gaps, a1.steps_missing) == (
        BATCHES - 1, 1, [(5, 5)], ROWS)
    assert a0.episodes == EPISODES and sum(a0.outcomes.values()) == EPISODES
    assert ins.metrics["learner"]["algo"] == "sac"
    assert int(ins.recorder["received"]) == sum(map(len, published.values()))
    assert float(ins.recorder["process_cpu_s"]) > 0
    text = format_text(ins)
    assert "complete" in text and "gaps (seq): 5" in text
    from deploy.commands import inspect as inspect_cli
    import argparse
    parser = argparse.ArgumentParser()
    inspect_cli.add_arguments(parser)
    assert inspect_cli.run(parser.parse_args([str(path), "--json", "--strict"])) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["actors"]["1"]["gaps"] == [[5, 5]] and out["file"]["complete"] is True


def test_plot_draws_the_learning_curves(recording, tmp_path):
    path, _, _ = recording
    curves = load_curves(path.parent)  # a run directory works too
    assert len(curves.ep_time) == EPISODES * ACTORS
    assert curves.step_total[-1] == (ACTORS * BATCHES - 1) * ROWS
    out = tmp_path / "curves.png"
    titles = plot(path, out)
    assert {"alpha", "losses", "replay buffer size", "gradient updates / s",
            "env steps / s (received)"} <= set(titles)
    assert any(t.startswith("episode return") for t in titles)
    assert Image.open(out).size[0] > 800


# ----------------------------------------------------------------------- damage --

def _chunk_spans(path: Path) -> list[tuple[int, int, list[bytes]]]:
    """(start, end, payloads of raw zenav messages) of every chunk, in file order, from
    the mcap library's summary and stream reader."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    spans = []
    for idx, chunk in zip(summary.chunk_indexes, chunks):
        payloads = [r.data for r in breakup_chunk(chunk) if isinstance(r, McapMessage)
                    and topics[r.channel_id].startswith("zenav/")]
        spans.append((idx.chunk_start_offset, idx.chunk_start_offset + idx.chunk_length,
                      payloads))
    return spans


def _recovered(path: Path) -> tuple[list[bytes], LogReader]:
    reader = LogReader(path)
    return [m.data for m in reader.messages(lambda t: t.startswith("zenav/"))], reader


def test_truncated_files_recover_every_complete_chunk(recording, tmp_path):
    path, _, _ = recording
    data = path.read_bytes()
    spans = _chunk_spans(path)
    original, _ = _recovered(path)
    mid_chunk = (spans[3][0] + spans[3][1]) // 2
    offsets = sorted({20, spans[0][1], spans[2][1] - 1, mid_chunk, spans[len(spans) // 2][1],
                      *np.linspace(0, len(data) - 1, 9).astype(int)[1:].tolist(),
                      len(data) - 1})
    counts = []
    for off in offsets:
        cut = tmp_path / f"cut{off}.mcap"
        cut.write_bytes(data[:off])
        got, reader = _recovered(cut)
        rep = reader.report
        assert got == original[:len(got)]  # a prefix, bit-identical: nothing invented
        expected = sum(len(p) for start, end, p in spans if end <= off)
        assert len(got) >= expected, off
        assert not rep.complete and rep.damaged and rep.stopped_at is not None
        assert rep.stopped_at <= off and f"stopped at byte {rep.stopped_at}" in rep.describe()
        counts.append(len(got))
        assert damage_exit_code(rep, strict=True) == 1
        assert damage_exit_code(rep, strict=False) == (1 if rep.messages == 0 else 0)
    assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == len(original)


def test_flipped_bytes_lose_only_the_damaged_chunk(recording, tmp_path):
    path, _, _ = recording
    data = path.read_bytes()
    spans = _chunk_spans(path)
    original, _ = _recovered(path)
    for k, where in ((0, "data"), (len(spans) // 2, "data"), (len(spans) // 2, "length"),
                     (len(spans) - 1, "opcode")):
        start, end, lost = spans[k]
        pos = {"data": (start + end) // 2, "length": start + 8, "opcode": start}[where]
        damaged = bytearray(data)
        damaged[pos] ^= 0xFF
        bad = tmp_path / f"flip{k}{where}.mcap"
        bad.write_bytes(bytes(damaged))
        got, reader = _recovered(bad)  # must not raise
        rep = reader.report
        assert rep.damaged and rep.describe()
        before = [p for s, e, ps in spans if e <= start for p in ps]
        assert got[:len(before)] == before  # everything before the damage
        assert set(got) <= set(original)  # nothing corrupt gets through (chunk CRCs)
        if where != "length":  # framing intact: only the damaged chunk is lost
            assert len(got) == len(original) - len(lost), (k, where)
            assert (rep.bad_chunks or rep.skipped_records)[0][0] == start


def test_garbage_and_empty_files(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    got, reader = _recovered(junk)
    assert got == [] and "bad magic" in reader.report.describe()
    assert damage_exit_code(reader.report, strict=False) == 1
    with pytest.raises(FileNotFoundError):
        LogReader(tmp_path / "missing.mcap")


# ------------------------------------------------------------- recorder process --

def _record_process(endpoint: str, out: Path, run: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.commands.record", "--out", str(out),
         "--connect", endpoint, "--set", f"run.name={run}",
         "--set", "recorder.flush_interval_s=0.1", "--progress-every", "0"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _publish(session, keys: Keys, rng, seqs: range) -> list[bytes]:
    pub = transitions_publisher(session, keys, 0)
    assert wait_for(lambda: pub.matching_status.matching, 20.0)
    payloads = [_batch(rng, 0, s).encode() for s in seqs]
    for p in payloads:
        pub.put(p)
    pub.undeclare()
    return payloads


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_recorder_process_survives_kill(endpoint, tmp_path, sig):
    run = f"proc{int(sig)}"
    out = tmp_path / "run.mcap"
    proc = _record_process(endpoint, out, run)
    session = open_session(_cfg(endpoint), "actor")
    rng = np.random.default_rng(int(sig))
    try:
        first = _publish(session, Keys(run), rng, range(0, 30))

        def on_disk() -> bool:  # the running recorder's file is readable as it grows
            return out.exists() and len(_recovered(out)[0]) == len(first)
        assert wait_for(on_disk, 10.0, poll_s=0.05)
        later = _publish(session, Keys(run), rng, range(30, 60))
        time.sleep(0.02)
        proc.send_signal(sig)
        stdout, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        session.close()
    got, reader = _recovered(out)
    assert got[:len(first)] == first and set(got) <= set(first + later)
    ins = inspect_log(out)
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL and not reader.report.complete
        assert reader.report.stopped_at is not None and ins.actors[0].batches == len(got)
    else:
        assert proc.returncode == 0 and reader.report.complete and got == first + later
        assert "zenav record" in stdout and f"zenav/{run}/transitions/0: 60" in stdout


def test_run_recorder_child_ignores_ctrl_c_and_closes_on_sigterm(endpoint, tmp_path):
    """``zenav up``'s recorder child: spawned, announces itself by liveliness, keeps
    recording through SIGINT (the launcher stops the actors first) and closes the file
    on SIGTERM."""
    import multiprocessing as mp

    from recorder import run_recorder


    run = "upchild"
    cfg = _cfg(endpoint, f"run.name={run}", "recorder.flush_interval_s=0.1")
    out = tmp_path / "run.mcap"
    child = mp.get_context("spawn").Process(target=run_recorder,
                                            args=(cfg.to_toml(), str(out)))
    child.start()
    session = open_session(cfg, "launcher")
    joined: list[str] = []
    watcher = session.liveliness().declare_subscriber(
        Keys(run).alive_all("recorder"), lambda s: joined.append(str(s.key_expr)),
        history=True)
    rng = np.random.default_rng(3)
    try:
        assert wait_for(lambda: joined == [f"zenav/{run}/alive/recorder/{child.pid}"], 30.0)
        first = _publish(session, Keys(run), rng, range(0, 20))
        os.kill(child.pid, signal.SIGINT)
        time.sleep(0.2)
        later = _publish(session, Keys(run), rng, range(20, 40))
        assert wait_for(lambda: len(_recovered(out)[0]) == 40, 10.0, poll_s=0.05)
        os.kill(child.pid, signal.SIGTERM)
        child.join(20)
    finally:
        if child.is_alive():
            child.kill()
        watcher.undeclare()
        session.close()
    assert child.exitcode == 0
    got, reader = _recovered(out)
    assert reader.report.complete and got == first + later
