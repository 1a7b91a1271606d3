"""Hostile command lines and configuration (issue 26): each case is the real ``zenav``
command in a subprocess; it must exit non-zero with one line on stderr naming the
problem, no traceback, and never loop restarting a role that cannot start."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.errors import EX_CONFIG
from deploy.runtime.config import ConfigError, load_config
from deploy.supervisor import Supervisor

BINARY = bytes(range(128, 256)) * 4  # no UTF-8 text


def zenav(cwd: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def fails_in_one_line(cwd: Path, *args: str, names: tuple[str, ...], timeout: float = 60,
                      code: int | None = None) -> str:
    """Run ``zenav ARGS``; assert the contract; return the line."""
    t0 = time.monotonic()
    done = zenav(cwd, *args, timeout=timeout)
    output = done.stdout + done.stderr
    assert done.returncode != 0, output
    assert code is None or done.returncode == code, (done.returncode, output)
    assert "Traceback" not in output, output
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"{len(lines)} lines on stderr:\n{done.stderr}"
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert time.monotonic() - t0 < timeout
    return lines[0]


@pytest.fixture
def files(tmp_path: Path) -> Path:
    (tmp_path / "binary.toml").write_bytes(BINARY)
    (tmp_path / "folder").mkdir()
    (tmp_path / "garbage.json5").write_text("garbage {{{")
    (tmp_path / "a-file").write_text("")
    return tmp_path


@pytest.mark.parametrize("command", ["config", "learner"])
def test_a_binary_or_folder_config_file(files, command):
    fails_in_one_line(files, command, "--config", str(files / "binary.toml"),
                      names=("binary.toml", "not UTF-8"), code=EX_CONFIG)
    fails_in_one_line(files, command, "--config", str(files / "folder"),
                      names=("folder", "is a folder"), code=EX_CONFIG)


def test_a_binary_scenario_file(files):
    fails_in_one_line(files, "up", "--world", str(files / "binary.toml"), "--steps", "10",
                      "--run-dir", str(files / "run"), names=("binary.toml", "not UTF-8"))
    assert not (files / "run").exists()  # checked before anything started


@pytest.mark.parametrize("name", ["**", "bad/name", ""])
def test_run_names_that_are_no_key_chunk(files, name):
    fails_in_one_line(files, "learner", "--set", f"run.name={name}",
                      names=("run.name", "not a valid name"), code=EX_CONFIG)


def test_run_name_is_checked_by_the_config_itself():
    for name in ("**", "bad/name", "", "-x", "a b"):
        with pytest.raises(ConfigError, match="run.name"):
            load_config(None, [f"run.name={json.dumps(name)}"])
    assert load_config(None, ["run.name=exp-1.b_2"]).run.name == "exp-1.b_2"


@pytest.mark.parametrize("flag, endpoint, problem", [
    ("--listen", "bogus", "not an endpoint"),
    ("--listen", "tcp/127.0.0.1:99999", "port '99999'"),
    ("--listen", "tcp/127.0.0.1:0", "port '0'"),
    ("--connect", "tcp/:7447", "not an endpoint"),
    ("--connect", "carrier-pigeon/host:1", "not an endpoint"),
])
def test_bad_endpoints(files, flag, endpoint, problem):
    fails_in_one_line(files, "router" if flag == "--listen" else "learner", flag, endpoint,
                      names=(flag, problem), code=EX_CONFIG)


def test_endpoints_in_the_config():
    for key in ("zenoh.listen", "zenoh.connect"):
        with pytest.raises(ConfigError, match=f"{key}.0.: .*port '65536'"):
            load_config(None, [f'{key}=["tcp/10.0.0.1:65536"]'])
    cfg = load_config(None, ['zenoh.connect=["tcp/gpu-box:7447", "tls/[::1]:7447", '
                             '"tcp/10.0.0.1:7447?prio=1"]'])
    assert len(cfg.zenoh.connect) == 3


def test_a_missing_or_garbage_zenoh_config_file(files):
    fails_in_one_line(files, "router", "--set",
                      f"zenoh.config_file={json.dumps(str(files / 'missing.json5'))}",
                      names=("zenoh.config_file", "missing.json5", "no such file"),
                      code=EX_CONFIG)
    fails_in_one_line(files, "router", "--set",
                      f"zenoh.config_file={json.dumps(str(files / 'garbage.json5'))}",
                      names=("garbage.json5", "not a valid Zenoh configuration"),
                      code=EX_CONFIG)
    fails_in_one_line(files, "up", "--steps", "10", "--run-dir", str(files / "run"),
                      "--set", f"zenoh.config_file={json.dumps(str(files / 'folder'))}",
                      names=("zenoh.config_file", "not a file"), code=EX_CONFIG)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not on PATH")
def test_certs_out_a_file_and_negative_days(files):
    fails_in_one_line(files, "certs", "--out", str(files / "a-file"), "--hosts", "localhost",
                      names=("--out", "a-file", "not a folder"))
    fails_in_one_line(files, "certs", "--out", str(files / "pki"), "--hosts", "localhost",
                      "--days", "-5", names=("--days", "-5"))
    assert not (files / "pki").exists()


def test_huge_integers_are_bounded(files):
    fails_in_one_line(files, "learner", "--set",
                      "learner.batch_size=99999999999999999999999",
                      names=("learner.batch_size", "64-bit"), code=EX_CONFIG)
    for setting, problem in (("learner.batch_size=1000000", "maximum"),
                             ("learner.replay_capacity=1000000000", "maximum"),
                             ("sac.hidden=[10000000]", "maximum"),
                             ("learner.max_behind=9223372036854775807", "maximum")):
        with pytest.raises(ConfigError, match=problem):
            load_config(None, [setting])
    with pytest.raises(ConfigError, match="must not exceed learner.replay_capacity"):
        load_config(None, ["learner.replay_capacity=64"])  # batch_size 128
    # Checked once all --set are in: the order of the two does not matter.
    cfg = load_config(None, ["learner.replay_capacity=64", "learner.batch_size=32",
                             "learner.warmup_steps=100"])
    assert cfg.learner.replay_capacity == 64


def test_world_that_does_not_exist_fails_before_anything_starts(files):
    line = fails_in_one_line(files, "up", "--world", "nonexist.toml", "--steps", "100",
                             "--run-dir", str(files / "run"), names=("nonexist.toml",),
                             code=EX_CONFIG, timeout=30)
    assert "no such scenario file" in line
    assert not (files / "run").exists()
    fails_in_one_line(files, "actors", "--count", "2", "--set", "env.world=nonexist.toml",
                      names=("nonexist.toml",), code=EX_CONFIG, timeout=30)


def test_actors_first_id_below_zero_fails_at_once(files):
    fails_in_one_line(files, "actors", "--first-id", "-5",
                      names=("--first-id", "actors.first_id", "-5"), code=EX_CONFIG,
                      timeout=30)


def raise_config_error(message: str) -> None:
    """A spawn target that cannot start for a configuration reason."""
    raise ConfigError(message)


def test_supervisor_does_not_restart_a_configuration_error():
    with Supervisor(max_restarts=5) as sup:
        child = sup.add("misconfigured", raise_config_error, "bad key", restart=True)
        deadline = time.monotonic() + 30
        dead = []
        while not dead and time.monotonic() < deadline:
            dead = sup.poll()
            time.sleep(0.02)
        time.sleep(1.0)  # a restart would be due by now (first back-off 0.5 s)
        assert not sup.poll()
    assert dead == [child] and child.exit_codes == [EX_CONFIG] and child.restarts == 0


def test_zenav_up_stops_when_a_role_has_a_configuration_error(tmp_path):
    """A world that is gone by the time the actors start (they read it after the
    launcher checked it): each actor exits with EX_CONFIG once, the launcher stops the
    run naming it instead of restarting actors for ever."""
    world = tmp_path / "world.toml"
    shutil.copy(Path(__file__).resolve().parents[1] / "actors/worlds/env1.toml", world)
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--actors", "2", "--world",
           str(world), "--steps", "2000", "--run-dir", str(tmp_path / "run"),
           "--no-record", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:  # the actors start once the learner is up
        lines.append(line)
        if "learner started (pid" in line:
            world.unlink()
            break
    try:
        out = "".join(lines) + proc.communicate(timeout=120)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"zenav up did not stop:\n{proc.communicate()[0][-3000:]}")
    assert proc.returncode != 0, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    assert "configuration error" in out and "restarting in" not in out, out[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert "cannot start: configuration error" in summary["failure"]
    assert summary["actor_restarts"] == 0
