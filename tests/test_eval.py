"""``zenav eval`` on a shipped policy: the report has the paper's fields, values are
sane, and the plot is written."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from actors.evaluate import resolve_policy, shipped_policies
from protocol.policy import PolicyError
from deploy.runtime.session import wait_for


def test_unknown_policy_names_the_shipped_ones():
    with pytest.raises(PolicyError, match="no shipped policy"):
        resolve_policy("no-such-policy")


def eval_shipped(tmp_path, world: str, runs: int = 2) -> tuple[dict, bytes]:
    """``zenav eval --policy laser-env2`` in a child process: (JSON report, plot bytes)."""
    out, plot = tmp_path / "eval.json", tmp_path / "eval.png"
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "eval", "--policy", "laser-env2", "--world",
         world, "--runs", str(runs), "--json", str(out), "--plot", str(plot)],
        capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text()), plot.read_bytes()


@pytest.mark.skipif("laser-env2" not in shipped_policies(), reason="no shipped laser-env2")
def test_eval_on_a_shipped_policy(tmp_path):
    report, png = eval_shipped(tmp_path, "eval1")
    for key in ("runs", "finished_destinations_mean", "all_finished_runs",
                "final_return_mean", "travel_time_s_mean", "travel_distance_m_mean",
                "min_clearance_m_mean"):
        assert key in report
    assert len(report["runs"]) == report["n_runs"] == 2
    assert report["lineage"].startswith("SAC on env2")  # the policy file's
    for run in report["runs"]:
        assert 0 <= run["finished_destinations"] <= run["destinations"] == 6
        assert 0.0 < run["travel_time_s"] <= 400.0  # eval1's time limit
        assert 0.0 <= run["travel_distance_m"] <= 0.22 * run["travel_time_s"] + 0.1
        assert run["outcome"] == "done" or run["outcome"].split(" at destination ")[0] in (
            "collision", "time-out")
    # Return = 150 per destination + 500 x straight-line progress (+ -200 on a collision).
    assert report["final_return_mean"] <= 6 * 150 + 500 * 14
    assert report["shortest_route_m"] == pytest.approx(16.3, abs=0.1)  # the grid planner's
    for run in report["runs"]:
        if run["outcome"] == "done":
            assert run["travel_distance_m"] > report["shortest_route_m"] - 0.2 * 6
            # the body never touched; eval1's routes pass desks and doors closely
            # (the laser policy keeps 0.05-0.06 m)
            assert 0.0 < run["min_clearance_m"] < 0.3
        elif run["outcome"].startswith("collision"):
            assert run["min_clearance_m"] < 0.02  # touching
    assert len(png) > 10_000


def test_policy_from_a_checkpoint_acts_like_the_agent(tmp_path):
    """A checkpoint (or a run folder holding one) evaluates like an exported policy."""
    import numpy as np

    from deploy.commands.eval import load_policy
    from learner import make_agent
    from learner.checkpoint import checkpoint_path, save_checkpoint
    from deploy.runtime.config import RunConfig
    from protocol.spaces import ACT_DIM, obs_dim

    cfg = RunConfig()
    cfg.env.obs, cfg.camera.memory_s = "camera", 4.0
    agent = make_agent(cfg, obs_dim(cfg.env.n_beams), ACT_DIM, device="cpu")
    path = save_checkpoint(checkpoint_path(tmp_path, 0), agent, None, {"env_steps": 0}, cfg)
    policy, found = load_policy(str(tmp_path))  # the run folder: newest checkpoint
    expected = agent.export_for(cfg, version=0)
    assert found == path and policy.meta() == expected.meta()  # the stored config's spec
    assert policy.observation.source == "camera" and policy.observation.camera.memory_s == 4.0
    x = np.random.default_rng(0).uniform(-1, 1, (5, obs_dim(cfg.env.n_beams))).astype(np.float32)
    for row in x:
        np.testing.assert_allclose(policy.act(row, deterministic=True),
                                   expected.act(row, deterministic=True), atol=1e-6)
    expected.save(tmp_path / "policy.npz")  # a finished run folder: its exported policy
    policy, found = load_policy(str(tmp_path))
    assert found == tmp_path / "policy.npz" and policy.meta() == expected.meta()
    # a resumed run still training: the policy.npz of its last leg is older than its
    # newest checkpoint, which is what the run folder evaluates
    newer = save_checkpoint(checkpoint_path(tmp_path, 100), agent, None, {"env_steps": 0}, cfg)
    past = (tmp_path / "policy.npz").stat().st_mtime - 60
    os.utime(tmp_path / "policy.npz", (past, past))
    _, found = load_policy(str(tmp_path))
    assert found == newer
    with pytest.raises(SystemExit, match="no shipped policy"):
        load_policy(str(tmp_path / "missing.npz"))
    (tmp_path / "torn.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="not a readable checkpoint"):
        load_policy(str(tmp_path / "torn.pt"))


@pytest.mark.skipif("laser-env2" not in shipped_policies(), reason="no shipped laser-env2")
@pytest.mark.parametrize("world", ["rooms", "offices"])
def test_eval_on_validation_routes(tmp_path, world):
    """``--world rooms|offices``: new random layouts per run, reported like the offices."""
    report, png = eval_shipped(tmp_path, world)
    assert report["world"] == world and report["n_runs"] == 2
    assert [r["seed"] for r in report["runs"]] == [0, 1]
    assert all(0.0 < r["travel_time_s"] <= 360.0 for r in report["runs"])
    assert png[:4] == b"\x89PNG"


def write_v1(policy, path: Path) -> None:
    """``policy`` as a zenav-policy/1 file: the same weights, no spec."""
    import numpy as np

    arrays, meta = policy.to_arrays()
    old = {k: v for k, v in meta.items() if k not in ("observation", "action", "lineage")}
    with open(path, "wb") as f:
        np.savez(f, **arrays, __meta__=np.frombuffer(
            json.dumps({**old, "format": "zenav-policy/1"}).encode(), np.uint8))


def test_evaluation_uses_the_policy_files_spec():
    """A policy file carries its sensor and action mapping; zenav eval sets the run
    configuration from it, except the keys the user sets."""
    from deploy.commands.eval import load_policy
    from deploy.runtime.config import RunConfig, keys_set
    from deploy.runtime.policy_spec import apply_policy_spec

    policy, _ = load_policy("laser-env2-sector")
    cfg = RunConfig()
    assert apply_policy_spec(cfg, policy) == {"laser.rays_per_beam": 5}
    assert cfg.laser.rays_per_beam == 5 and cfg.env.obs == "laser"
    mine = RunConfig()
    mine.laser.rays_per_beam, mine.robot.v_max = 3, 0.3
    keep = keys_set(["laser.rays_per_beam=3", "robot.v_max=0.3"])
    assert apply_policy_spec(mine, policy, keep) == {}
    assert (mine.laser.rays_per_beam, mine.robot.v_max) == (3, 0.3)
    assert apply_policy_spec(mine, policy) == {"laser.rays_per_beam": 5, "robot.v_max": 0.22}
    # zenav distill's policy keeps its own camera memory (8 s); camera keys come with it
    dagger, _ = load_policy("camera-env2-dagger")
    cfg = RunConfig()
    assert apply_policy_spec(cfg, dagger) == {"env.obs": "camera", "laser.rays_per_beam": 5,
                                              "camera.columns_per_beam": 15,
                                              "camera.memory_s": 8.0}
    assert dagger.lineage.startswith("DAgger from laser-env2-sector into camera-env2-sector")


def test_a_zenav_policy_1_file_takes_its_spec_from_its_run_or_is_upgraded(tmp_path):
    """An old file (no spec) is driven with the config.toml of the run folder it lies in,
    also one with the key names from before [env] was split; elsewhere zenav eval says
    how to upgrade it, and zenav upgrade-policy writes a zenav-policy/2 copy."""
    import numpy as np

    from deploy.commands.eval import load_policy
    from protocol.policy import ExportedPolicy

    shipped = ExportedPolicy.load(resolve_policy("laser-env2-sector"))
    run = tmp_path / "run"
    run.mkdir()
    write_v1(shipped, run / "policy.npz")
    (run / "config.toml").write_text("[env]\nobs = \"laser\"\nlaser_rays_per_beam = 5\n"
                                     "c_near = 0.0\n[robot]\nv_max = 0.2\n")
    policy, _ = load_policy(str(run))
    assert policy.observation == shipped.observation and policy.action.v_max == 0.2
    assert "zenav-policy/1" in policy.lineage

    lone = tmp_path / "lone.npz"
    write_v1(shipped, lone)
    with pytest.raises(SystemExit, match=r"zenav-policy/1 file.*zenav upgrade-policy"):
        load_policy(str(lone))
    upgraded = tmp_path / "upgraded.npz"
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "upgrade-policy", str(lone), "--config",
         str(run / "config.toml"), "--set", "robot.v_max=0.22", "--lineage", "SAC on env2",
         "--out", str(upgraded)], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    policy, _ = load_policy(str(upgraded))
    assert policy.meta() == {**shipped.meta(), "lineage": "SAC on env2"}
    for name, w in shipped.weights.items():
        assert policy.weights[name].tobytes() == w.tobytes()
    assert np.load(upgraded)["mu.weight"].dtype == np.float32
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "upgrade-policy", str(upgraded), "--out",
         str(tmp_path / "again.npz")], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode != 0 and "already carries its spec" in proc.stderr
    proc = subprocess.run(  # the spec must fit the weights: 12 beams are 16 observations
        [sys.executable, "-m", "deploy.cli", "upgrade-policy", str(lone), "--set",
         "env.n_beams=12", "--out", str(tmp_path / "wide.npz")], capture_output=True,
        text=True, timeout=60, check=False)
    assert proc.returncode != 0 and "12 beams make 16 observations" in proc.stderr


def test_select_checkpoint_picks_the_best_on_validation(tmp_path):
    """``bench/select_checkpoint.py`` drives every checkpoint of a run folder on the same
    validation routes (two at once with ``--jobs 2``) and exports the best one."""
    import torch

    from learner import make_agent
    from learner.checkpoint import checkpoint_path, save_checkpoint
    from deploy.runtime.config import RunConfig
    from protocol.policy import ExportedPolicy
    from protocol.spaces import ACT_DIM, obs_dim

    cfg = RunConfig()
    for updates in (0, 100):  # two different untrained policies
        torch.manual_seed(updates)
        agent = make_agent(cfg, obs_dim(cfg.env.n_beams), ACT_DIM, device="cpu")
        agent.updates = updates
        save_checkpoint(checkpoint_path(tmp_path, updates), agent, None, {}, cfg)
    out, exported = tmp_path / "sel.json", tmp_path / "best.npz"
    script = [sys.executable, "bench/select_checkpoint.py"]
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [*script, str(tmp_path), "--runs", "1", "--jobs", "2", "--json", str(out),
         "--export", str(exported)], cwd=root, capture_output=True, text=True, timeout=300,
        check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    rows = result["checkpoints"]
    assert [r["updates"] for r in rows] == [0, 100] and result["runs_per_checkpoint"] == 1
    best = max(rows, key=lambda r: r["score"])
    assert result["best"] == best["checkpoint"]
    assert ExportedPolicy.load(exported).version == best["updates"]
    for r in rows:
        assert 0 <= r["finished_destinations_mean"] <= 6 and r["travel_time_s_mean"] >= 0
        # 0 = touching (untrained policies collide); the body never sinks into an obstacle
        assert -0.02 < r["min_clearance_m_mean"] < 3.0
    # two stages on office routes: the best of the first is driven on 2 more routes and
    # ranked on all 3
    proc = subprocess.run(
        [*script, str(tmp_path), "--world", "offices", "--runs", "1", "--top", "1",
         "--more-runs", "2", "--json", str(out)], cwd=root, capture_output=True, text=True,
        timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    first = max(result["checkpoints"], key=lambda r: r["score"])
    [second] = result["second_stage"]
    assert second["checkpoint"] == first["checkpoint"] == result["best"]
    assert second["routes"] == 3 and first["routes"] == 1
    assert 0 <= second["all_finished_runs"] <= 3
    assert -0.02 < second["min_clearance_m_mean"] < 3.0  # merged over its 3 routes
    proc = subprocess.run([*script, str(tmp_path), "--top", "1"], cwd=root,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode != 0 and "go together" in proc.stderr
    (tmp_path / "checkpoints" / "ckpt-0000000200.pt").write_bytes(b"torn")
    proc = subprocess.run([*script, str(tmp_path), "--runs", "1"], cwd=root,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode != 0 and "not a readable checkpoint" in proc.stderr
    proc = subprocess.run([*script, str(tmp_path), "--jobs", "0"], cwd=root,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode != 0 and "--jobs must be at least 1" in proc.stderr


@pytest.mark.skipif("camera-env2-sector" not in shipped_policies(),
                    reason="no shipped camera-env2-sector")
def test_sigterm_stops_eval_and_its_depth_service(tmp_path):
    """A camera ``zenav eval`` runs the depth service as a child process; SIGTERM (a
    job scheduler, ``timeout``, a killed parent) must stop it too, not orphan it."""
    log = tmp_path / "eval.log"
    with open(log, "w") as out:  # its own process group: children would be left in it
        proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "deploy.cli", "eval", "--policy",
             "camera-env2-sector", "--world", "eval1", "--runs", "5"],
            stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    def group_empty() -> bool:  # once the depth service and its helpers are gone
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return True
        return False

    try:
        wait_for(lambda: "depth service up" in log.read_text() or proc.poll() is not None,
                 120, poll_s=0.2)
        assert proc.poll() is None and "depth service up" in log.read_text(), log.read_text()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM, log.read_text()
        assert wait_for(group_empty, 10, poll_s=0.2), "zenav eval left child processes running"
        assert "depth service stopping" in log.read_text()
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
