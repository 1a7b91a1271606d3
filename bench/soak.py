"""Soak: ``zenav up`` with 4 laser actors for N minutes while actors are SIGKILLed at
random (and the learner once), with the memory of every role sampled throughout.

Timeline: start-up (until the learner updates and every actor reports), a fault-free
quarter of the remaining time (the "before" rate), then faults: every ``--kill-every-s``
seconds one actor chosen at random is SIGKILLed (``zenav up``'s supervisor restarts it),
and once, halfway through, the learner (``--no-kill-learner`` to skip; it survives only if
``zenav up`` restarts its learner, which then resumes from its newest checkpoint). At the
end ``zenav up`` gets SIGTERM and shuts down in order; its ``summary.json`` gives the
final accounting.

Measured:
- env steps/s of the whole system (sum over actors, from their metrics; a restarted
  actor's count is banked) before vs during faults, and their ratio; the same for the
  learner's updates/s (the training that really happens: actors act on, unthrottled,
  while no learner is up, and those transitions are lost);
- transitions sent / received / lost (``zenav up``'s summary), sequence gaps, rejections;
- actor kills and restarts, learner kills and restarts survived (a new learner
  incarnation that goes on updating from its checkpoint's count);
- peak RSS of each role (``VmRSS`` of ``/proc/<pid>/status`` every ``--sample-s``):
  launcher (with the in-process router), learner, recorder, actors; and the growth of the
  long-lived ones (median of the last fifth of their samples minus the first fifth, after
  start-up), with a note;
- payload bytes per transition, per weight broadcast and per second by key kind (a
  subscriber on ``zenav/<run>/**``), for the bandwidth table of deploy/README.md.

    python bench/soak.py [--minutes 10] [--actors 4] [--kill-every-s 30] [--seed 0]

Flood mode (``--flood N``, no kills): after start-up, a no-flood window of
``--flood-baseline-s``, then N puts with Zenoh's default QoS (what anything on the bus
can send) of ``--flood-bytes`` random bytes on one data key (``--flood-key transitions``
with ``--flood-id 77``, an id no actor holds, by default), paced over at most
``--flood-s`` seconds, from a client of the same loopback router, then
``--flood-after-s`` of recovery. Measured, without and with the flood (flood window =
the flood plus the recovery): the longest silence of the learner's receipts and of
``metrics/learner`` as heard by a session with an actor's subscriptions, the times the
learner's liveliness token went away (for that session and for the actors), and env
steps/s::

    python bench/soak.py --flood 20000 --flood-s 3 --actors 2

Prints one JSON object (and writes it to ``--json`` if given).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.procs import rss_mb, terminate
from deploy.run_totals import check_actor_values, check_learner_values
from deploy.runtime.config import load_config
from protocol.keys import Keys
from protocol.messages import ProtocolError, decode_metrics, decode_transitions
from deploy.runtime.session import AliveWatcher, free_tcp_endpoint, open_session

STARTED = re.compile(r"zenav\.up: (\S+) started \(pid (\d+)\)")
SOAK_SETTINGS = ["learner.checkpoint_every_s=20"]  # a learner kill loses at most 20 s
SETTLE_S = 15.0  # after start-up, before the "before" window: warm-up transients


class Watch:
    """What the soak hears: role pids from ``zenav up``'s log, every metrics message,
    payload bytes by key kind, and RSS samples per role process."""

    def __init__(self, cfg, log_path: Path) -> None:
        self.keys = Keys(cfg.run.name)
        self.log_path = log_path
        self.pids: dict[str, int] = {}  # role name -> current pid
        self.lock = threading.Lock()
        self.actors: dict[int, dict[str, Any]] = {}
        self.banked_steps = 0
        self.learner: dict[str, Any] = {}
        self.incarnations: list[int] = []
        self.owed_max = 0  # the most updates any learner incarnation owed
        self.bytes: dict[str, int] = defaultdict(int)
        self.counts: dict[str, int] = defaultdict(int)
        self.transition_rows = 0
        self.metrics_ignored = 0  # metrics messages that fail deploy.run_totals' checks
        self.rss: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
        self.session = open_session(cfg, "soak", wait_s=120)
        self.sub = self.session.declare_subscriber(self.keys.root_all, self._on_sample)

    def _on_sample(self, sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            kind, who = self.keys.parse(str(sample.key_expr))
        except ProtocolError:
            kind, who = str(sample.key_expr).split("/")[2], None  # e.g. camera
        if kind == "metrics":
            kind = f"metrics/{who if who in ('learner', 'depth') else 'actor'}"
        rows = 0
        if kind == "transitions":
            try:
                rows = len(decode_transitions(payload))
            except ProtocolError:
                pass
        with self.lock:
            self.bytes[kind] += len(payload)
            self.counts[kind] += 1
            self.transition_rows += rows
        if not kind.startswith("metrics"):
            return
        try:
            m = decode_metrics(payload)
        except ProtocolError:
            return
        check = (check_learner_values if m.component == "learner" else check_actor_values
                 if m.component.startswith("actor-") else None)
        if check is None or check(m.values) is not None:  # a forgery is not a figure
            with self.lock:
                self.metrics_ignored += 1
            return
        with self.lock:
            if m.component == "learner":
                self.learner = m.values
                self.owed_max = max(self.owed_max, int(m.values.get("owed_updates_max", 0)))
                inc = m.values.get("incarnation")
                if inc is not None and inc not in self.incarnations:
                    self.incarnations.append(inc)
            elif m.component.startswith("actor-"):
                i = int(m.component[6:])
                old = self.actors.get(i)
                if old is not None and m.values["env_steps"] < old["env_steps"]:
                    self.banked_steps += int(old["env_steps"])  # a restarted actor
                self.actors[i] = m.values

    def env_steps(self) -> int:
        with self.lock:
            return self.banked_steps + sum(int(v["env_steps"]) for v in self.actors.values())

    def learner_losses(self) -> int:
        """Times the actors (their newest processes) lost the learner's liveliness."""
        with self.lock:
            return sum(int(v.get("learner_losses", 0)) for v in self.actors.values())

    def read_pids(self) -> None:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        for name, pid in STARTED.findall(text):
            self.pids[name] = int(pid)

    def sample_rss(self, launcher_pid: int) -> None:
        self.read_pids()
        now = time.monotonic()
        for name, pid in [("launcher", launcher_pid), *self.pids.items()]:
            mb = rss_mb(pid)
            if mb is not None:
                self.rss[(name, pid)].append((now, mb))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def rate(watch: Watch, seconds: float, stop: threading.Event) -> tuple[float, float]:
    """Env steps/s of the whole system and learner updates/s over the next ``seconds``
    (cut short by stop)."""
    s0, u0, t0 = watch.env_steps(), watch.learner.get("updates", 0), time.monotonic()
    stop.wait(seconds)
    elapsed = max(time.monotonic() - t0, 1e-9)
    return ((watch.env_steps() - s0) / elapsed,
            (watch.learner.get("updates", 0) - u0) / elapsed)


def memory_report(watch: Watch, warm_s: float) -> dict[str, Any]:
    """Peak RSS per role (actors together); for each long-lived process (not actors,
    which are killed), the median RSS of the first, middle and last fifth of its samples
    after ``warm_s`` (the trend) and the growth last minus first."""
    peak: dict[str, float] = {}
    trend: dict[str, list[float]] = {}
    for (name, pid), samples in watch.rss.items():
        role = "actor" if name.startswith("actor-") else name
        peak[role] = max(peak.get(role, 0.0), max(mb for _, mb in samples))
        t0 = samples[0][0]
        steady = [mb for t, mb in samples if t - t0 >= warm_s]
        if role != "actor" and len(steady) >= 10:
            k = max(len(steady) // 5, 2)
            mid = len(steady) // 2
            trend[f"{role}_pid{pid}"] = [round(statistics.median(part), 1) for part in (
                steady[:k], steady[mid - k // 2:mid - k // 2 + k], steady[-k:])]
    return {"peak_rss_mb": {k: round(v, 1) for k, v in sorted(peak.items())},
            "rss_mb_first_mid_last": dict(sorted(trend.items())),
            "rss_growth_mb": {k: round(v[2] - v[0], 1) for k, v in sorted(trend.items())}}


def encoded_sizes(cfg, actors: int = 100) -> dict[str, int]:
    """Bytes of the messages the bandwidth table needs, encoded by the codec with the
    run config's sizes: a full transition batch, the policy of the default networks
    (SAC and DDPG), metrics/learner and the receipts with ``actors`` actor accounts, a
    camera frame for the depth service and its reply."""
    import numpy as np

    from learner import make_agent
    from learner.credit import CreditLedger
    from learner.ingest import Ingest
    from learner.replay import ReplayBuffer
    from protocol.messages import (
        DepthReply,
        DepthRequest,
        Metrics,
        PolicyWeights,
        TransitionBatch,
    )
    from protocol.spaces import ACT_DIM, obs_dim

    e, n = cfg, cfg.actors.batch_size
    rng = np.random.default_rng(0)
    o = obs_dim(cfg.env.n_beams)
    batch = TransitionBatch(
        actor_id=7, seq=3, first_step=3 * n, policy_version=np.full(n, 1200),
        obs=rng.random((n, o), dtype=np.float32), action=rng.uniform(-1, 1, (n, 2)).astype(
            np.float32), reward=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.random((n, o), dtype=np.float32), terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool), pose=rng.random((n, 3), dtype=np.float32),
        ranges_m=rng.random((n, e.env.n_beams), dtype=np.float32))
    sizes = {"transition_batch": len(batch.encode()), "transitions_per_batch": n}
    for algo in ("sac", "ddpg"):
        cfg.learner.algo = algo
        policy = make_agent(cfg, o, ACT_DIM).export_for(cfg, version=1200)
        sizes[f"weights_{algo}"] = len(PolicyWeights.from_exported(policy, 1200).encode())
    cfg.learner.algo = "sac"
    ingest = Ingest(Keys(cfg.run.name), ReplayBuffer(1000, o, ACT_DIM))
    keys = Keys(cfg.run.name)
    for i in range(actors):
        one = TransitionBatch(**{**batch.__dict__, "actor_id": 1000 + i})
        ingest.ingest(keys.transitions(1000 + i), one.encode())
    values = {"updates": 123456, "buffer_size": 100000, "incarnation": 1797153846851892,
              **ingest.metrics()}
    sizes[f"metrics_learner_{actors}_actors"] = len(Metrics("learner", values).encode())
    receipts = CreditLedger().receipts(
        incarnation=1797153846851892, updates=123456, owed_updates=480, headroom=300,
        budget=500, live=sorted(ingest.accounts), accounts=ingest.accounts)
    sizes[f"receipts_{actors}_actors"] = len(receipts.encode())
    frame = rng.integers(0, 255, (e.camera.height, e.camera.width, 3), dtype=np.uint8)
    sizes["depth_request"] = len(DepthRequest(7, 99, frame).encode())
    sizes["depth_reply"] = len(DepthReply(7, 99, rng.random(e.env.n_beams, dtype=np.float32) + 0.2,
                                          model_ms=3.0, disparity=rng.random(
                                              e.camera.width, dtype=np.float32)).encode())
    return sizes


class ActorView:
    """What an actor hears from the learner, on a session of its own with an actor's
    narrow subscriptions (``receipts``, plus ``metrics/learner``), and the learner's
    liveliness: arrival times and the times the learner's token went away."""

    def __init__(self, cfg) -> None:
        self.keys = Keys(cfg.run.name)
        self.session = open_session(cfg, "actorview", wait_s=60)
        self.lock = threading.Lock()
        self.times: dict[str, list[float]] = {"receipts": [], "learner_metrics": []}
        self.learner_left: list[float] = []
        self.subs = [
            self.session.declare_subscriber(self.keys.receipts,
                                            lambda s: self._seen("receipts")),
            self.session.declare_subscriber(self.keys.metrics("learner"),
                                            lambda s: self._seen("learner_metrics"))]
        self.watcher = AliveWatcher(self.session, self.keys, "learner",
                                    on_leave=lambda role, i: self._left())

    def _seen(self, kind: str) -> None:
        with self.lock:
            self.times[kind].append(time.monotonic())

    def _left(self) -> None:
        with self.lock:
            self.learner_left.append(time.monotonic())

    def longest_gap(self, kind: str, t0: float, t1: float) -> float:
        """Longest time in [t0, t1] with no ``kind`` message (seconds)."""
        with self.lock:
            ts = [t0, *(t for t in self.times[kind] if t0 <= t <= t1), t1]
        return max(b - a for a, b in itertools.pairwise(ts))

    def left_between(self, t0: float, t1: float) -> int:
        with self.lock:
            return sum(t0 <= t <= t1 for t in self.learner_left)

    def close(self) -> None:
        self.watcher.undeclare()
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


FLOOD_KEYS = ("transitions", "episodes", "metrics")


def flood(cfg, key: str, count: int, seconds: float, size: int, seed: int
          ) -> tuple[int, float]:
    """Put ``count`` random ``size``-byte payloads on ``key`` with Zenoh's default QoS
    (what anyone on the bus can do), paced evenly over ``seconds`` and never longer,
    from a session of its own; returns (puts made, seconds taken)."""
    session = open_session(cfg, "flood")
    try:
        payload = random.Random(seed).randbytes(size)
        pub = session.declare_publisher(key)
        t0 = time.monotonic()
        sent = 0
        while sent < count and time.monotonic() - t0 < seconds:
            pub.put(payload)
            sent += 1
            ahead = t0 + sent * seconds / count - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        elapsed = time.monotonic() - t0
        pub.undeclare()
        return sent, elapsed
    finally:
        session.close()


def flood_phase(args: argparse.Namespace, cfg, watch: Watch, up: subprocess.Popen,
                startup_s: float) -> dict[str, Any]:
    """A no-flood window, then a bounded flood on a data key, then a recovery window:
    the longest silence of the learner's receipts and metrics as an actor hears them,
    the learner's liveliness losses, and env steps/s, without and with the flood."""
    view = ActorView(cfg)
    keys = Keys(cfg.run.name)
    key = {"transitions": keys.transitions(args.flood_id),
           "episodes": keys.episodes(args.flood_id),
           "metrics": keys.metrics(f"actor-{args.flood_id}")}[args.flood_key]
    try:
        time.sleep(2.0)  # the view's subscriptions reach the router
        t0 = time.monotonic()
        steps0 = watch.env_steps()
        time.sleep(args.flood_baseline_s)
        t1, steps1 = time.monotonic(), watch.env_steps()
        losses1 = watch.learner_losses()
        rejected1 = watch.learner.get("transitions_rejected", 0)
        sent, flood_s = flood(cfg, key, args.flood, args.flood_s, args.flood_bytes,
                              args.seed)
        time.sleep(args.flood_after_s)
        t2, steps2 = time.monotonic(), watch.env_steps()
        gaps = {kind: (view.longest_gap(kind, t0, t1), view.longest_gap(kind, t1, t2))
                for kind in view.times}
        base_rate, flood_rate = (steps1 - steps0) / (t1 - t0), (steps2 - steps1) / (t2 - t1)
        return {
            "actors": args.actors, "startup_s": round(startup_s, 1),
            "flood_key": key, "flood_messages": args.flood, "flood_messages_sent": sent,
            "flood_s": round(flood_s, 2), "flood_payload_bytes": args.flood_bytes,
            "flood_window_s": round(t2 - t1, 1), "no_flood_window_s": round(t1 - t0, 1),
            **{f"longest_gap_{kind}_s_{when}": round(g, 2) for kind, pair in gaps.items()
               for when, g in zip(("no_flood", "flood"), pair)},
            # no-flood gap / flood gap: 1.0 = the flood changed nothing (higher = better)
            **{f"ratio_gap_{kind}_no_flood_to_flood": round(pair[0] / pair[1], 3)
               for kind, pair in gaps.items()},
            "learner_left_during_flood": view.left_between(t1, t2),
            "actors_learner_losses_during_flood": watch.learner_losses() - losses1,
            "learner_transitions_rejected_during_flood":
                watch.learner.get("transitions_rejected", 0) - rejected1,
            "env_steps_per_s_no_flood": round(base_rate, 1),
            "env_steps_per_s_flood": round(flood_rate, 1),
            "ratio_steps_flood_to_no_flood": round(flood_rate / base_rate, 3)
            if base_rate else 0.0,
            "zenav_up_alive_at_end": up.poll() is None,
        }
    finally:
        view.close()


def fault_phase(args: argparse.Namespace, watch: Watch, up: subprocess.Popen,
                rng: random.Random, t_start: float, startup_s: float,
                stop: threading.Event) -> dict[str, Any]:
    """The fault-free "before" window, then SIGKILLs of actors (and once the learner)
    until ``--minutes`` are up; the rates before and during, kills and survivals."""
    total_s = args.minutes * 60.0
    kills = {"actor": 0, "learner": 0}
    left = total_s - (time.monotonic() - t_start)
    before, updates_before = rate(watch, max(left / 4, 20.0), stop)
    fault_end = t_start + total_s
    learner_kill_at = time.monotonic() + (fault_end - time.monotonic()) / 2
    steps0, t0 = watch.env_steps(), time.monotonic()
    updates_done = 0  # by the learner incarnations of the fault window
    updates_seen, incarnation = watch.learner.get("updates", 0), watch.learner.get(
        "incarnation")
    next_kill = time.monotonic()
    incarnations_at_kill = None
    while time.monotonic() < fault_end and up.poll() is None:
        now = time.monotonic()
        if now >= next_kill:
            watch.read_pids()
            victim = f"actor-{rng.randrange(args.actors)}"
            if victim in watch.pids:
                try:
                    os.kill(watch.pids[victim], signal.SIGKILL)
                    kills["actor"] += 1
                except ProcessLookupError:
                    pass
            next_kill = now + args.kill_every_s
        if not args.no_kill_learner and not kills["learner"] and now >= learner_kill_at:
            watch.read_pids()
            incarnations_at_kill = len(watch.incarnations)
            os.kill(watch.pids["learner"], signal.SIGKILL)
            kills["learner"] += 1
        time.sleep(0.2)
        m = watch.learner
        if m.get("incarnation") != incarnation:  # restarted: counts from its checkpoint
            incarnation, updates_seen = m.get("incarnation"), m.get("resumed_updates", 0)
        updates_done += m.get("updates", 0) - updates_seen
        updates_seen = m.get("updates", 0)
    during = (watch.env_steps() - steps0) / max(time.monotonic() - t0, 1e-9)
    updates_during = updates_done / max(time.monotonic() - t0, 1e-9)
    # Survived: a new learner incarnation came up after the kill and trained on.
    learner_survived = int(
        incarnations_at_kill is not None and len(watch.incarnations) > incarnations_at_kill
        and watch.learner.get("updates", 0) > watch.learner.get("resumed_updates", 0))
    return {
        "minutes": args.minutes, "actors": args.actors, "startup_s": round(startup_s, 1),
        "env_steps_per_s_before_faults": round(before, 1),
        "env_steps_per_s_during_faults": round(during, 1),
        "ratio_steps_during_to_before_faults": round(during / before, 3) if before else 0.0,
        "learner_updates_per_s_before_faults": round(updates_before, 1),
        "learner_updates_per_s_during_faults": round(updates_during, 1),
        "ratio_updates_during_to_before_faults": round(updates_during / updates_before, 3)
        if updates_before else 0.0,
        "actor_kills": kills["actor"], "learner_kills": kills["learner"],
        "learner_incarnations": len(watch.incarnations),
        "learner_restarts_survived": learner_survived,
        "learner_resumed_updates": watch.learner.get("resumed_updates", 0),
        "zenav_up_alive_at_end": up.poll() is None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the whole run")
    ap.add_argument("--actors", type=int, default=4)
    ap.add_argument("--kill-every-s", type=float, default=30.0)
    ap.add_argument("--no-kill-learner", action="store_true", help="kill actors only")
    ap.add_argument("--sample-s", type=float, default=2.0, help="RSS sampling period")
    ap.add_argument("--seed", type=int, default=0, help="which actor dies when")
    ap.add_argument("--run-dir", help="default: a temporary folder")
    ap.add_argument("--json", metavar="FILE", help="also write the result here")
    ap.add_argument("--flood", type=int, default=0, metavar="N",
                    help="instead of faults: N default-QoS puts on a data key (no more "
                         "than --flood-s seconds), between a no-flood and a recovery "
                         "window; loopback only")
    ap.add_argument("--flood-key", choices=FLOOD_KEYS, default="transitions")
    ap.add_argument("--flood-id", type=int, default=77,
                    help="actor id in the flooded key (77: none of the run's; 0: a live "
                         "actor's own key)")
    ap.add_argument("--flood-bytes", type=int, default=1000, help="payload size")
    ap.add_argument("--flood-s", type=float, default=3.0, help="the flood's longest time")
    ap.add_argument("--flood-baseline-s", type=float, default=15.0)
    ap.add_argument("--flood-after-s", type=float, default=20.0,
                    help="measured after the flood, as part of the flood window")
    ap.add_argument("--trace", metavar="FILE", help="write a JSON line per second: env "
                    "steps, learner updates, received, lost, owed updates")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    run_dir = Path(args.run_dir or tempfile.mkdtemp(prefix="zenav-soak-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    endpoint = free_tcp_endpoint()
    sets = [f'zenoh.listen=["{endpoint}"]', *SOAK_SETTINGS]
    cfg = load_config(None, ["zenoh.mode=client", f'zenoh.connect=["{endpoint}"]'])
    log_path = run_dir / "zenav-up.log"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--obs", "laser", "--actors",
           str(args.actors), "--run-dir", str(run_dir / "run"), "--quiet",
           *[x for s in sets for x in ("--set", s)]]
    with open(log_path, "w") as log:
        up = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    t_start = time.monotonic()
    stop = threading.Event()
    watch = Watch(cfg, log_path)

    def sample() -> None:
        with (open(args.trace, "w") if args.trace
              else contextlib.nullcontext()) as trace:
            last = 0.0
            while not stop.wait(min(args.sample_s, 1.0)):
                now = time.monotonic()
                if now - last >= args.sample_s:
                    watch.sample_rss(up.pid)
                    last = now
                if trace is not None:
                    m = watch.learner
                    trace.write(json.dumps({"t": round(now - t_start, 1),
                                            "env_steps": watch.env_steps(), **{
                        k: m.get(k) for k in ("updates", "transitions_received",
                                              "transitions_lost", "owed_updates",
                                              "incarnation")}}) + "\n")
                    trace.flush()

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    result: dict[str, Any] = {}
    try:
        while not (watch.learner.get("updates", 0) > 0 and len(watch.actors) == args.actors):
            if up.poll() is not None or time.monotonic() - t_start > 300:
                raise SystemExit(f"zenav up did not start:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.5)
        startup_s = time.monotonic() - t_start
        stop.wait(SETTLE_S)
        if args.flood:
            result.update(flood_phase(args, cfg, watch, up, startup_s))
        else:
            result.update(fault_phase(args, watch, up, rng, t_start, startup_s, stop))
    finally:
        terminate(up, 180)
        stop.set()
        sampler.join(5)
        watch.close()
    summary_path = run_dir / "run" / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    with watch.lock:
        per = lambda kind: watch.bytes[kind] / watch.counts[kind] if watch.counts[kind] else 0.0
        transitions = watch.transition_rows or 1
        seconds = max(time.monotonic() - t_start, 1e-9)
        bandwidth = {
            "payload_bytes_per_transition": round(watch.bytes["transitions"] / transitions, 1),
            "payload_bytes_per_weight_broadcast": round(per("weights"), 1),
            "weight_broadcasts_per_s": round(watch.counts["weights"] / seconds, 2),
            "payload_bytes_per_s_by_kind": {k: round(v / seconds) for k, v in
                                            sorted(watch.bytes.items())},
        }
    result.update({
        "zenav_up_exit_code": up.returncode, "failure": summary.get("failure"),
        "env_steps": summary.get("env_steps"), "updates": summary.get("updates"),
        "transitions_sent": summary.get("transitions_sent"),
        "transitions_received": summary.get("transitions_received"),
        "transitions_lost": summary.get("transitions_lost"),
        "sequence_gaps": summary.get("sequence_gaps"),
        "transitions_rejected": summary.get("transitions_rejected"),
        "actor_restarts": summary.get("actor_restarts"),
        "max_behind": summary.get("max_behind"),
        "owed_updates_max_last_learner": summary.get("owed_updates_max"),
        "owed_updates_mean_last_learner": summary.get("owed_updates_mean"),
        "owed_updates_max_seen": watch.owed_max,
        "learner_restarts_by_supervisor": summary.get("learner_restarts"),
        "metrics_ignored_by_soak": watch.metrics_ignored,
        "metrics_ignored_by_zenav_up": summary.get("metrics_ignored"),
        **memory_report(watch, warm_s=30.0), **bandwidth,
        "encoded_bytes": encoded_sizes(load_config(None)),
        "run_dir": str(run_dir), "command": " ".join(["python", "bench/soak.py", *sys.argv[1:]]),
    })
    growth = result["rss_growth_mb"]
    result["memory_note"] = (
        "no growth over 20 MB in any long-lived process" if all(v <= 20 for v in growth.values())
        else "growth over 20 MB: " + ", ".join(f"{k} +{v} MB" for k, v in growth.items()
                                               if v > 20))
    text = json.dumps(result, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
