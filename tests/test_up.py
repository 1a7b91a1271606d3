"""``zenav up`` end to end: real router, learner and actor processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.runtime.config import load_config
from protocol.keys import Keys
from protocol.messages import decode_metrics
from deploy.runtime.session import free_tcp_endpoint, open_session

# Small, fast settings: updates start early and weights go out often, so two actors see
# several versions within a couple of thousand steps on a 2-core machine.
FAST = ["learner.warmup_steps=256", "learner.broadcast_every=25", "learner.utd_ratio=0.25",
        "learner.max_behind=50", "actors.max_in_flight=256",
        "actors.batch_size=32", "sac.hidden=[64, 64]", "env.max_episode_steps=200",
        "learner.backend=autograd"]  # no first-update compile (tens of seconds when cold)


def zenav_up(tmp_path: Path, *extra: str, steps: int = 2000, timeout: float = 240):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--obs", "laser", "--actors", "2",
           "--world", "env1", "--steps", str(steps), "--run-dir", str(run_dir),
           "--json", str(tmp_path / "summary.json"), "--no-record", "--quiet"]
    for s in FAST:
        cmd += ["--set", s]
    return subprocess.Popen(cmd + list(extra), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True), run_dir


def finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"zenav up did not finish in {timeout} s:\n{out[-4000:]}")
    assert proc.returncode == 0, out[-4000:]
    return out


def test_up_trains_and_loses_nothing(tmp_path):
    proc, run_dir = zenav_up(tmp_path)
    out = finish(proc)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] >= 2000, out[-2000:]
    assert summary["failure"] is None
    assert summary["transitions_sent"] == summary["env_steps"]
    assert summary["transitions_received"] == summary["transitions_sent"]
    assert summary["transitions_lost"] == 0 and summary["sequence_gaps"] == 0
    assert summary["transitions_rejected"] == 0
    assert summary["updates"] > 0
    # The rate limiter's credit: the learner never owed more than learner.max_behind.
    assert summary["max_behind"] == 50
    assert 0 < summary["owed_updates_max"] <= 50, summary
    assert summary["owed_updates_mean"] <= summary["owed_updates_max"]
    assert summary["weight_versions"] >= 2
    for actor in summary["per_actor"].values():
        assert actor["weights_received"] >= 2
        assert actor["policy_version"] > 0
    assert summary["actors"] == 2 and summary["episodes"] >= 1
    for key in ("goals_reached", "collisions", "wall_s", "env_steps_per_s", "updates_per_s"):
        assert key in summary
    assert list((run_dir / "checkpoints").glob("ckpt-*.pt")), "no checkpoint written"
    assert (run_dir / "policy.npz").exists()


def test_actor_sigkill_mid_run_the_rest_goes_on(tmp_path):
    endpoint = free_tcp_endpoint()
    proc, run_dir = zenav_up(tmp_path, "--set", f'zenoh.listen=["{endpoint}"]', steps=3000)
    cfg = load_config(None, ["zenoh.mode=client", f'zenoh.connect=["{endpoint}"]'])
    pids: dict[int, int] = {}
    steps: dict[int, int] = {}

    def on_metrics(sample):
        m = decode_metrics(sample.payload.to_bytes())
        if m.component.startswith("actor-"):
            pids[int(m.component[6:])] = int(m.values["pid"])
            steps[int(m.component[6:])] = int(m.values["env_steps"])

    session = None
    deadline = time.monotonic() + 120
    while session is None and time.monotonic() < deadline:
        try:
            session = open_session(cfg, "test")
        except ConnectionError:
            time.sleep(0.2)
    assert session is not None, "could not reach zenav up's router"
    try:
        sub = session.declare_subscriber(Keys("zenav").metrics_all, on_metrics)
        while time.monotonic() < deadline and not (len(pids) == 2 and min(steps.values()) > 200):
            time.sleep(0.1)
        assert len(pids) == 2, f"actor metrics never arrived: {pids}"
        os.kill(pids[0], signal.SIGKILL)
        sub.undeclare()
    finally:
        session.close()
    out = finish(proc)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["failure"] is None, out[-3000:]
    assert summary["actor_restarts"] == 1, out[-3000:]
    assert "actor-0 exited with code -9 (SIGKILL)" in out
    # The other actor and the learner went on: the run reached its step count.
    assert summary["per_actor"]["1"]["env_steps"] >= 1500
    assert summary["env_steps"] >= 3000 and summary["updates"] > 0
    assert summary["transitions_rejected"] == 0


def test_a_resumed_run_keeps_the_earlier_legs_files(tmp_path):
    """``zenav up`` twice in one run folder: the second leg's summary, config, learner
    report and recording do not overwrite the first's (renamed summary-1.json, ...)."""
    from deploy.up import keep_previous_leg

    mcap = tmp_path / "run.mcap"
    assert keep_previous_leg(tmp_path, mcap) == []  # a fresh folder
    for leg in (1, 2):
        for name in ("summary.json", "config.toml", "learner.json", "run.mcap"):
            (tmp_path / name).write_text(f"leg {leg}")
        kept = keep_previous_leg(tmp_path, mcap)
        assert sorted(p.name for p in kept) == sorted(
            f"{stem}-{leg}{suffix}" for stem, suffix in (("summary", ".json"),
            ("config", ".toml"), ("learner", ".json"), ("run", ".mcap")))
        assert all(p.read_text() == f"leg {leg}" for p in kept)
        assert not (tmp_path / "summary.json").exists() and not mcap.exists()


def test_a_resumed_run_counts_its_own_transitions(tmp_path):
    """A second ``zenav up`` in the same run folder resumes the learner from its
    checkpoint; its summary counts that run's transitions (not the learner's totals
    since the first run), and the first run's summary is kept."""
    for _ in range(2):
        proc, run_dir = zenav_up(tmp_path, steps=600)
        finish(proc)
    first = json.loads((run_dir / "summary-1.json").read_text())
    second = json.loads((run_dir / "summary.json").read_text())
    assert second["resumed_updates"] == first["updates"] > 0
    assert second["updates"] > first["updates"]
    for s in (first, second):
        assert s["transitions_received"] == s["transitions_sent"] == s["env_steps"] >= 600
        assert s["transitions_lost"] == 0
