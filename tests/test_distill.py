"""DAgger distillation (``deploy.distill``, ``zenav distill``): the teacher's labels are
the laser policy's actions on the laser at the student's pose (the teacher's own laser,
checked), a refit moves the student onto them, and a short run writes policies that
carry the run's spec and their lineage, which ``zenav eval`` drives."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actors.env import NavEnv
from actors.evaluate import resolve_policy, shipped_policies
from deploy.distill import DistillSettings, distill, fit, teacher_observation
from deploy.runtime.config import RunConfig
from deploy.runtime.policy_spec import spec_from_config
from protocol.policy import ExportedPolicy

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    not {"laser-env2-sector", "camera-env2-sector"} <= set(shipped_policies()),
    reason="needs the shipped laser-env2-sector and camera-env2-sector")


def shipped(name: str) -> ExportedPolicy:
    return ExportedPolicy.load(resolve_policy(name))


def camera_config(random_layouts: float = 0.0) -> RunConfig:
    cfg = RunConfig()
    cfg.env.obs, cfg.camera.depth_backend, cfg.laser.rays_per_beam = "camera", "raycast", 5
    cfg.randomisation.random_layouts = random_layouts
    return cfg


def test_the_teacher_sees_the_laser_at_the_students_pose():
    cfg = camera_config()
    camera, laser = NavEnv("env2", "camera", cfg), NavEnv("env2", "laser", cfg)
    try:
        obs_c, _ = camera.reset(seed=3)
        obs_l, _ = laser.reset(seed=3)
        for env in (camera, laser):
            env.teleport(1.0, -0.5, 0.7)
        obs_c, *_ = camera.step([0.0, 0.3])
        obs_l, *_ = laser.step([0.0, 0.3])
        label = teacher_observation(camera, obs_c, np.random.default_rng(0))
        n = cfg.env.n_beams
        # camera ranges are the 80-degree camera's: the laser's 180 degrees differ
        assert not np.allclose(obs_c[:n], obs_l[:n])
        np.testing.assert_allclose(label, obs_l, atol=1e-6)  # goal and last action too
        np.testing.assert_array_equal(label[n:], obs_c[n:])
    finally:
        camera.close()
        laser.close()


def test_a_refit_moves_the_student_onto_the_teachers_actions():
    teacher, student = shipped("laser-env2-sector"), shipped("camera-env2-sector")
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.0, 1.0, (2000, teacher.obs_dim)).astype(np.float32)
    obs[:, :10] = np.abs(obs[:, :10])
    target = teacher.act(obs)
    before = float(np.mean((student.act(obs) - target) ** 2))
    fitted, loss = fit(student, obs, target, DistillSettings(epochs=20), rng)
    after = float(np.mean((fitted.act(obs) - target) ** 2))
    assert after == pytest.approx(loss, rel=0.5)
    assert after < 0.2 * before
    # the exported student keeps the spec (and the SAC std head it started with)
    assert fitted.meta() | {"version": 0} == student.meta() | {"version": 0}
    assert fitted.version == student.version + 1
    np.testing.assert_array_equal(fitted.weights["log_std.weight"],
                                  student.weights["log_std.weight"])


def test_dagger_rounds_aggregate_the_students_states():
    teacher, student = shipped("laser-env2-sector"), shipped("camera-env2-sector")
    settings = DistillSettings(iterations=2, steps=150, jobs=1, epochs=4)
    seen = []
    final = distill(teacher, student, camera_config(random_layouts=0.75), settings,
                    on_round=lambda stats, policy: seen.append((stats, policy)))
    rounds = [stats for stats, _ in seen]
    assert [r["samples"] for r in rounds] == [150, 300]
    assert [r["beta"] for r in rounds] == [0.5, 0.25]
    assert settings.history == rounds
    assert rounds[0]["mse_after"] < rounds[0]["mse_before"]
    for r in rounds:  # counts of the env's events, JSON-ready
        assert set(r["events"]) <= {"arrived", "collision", "timeout"}
        assert type(r["events"]) is dict and all(v > 0 for v in r["events"].values())
    assert final is seen[-1][1]
    assert not np.array_equal(final.weights["mu.weight"], student.weights["mu.weight"])
    # the rounds see what the run configures (here the camera's own beams, no memory)
    observation, action = spec_from_config(camera_config())
    assert (final.observation, final.action) == (observation, action)
    assert final.observation != student.observation  # camera-env2-sector: 15 columns, 4 s
    assert final.lineage == f"DAgger from {teacher.lineage}"


def test_teacher_and_student_must_share_the_observation():
    teacher, student = shipped("laser-env2-sector"), shipped("camera-env2-sector")
    arrays, meta = teacher.to_arrays()
    arrays["hidden.0.weight"] = np.zeros((256, 20), np.float32)
    wide = ExportedPolicy.from_arrays(arrays, {**meta, "obs_dim": 20, "observation": {
        **meta["observation"], "n_beams": 16}})
    settings = DistillSettings(iterations=1, steps=10)
    with pytest.raises(ValueError, match="differ in shape"):
        distill(wide, student, camera_config(), settings)
    # the labels are the teacher's actions on the world's laser: it must be the teacher's
    one_ray = camera_config()
    one_ray.laser.rays_per_beam = 1
    with pytest.raises(ValueError, match="laser.rays_per_beam: teacher 5, run 1"):
        distill(teacher, student, one_ray, settings)
    faster = camera_config()
    faster.robot.v_max = 0.3
    with pytest.raises(ValueError, match="robot.v_max: teacher 0.22, run 0.3"):
        distill(teacher, student, faster, settings)
    with pytest.raises(ValueError, match="must be a laser policy"):
        distill(student, student, camera_config(), settings)


def zenav_distill(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", "distill", "--teacher", "laser-env2-sector",
         "--student", "camera-env2-sector", "--out", str(tmp_path / "out"), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)


def test_zenav_distill_checks_the_teacher_before_it_starts(tmp_path):
    proc = zenav_distill(tmp_path, "--set", "laser.rays_per_beam=3")
    assert proc.returncode != 0 and not (tmp_path / "out").exists()
    assert "zenav distill: the teacher's laser" in proc.stderr
    assert "laser.rays_per_beam: teacher 5, run 3" in proc.stderr


def test_zenav_distill_writes_a_policy_that_zenav_eval_drives(tmp_path):
    proc = zenav_distill(tmp_path, "--depth", "raycast", "--iterations", "1", "--steps", "100",
                         "--jobs", "1")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = tmp_path / "out"
    record = json.loads((out / "distill.json").read_text())
    assert record["teacher"] == "laser-env2-sector" and len(record["rounds"]) == 1
    assert (out / "round-0.npz").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 100 and summary["obs"] == "camera" and summary["wall_s"] > 0
    assert (out / "distill.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the round's file carries the student's camera sensor (4 s memory) to zenav eval
    policy = ExportedPolicy.load(out / "policy.npz")
    assert policy.lineage == "DAgger from laser-env2-sector into camera-env2-sector"
    assert policy.observation == shipped("camera-env2-sector").observation
    report = tmp_path / "eval.json"
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "eval", "--policy", str(out / "policy.npz"),
         "--world", "eval1", "--runs", "1", "--depth", "raycast", "--json", str(report)],
        capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "camera.memory_s = 4.0" in proc.stdout
    assert json.loads(report.read_text())["obs"] == "camera"
    # the rounds are candidates for bench/select_checkpoint.py, which exports the best
    best = tmp_path / "best.npz"
    proc = subprocess.run(
        [sys.executable, "bench/select_checkpoint.py", str(out / "round-0.npz"), "--runs", "1",
         "--eval-arg=--depth", "--eval-arg=raycast", "--export", str(best)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    np.testing.assert_array_equal(ExportedPolicy.load(best).weights["mu.weight"],
                                  ExportedPolicy.load(out / "round-0.npz").weights["mu.weight"])


@pytest.mark.parametrize("args, message", [
    (("--iterations", "0"), "--iterations must be >= 1"),
    (("--beta", "1.5"), "--beta must be in [0, 1]"),
])
def test_zenav_distill_rejects_bad_settings(tmp_path, args, message):
    proc = zenav_distill(tmp_path, *args)
    assert proc.returncode != 0
    assert message in proc.stderr
