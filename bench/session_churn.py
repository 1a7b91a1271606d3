"""Memory of a router and a subscriber while publishing sessions come and go.

A router process and a learner-like subscriber process (``transitions/*`` into a bounded
FIFO drained in a loop) run for the whole measurement; meanwhile ``--sessions``
publishing sessions come and go one after the other, each in a process of its own by
default (what an actor restart is; ``--same-process`` opens them all in this process):
open a client session, declare a transitions publisher, put ``--batches`` real
TransitionBatch payloads (64 rows, ~10 KB), close, exit. The RSS (``VmRSS``) of the
router and the subscriber is read after every session, and so is how much of it is
Zenoh shared memory (``/dev/shm/*.zenoh`` mappings).

Modes (``--modes``, each a fresh router + subscriber pair):

- ``shm``: Zenoh's defaults (shared memory on: its transport optimisation sends every
  payload over 3 KB through a 16 MiB ``/dev/shm`` pool of the publishing process), as
  zenav ran before it turned shared memory off;
- ``shm+arena2``: the same with ``MALLOC_ARENA_MAX=2`` in the environment of the
  router and the subscriber (glibc: at most two malloc arenas; tests allocator
  fragmentation);
- ``shm+trim``: the same, the router and the subscriber calling glibc's
  ``malloc_trim(0)`` once a second (hands freed heap pages back to the kernel);
- ``noshm``: zenav's configuration (``deploy.runtime.session.zenoh_config``: shared memory
  off).

Growth is reported per session (least-squares slope over each half of the sessions: a
plateau shows as ~0) and as last minus the RSS after the first session.

    python bench/session_churn.py [--sessions 30] [--batches 50] [--modes shm,noshm]

Prints one JSON object (and writes it to ``--json`` if given).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from deploy.runtime.config import RunConfig
from deploy.runtime.session import (
    free_tcp_endpoint,
    open_session,
    start_router,
    stop_on_signals,
    transitions_publisher,
    wait_matching,
)
from protocol.keys import Keys
from protocol.messages import TransitionBatch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.procs import rss_mb, terminate  # noqa: E402 (after the path)

MODES = {  # name: (environment of router and subscriber, malloc_trim, shared memory)
    "shm": ({}, False, True),
    "shm+arena2": ({"MALLOC_ARENA_MAX": "2"}, False, True),
    "shm+trim": ({}, True, True),
    "noshm": ({}, False, False),
}
def shm_mb(pid: int) -> float:
    """Resident MB of the process's Zenoh shared-memory mappings."""
    total, in_shm = 0, False
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        if re.match(r"^[0-9a-f]+-[0-9a-f]+ ", line):
            in_shm = line.rstrip().endswith(".zenoh")
        elif in_shm and line.startswith("Rss:"):
            total += int(line.split()[1])
    return total / 1024


def _trimmer(stop: threading.Event) -> None:
    libc = ctypes.CDLL("libc.so.6")
    while not stop.wait(1.0):
        libc.malloc_trim(0)


def _config(endpoint: str, shm: bool):
    cfg = RunConfig()
    cfg.zenoh.mode, cfg.zenoh.connect = "client", [endpoint]
    cfg.zenoh.shared_memory = shm  # on: zenoh's own default; zenav's default is off
    return cfg


def serve(role: str, endpoint: str, trim: bool, shm: bool) -> None:
    """Child: the router, or a subscriber that drains transitions like the learner."""
    stop = threading.Event()
    stop_on_signals(stop, (signal.SIGTERM,))
    if trim:
        threading.Thread(target=_trimmer, args=(stop,), daemon=True).start()
    cfg = _config(endpoint, shm)
    if role == "router":
        session = start_router([endpoint], cfg)
        print("ready", flush=True)
        stop.wait()
    else:
        session = open_session(cfg, "learner", wait_s=30)
        sub = session.declare_subscriber(Keys(cfg.run.name).transitions_all,
                                         zenoh.handlers.FifoChannel(8))
        print("ready", flush=True)
        while not stop.is_set():
            if sub.try_recv() is None:
                time.sleep(0.001)
        sub.undeclare()
    session.close()


def publish(endpoint: str, shm: bool, actor_id: int, batches: int) -> None:
    """One publishing session (an actor's life): open, put ``batches`` batches, close."""
    cfg = _config(endpoint, shm)
    rng = np.random.default_rng(actor_id)
    n = 64
    session = open_session(cfg, "actor")
    pub = transitions_publisher(session, Keys(cfg.run.name), actor_id)
    wait_matching(pub, 5.0)
    for seq in range(batches):
        pub.put(TransitionBatch(
            actor_id=actor_id, seq=seq, first_step=seq * n, policy_version=np.full(n, -1),
            obs=rng.random((n, 14), dtype=np.float32),
            action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            reward=rng.standard_normal(n).astype(np.float32),
            next_obs=rng.random((n, 14), dtype=np.float32),
            terminated=np.zeros(n, bool), truncated=np.zeros(n, bool)).encode())
    time.sleep(0.2)  # let the transport send what it holds
    pub.undeclare()
    session.close()


def _child(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, *args], cwd=REPO,
                            env={**os.environ, **env}, stdout=subprocess.PIPE, text=True)


def start_server(role: str, endpoint: str, env: dict[str, str], trim: bool,
                 shm: bool) -> subprocess.Popen:
    proc = _child(["--serve", role, "--endpoint", endpoint] + (["--shm"] if shm else [])
                  + (["--trim"] if trim else []), env)
    if proc.stdout.readline().strip() != "ready":  # type: ignore[union-attr]
        proc.kill()
        raise SystemExit(f"{role} did not start")
    return proc


def slope(ys: list[float]) -> float:
    n = len(ys)
    if n < 2:
        return 0.0
    mx, my = (n - 1) / 2, sum(ys) / n
    return sum((i - mx) * (y - my) for i, y in enumerate(ys)) / sum(
        (i - mx) ** 2 for i in range(n))


def measure(mode: str, sessions: int, batches: int, settle_s: float,
            same_process: bool) -> dict:
    env, trim, shm = MODES[mode]
    endpoint = free_tcp_endpoint()
    router = start_server("router", endpoint, env, trim, shm)
    sub = start_server("sub", endpoint, env, trim, shm)
    procs = {"router": router, "subscriber": sub}
    series: dict[str, list[float]] = {r: [] for r in procs}
    shm_series: dict[str, list[float]] = {r: [] for r in procs}
    base = {r: rss_mb(p.pid) for r, p in procs.items()}
    try:
        for k in range(sessions):
            if same_process:
                publish(endpoint, shm, k % 8, batches)
            else:
                pub = _child(["--publish", str(k % 8), "--endpoint", endpoint,
                              "--batches", str(batches)] + (["--shm"] if shm else []), {})
                if pub.wait(120) != 0:
                    raise SystemExit(f"publishing session {k} failed")
            time.sleep(settle_s)
            for r, p in procs.items():
                if p.poll() is not None or (rss := rss_mb(p.pid)) is None:
                    raise SystemExit(f"the {r} died (exit code {p.poll()}) after "
                                     f"{k + 1} publishing sessions")
                series[r].append(round(rss, 1))
                shm_series[r].append(round(shm_mb(p.pid), 1))
    finally:
        for proc in (sub, router):
            terminate(proc, 10)
    out: dict = {"mode": mode, "env": env, "malloc_trim": trim, "shared_memory": shm}
    for r, ys in series.items():
        half = len(ys) // 2
        out[r] = {"rss_mb_start": round(base[r], 1), "rss_mb_after_first": ys[0],
                  "rss_mb_last": ys[-1], "growth_mb_after_first": round(ys[-1] - ys[0], 1),
                  "mb_per_session_first_half": round(slope(ys[:half]), 2),
                  "mb_per_session_second_half": round(slope(ys[half:]), 2),
                  "shm_mb_last": shm_series[r][-1], "series": ys}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=30)
    ap.add_argument("--batches", type=int, default=50, help="puts per session")
    ap.add_argument("--settle-s", type=float, default=1.0,
                    help="wait after each session before reading RSS")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--same-process", action="store_true",
                    help="open every publishing session in this process")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--serve", choices=("router", "sub"), help=argparse.SUPPRESS)
    ap.add_argument("--publish", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--shm", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--trim", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.serve, args.endpoint, args.trim, args.shm)
        return
    if args.publish is not None:
        publish(args.endpoint, args.shm, args.publish, args.batches)
        return
    results = [measure(m, args.sessions, args.batches, args.settle_s, args.same_process)
               for m in args.modes.split(",")]
    text = json.dumps({"sessions": args.sessions, "batches_per_session": args.batches,
                       "process_per_session": not args.same_process, "results": results},
                      indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
