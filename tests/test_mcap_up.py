"""Recording a real ``zenav up`` run (router, learner, two PyBullet laser actors and
the recorder as processes) and reading it back with the ``mcap`` library."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from recorder import inspect_log, load_transitions
from recorder.plot import plot
from protocol.messages import decode

ROOT = Path(__file__).resolve().parents[1]
FOXGLOVE = ROOT / "tests" / "data" / "foxglove"
STEPS = 2000
FAST = ["learner.warmup_steps=256", "learner.broadcast_every=25", "learner.utd_ratio=0.25",
        "actors.batch_size=32", "sac.hidden=[64, 64]", "env.max_episode_steps=200",
        "recorder.viz_hz=0", "learner.backend=autograd"]  # no first-update compile


@pytest.fixture(scope="module")
def up_run(tmp_path_factory):
    """(run dir, summary) of a short recorded ``zenav up`` run."""
    tmp = tmp_path_factory.mktemp("up")
    run_dir = tmp / "run"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--obs", "laser", "--actors", "2",
           "--world", "env1", "--steps", str(STEPS), "--run-dir", str(run_dir),
           "--json", str(tmp / "summary.json"), "--quiet"]
    for s in FAST:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir, json.loads((tmp / "summary.json").read_text())


def test_every_transition_of_the_run_is_in_the_file(up_run):
    run_dir, summary = up_run
    path = run_dir / "run.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        rows: dict[int, int] = {}
        seqs: dict[int, list[int]] = {}
        count = 0
        for _, channel, message in reader.iter_messages(log_time_order=False):
            count += 1
            if "/transitions/" in channel.topic:
                batch = decode(message.data)
                rows[batch.actor_id] = rows.get(batch.actor_id, 0) + len(batch)
                seqs.setdefault(batch.actor_id, []).append(batch.seq)
    assert stats.message_count == count  # the summary counts what the file holds
    for actor, info in summary["per_actor"].items():
        assert rows[int(actor)] == info["transitions_sent"]  # everything an actor sent
        assert sorted(seqs[int(actor)]) == list(range(len(seqs[int(actor)])))
    assert summary["transitions_received"] <= sum(rows.values())  # what the learner got
    ins = inspect_log(path)
    assert ins.read.complete and ins.summary_matches
    assert sum(a.episodes for a in ins.actors.values()) == summary["episodes"]
    assert all(a.missing_batches == 0 and a.steps_missing == 0 for a in ins.actors.values())
    assert sum(len(b) for b in load_transitions(path)) == sum(rows.values())


def test_foxglove_channels_of_the_run_validate(up_run):
    run_dir, summary = up_run
    validators = {s["title"]: jsonschema.Draft202012Validator(s) for s in (
        json.loads(p.read_text()) for p in FOXGLOVE.glob("*.json"))}
    poses: dict[str, int] = {}
    with open(run_dir / "run.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if schema is not None and schema.name in validators:
                body = json.loads(message.data)
                validators[schema.name].validate(body)
                if schema.name == "foxglove.PoseInFrame":
                    p = body["pose"]["position"]
                    assert abs(p["x"]) < 5 and abs(p["y"]) < 5  # inside the 8 m x 8 m world
                    poses[channel.topic] = poses.get(channel.topic, 0) + 1
    for actor, info in summary["per_actor"].items():
        assert poses[f"/actor{actor}/pose"] == info["transitions_sent"]  # viz_hz=0


def test_plot_of_the_run(up_run, tmp_path):
    run_dir, _ = up_run
    titles = plot(run_dir, tmp_path / "curves.png")
    assert any(t.startswith("episode return") for t in titles)
    assert "env steps / s (received)" in titles


def test_learner_warm_start_fills_its_buffer_from_the_log(up_run, tmp_path):
    """``learner.warm_start``: a fresh learner's replay buffer holds every transition
    of the recorded run before it trains, in the order they were recorded."""
    from learner.process import Learner, warm_start
    from deploy.runtime.config import load_config
    from deploy.runtime.session import free_tcp_endpoint, open_session, start_router

    run_dir, summary = up_run
    endpoint = free_tcp_endpoint()
    router = start_router([endpoint])
    cfg = load_config(None, ["zenoh.mode=client", f'zenoh.connect=["{endpoint}"]',
                             "sac.hidden=[64, 64]"])
    session = open_session(cfg, "learner")
    try:
        learner = Learner(cfg, session, tmp_path / "fresh")
        added = warm_start(learner, load_transitions(run_dir / "run.mcap"))
        assert added == len(learner.buffer) == summary["transitions_received"] == STEPS
        first = next(iter(load_transitions(run_dir / "run.mcap")))
        stored = learner.buffer.sample(1)  # a sample must come from the recorded rows
        assert stored["obs"].shape == (1, first.obs_dim)
        assert learner.ingest.rejected == 0
        learner.close()
    finally:
        session.close()
        router.close()
