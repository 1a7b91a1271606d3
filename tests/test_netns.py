"""Two hosts on one machine: the router and the learner in one network namespace, the
actors in another, joined by a veth pair with addresses this test assigns
(10.211.0.1/24 and 10.211.0.2/24, inside the namespaces only). Every role runs as its
own ``zenav`` command, as on separate machines. The link is cut and restored: training
resumes by itself, and the transition accounting says what was lost or delayed. A cut
of 3 s is shorter than Zenoh's link lease (10 s): the TCP connection survives and what
the actors sent meanwhile arrives late. A cut of 12 s outlasts the lease: both sides
drop the session, the actors act on without a learner (their batches go nowhere: a
sequence gap), and the client reconnects once the link is back.

Needs root (``ip netns add``); skipped with the reason otherwise. The namespaces and
every process in them are removed at the end, also on failure.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HOST_A, HOST_B = "10.211.0.1", "10.211.0.2"
SETTINGS = ["learner.warmup_steps=128", "learner.batch_size=32", "learner.broadcast_every=20",
            "learner.utd_ratio=0.25", "learner.max_behind=100", "sac.hidden=[32, 32]",
            "actors.batch_size=16", "actors.max_delay_s=0.1", "actors.max_in_flight=512",
            "env.world=env1", "env.max_episode_steps=200", "zenoh.mode=client",
            "run.name=netns", "learner.backend=autograd"]  # no first-update compile


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _netns_problem() -> str | None:
    """Why this machine cannot run the test, or None."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    probe = f"ztprobe{os.getpid()}"
    done = _ip("netns", "add", probe, check=False)
    if done.returncode != 0:
        return f"cannot create network namespaces here (ip netns add: {done.stderr.strip()})"
    _ip("netns", "del", probe, check=False)
    return None


pytestmark = pytest.mark.skipif(_netns_problem() is not None,
                                reason=str(_netns_problem()))


@pytest.fixture
def two_hosts():
    """Namespaces ``a`` (10.211.0.1) and ``b`` (10.211.0.2) joined by veth; yields
    ``(ns_a, ns_b, veth_b)`` and removes everything afterwards."""
    tag = os.getpid() % 100000
    ns_a, ns_b, veth_a, veth_b = f"zta{tag}", f"ztb{tag}", f"ztva{tag}", f"ztvb{tag}"
    try:
        _ip("netns", "add", ns_a)
        _ip("netns", "add", ns_b)
        _ip("link", "add", veth_a, "type", "veth", "peer", "name", veth_b)
        _ip("link", "set", veth_a, "netns", ns_a)
        _ip("link", "set", veth_b, "netns", ns_b)
        for ns, dev, addr in ((ns_a, veth_a, HOST_A), (ns_b, veth_b, HOST_B)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield ns_a, ns_b, veth_b
    finally:
        for ns in (ns_a, ns_b):
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            _ip("netns", "del", ns, check=False)  # takes the veth pair with it


class Hosts:
    """``zenav`` commands started inside a namespace; all stopped at the end."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir, self.procs = log_dir, {}

    def run(self, ns: str, name: str, *argv: str) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "w")
        proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], cwd=REPO,
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs[name] = proc
        return proc

    def zenav(self, ns: str, name: str, *args: str) -> subprocess.Popen:
        sets = [x for s in SETTINGS for x in ("--set", s)]
        return self.run(ns, name, "-m", "deploy.cli", *args, *sets)

    def stop(self, name: str, grace_s: float = 40.0) -> int | None:
        proc = self.procs[name]
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        return proc.returncode

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text()[-3000:]

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(5)


def read_metrics(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def newest(rows: list[dict], component: str) -> dict:
    return next((r for r in reversed(rows) if r["component"] == component), {})


def wait_rows(path: Path, condition, timeout_s: float, what: str, hosts: Hosts) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rows = read_metrics(path)
        if condition(rows):
            return rows
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}; learner: "
                         f"{newest(read_metrics(path), 'learner')}\n--- learner log:\n"
                         f"{hosts.log('learner')}\n--- actors log:\n{hosts.log('actors')}")


@pytest.mark.parametrize("cut_s", [3.0, 12.0])
def test_learner_and_actors_on_two_hosts_survive_a_link_cut(two_hosts, tmp_path, cut_s):
    ns_a, ns_b, veth_b = two_hosts
    router = f"tcp/{HOST_A}:7447"
    metrics = tmp_path / "metrics.jsonl"
    hosts = Hosts(tmp_path)
    try:
        hosts.zenav(ns_a, "router", "router", "--listen", router)
        hosts.run(ns_a, "observer", str(REPO / "tests" / "test_faults_harness.py"), "observe",
                  router, "netns", str(metrics))
        hosts.zenav(ns_a, "learner", "learner", "--connect", router, "--run-dir",
                    str(tmp_path / "run"))
        hosts.zenav(ns_b, "actors", "actors", "--count", "2", "--first-id", "0",
                    "--connect", router)

        def received(rows: list[dict]) -> int:
            return int(newest(rows, "learner").get("transitions_received", 0))

        # ... and a metrics report of each actor before the cut: the accounting below
        # compares the actors' own counts before the cut and after the restore.
        rows = wait_rows(metrics, lambda r: newest(r, "learner").get("actor0_received", 0) > 200
                         and newest(r, "learner").get("actor1_received", 0) > 200
                         and newest(r, "learner").get("updates", 0) > 20
                         and all("transitions_sent" in newest(r, f"actor-{i}") for i in (0, 1)),
                         120, "training across the two hosts", hosts)
        before = newest(rows, "learner")
        cut_ns = time.time_ns()
        _ip("-n", ns_b, "link", "set", veth_b, "down")
        time.sleep(cut_s)
        _ip("-n", ns_b, "link", "set", veth_b, "up")
        restored_ns = time.time_ns()
        # What the learner counted up to the restore (published before it: in-flight
        # batches can arrive during the cut, or reports queue and arrive late) is not a
        # resumption; only reports published after the restore that count more are.
        def at_restore(rows: list[dict]) -> int:
            return max((r["transitions_received"] for r in rows if r["component"] == "learner"
                        and r["sent_ns"] <= restored_ns), default=0)

        def resumed_rows(rows: list[dict]) -> list[dict]:
            return [r for r in rows if r["component"] == "learner"
                    and r["sent_ns"] > restored_ns
                    and r["transitions_received"] > at_restore(rows)]

        rows = wait_rows(metrics, lambda r: received(r) > at_restore(r) + 400
                         and newest(r, "learner")["updates"] > before["updates"] + 40
                         and resumed_rows(r), 60, "training to resume after the cut", hosts)
        # Every actor stream is back, and the stall is over within seconds of the restore.
        after = newest(rows, "learner")
        assert after["actor0_received"] > before["actor0_received"]
        assert after["actor1_received"] > before["actor1_received"]
        resumed = resumed_rows(rows)[0]
        stall_s = (resumed["got_ns"] - cut_ns) / 1e9
        # Stop the actors (they flush and wait for the learner's receipt), then the learner:
        # the final counts reconcile exactly.
        assert hosts.stop("actors") == 0, hosts.log("actors")
        time.sleep(1.0)
        assert hosts.stop("learner") == 0, hosts.log("learner")
        rows = read_metrics(metrics)
        final = newest(rows, "learner")
        assert final.get("final") is True
        sent = sum(newest(rows, f"actor-{i}").get("transitions_sent", 0) for i in (0, 1))
        assert all(newest(rows, f"actor-{i}").get("final") is True for i in (0, 1))
        assert final["transitions_sent_seen"] == sent
        assert final["transitions_received"] + final["transitions_lost"] == sent
        assert final["transitions_rejected"] == 0
        # During the cut: what the actors sent (their own counts just before the cut and
        # just after the restore) minus what was lost arrived late: delayed, not lost.
        sent_during = sum(
            next(r for r in rows if r["component"] == f"actor-{i}" and r["sent_ns"] >= restored_ns
                 )["transitions_sent"]
            - newest([r for r in rows if r["component"] == f"actor-{i}"
                      and r["sent_ns"] <= cut_ns], f"actor-{i}")["transitions_sent"]
            for i in (0, 1))
        lost_during = final["transitions_lost"] - before["transitions_lost"]
        print(f"link cut {cut_s:.0f} s: reception stalled {stall_s:.1f} s; the actors sent "
              f"~{sent_during} transitions meanwhile: {lost_during} lost "
              f"({final['sequence_gaps'] - before['sequence_gaps']} sequence gaps), "
              f"~{sent_during - lost_during} delayed; final {final['transitions_received']} "
              f"received + {final['transitions_lost']} lost = {sent} sent")
        assert stall_s < cut_s + 15
        assert lost_during == 0 and final["sequence_gaps"] == before["sequence_gaps"]
        if cut_s > 10.0:  # past the lease: the session was dropped; the actors kept what
            # they made (their outbox) and sent it again from the learner's next step
            assert sum(newest(rows, f"actor-{i}")["transitions_resent"] for i in (0, 1)) > 0
    finally:
        hosts.stop("observer", 5) if "observer" in hosts.procs else None
        hosts.close()
