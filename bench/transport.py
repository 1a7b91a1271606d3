"""Transport benchmark: transitions/s a learner-like ingest sustains over Zenoh, against
a bare zenoh-python subscriber receiving the same payloads in the same run.

Three processes, like ``zenav up``: a router (spawned), a publisher (spawned, an actor
stand-in putting TransitionBatch messages with the transitions QoS: reliable, BLOCK)
and this process, the receiver. Each round runs three phases, each on its own key so that
no sample of one phase leaks into another:

- ``bare``: the publisher encodes every batch (fresh seq and time, as an actor does, with
  the recorder's ``pose`` and ``ranges_m`` columns an actor sends too); the subscriber
  callback copies the payload out of Zenoh (``sample.payload.to_bytes()``) and counts
  it. The reference the target is stated against.
- ``zenav``: the same payload stream into the learner's own ingest,
  ``learner.ingest.Ingest.ingest(key, payload)``: key check, ``decode_transitions`` (the
  one decode path: every field of every batch validated), per-actor sequence
  accounting, ``ReplayBuffer.add_batch`` into the preallocated ring (learner/replay.py),
  one insert per message.
- ``ceiling``: the publisher puts one pre-encoded payload over and over (no encoding);
  bare callback. The transport's own ceiling in Python, for context.

Rates are measured at the receiver from the first to the last sample of a phase; the
best round of each phase is reported, with the receiver's CPU time per batch. With BLOCK
congestion control a slow receiver slows the publisher, so every rate is sustainable.
Prints one JSON object.

    python bench/transport.py [--batch-size 64] [--batches 8000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import threading
import time

import numpy as np

from deploy.runtime.config import RunConfig
from protocol.keys import Keys
from protocol.messages import TransitionBatch

OBS_DIM, ACT_DIM, N_RANGES = 14, 2, 10  # the paper's state, action and laser beams


def _config(endpoint: str, mode: str) -> RunConfig:
    cfg = RunConfig()
    cfg.run.name = "bench"
    cfg.zenoh.mode = mode
    cfg.zenoh.connect = [endpoint]
    return cfg


def _router(endpoint: str, ready: mp.Event, stop: mp.Event) -> None:
    from deploy.runtime.session import start_router
    router = start_router([endpoint])
    ready.set()
    stop.wait()
    router.close()


def _publisher(endpoint: str, mode: str, batch_size: int, control: mp.Queue,
               done: mp.Queue) -> None:
    """On ("go", key_actor_id, n_batches, fresh) put n_batches on that actor's key:
    encoded one by one as an actor does (fresh) or one payload pre-encoded once."""
    from deploy.runtime.session import open_session, transitions_publisher, wait_matching
    cfg = _config(endpoint, mode)
    session = open_session(cfg, "actor")
    rng = np.random.default_rng(0)
    n = batch_size
    obs = rng.standard_normal((n + 1, OBS_DIM), dtype=np.float32)
    batch = TransitionBatch(
        actor_id=0, seq=0, first_step=0, policy_version=np.arange(n), obs=obs[:-1],
        action=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        reward=rng.standard_normal(n, dtype=np.float32), next_obs=obs[1:],
        terminated=rng.random(n) < 0.01, truncated=np.zeros(n, bool),
        pose=rng.standard_normal((n, 3), dtype=np.float32),
        ranges_m=rng.uniform(0.1, 3.5, (n, N_RANGES)).astype(np.float32))
    while (msg := control.get())[0] == "go":
        _, actor_id, n_batches, fresh = msg
        pub = transitions_publisher(session, Keys(cfg.run.name), actor_id)
        if not wait_matching(pub, 10.0):
            done.put(("error", "no subscriber matched"))
            continue
        batch.actor_id = actor_id
        payload = batch.encode()
        t0 = time.perf_counter()
        for seq in range(n_batches):
            if fresh:  # fields set directly: the batch was validated at construction
                batch.seq, batch.first_step = seq, seq * n
                batch.sent_time_ns = time.time_ns()
                payload = batch.encode()
            pub.put(payload)
        done.put(("sent", n_batches, time.perf_counter() - t0))
        pub.undeclare()
    session.close()


class _Phase:
    """Counts samples and records the arrival time of the first and the last one."""

    def __init__(self, n_batches: int) -> None:
        self.n_batches, self.count, self.nbytes = n_batches, 0, 0
        self.t_first = self.t_last = 0.0
        self.cpu_first = self.cpu_last = 0.0  # this process's CPU time (all threads)
        self.finished = threading.Event()

    def arrived(self, nbytes: int) -> None:
        now = time.perf_counter()
        if self.count == 0:
            self.t_first, self.cpu_first = now, time.process_time()
        self.count += 1
        self.nbytes += nbytes
        self.t_last = now
        if self.count == self.n_batches:
            self.cpu_last = time.process_time()
            self.finished.set()

    def cpu_us_per_batch(self) -> float:
        return (self.cpu_last - self.cpu_first) / max(self.count - 1, 1) * 1e6

    def transitions_per_s(self, batch_size: int) -> float:
        return (self.count - 1) * batch_size / max(self.t_last - self.t_first, 1e-9)


PHASES = {"bare": True, "zenav": True, "ceiling": False}
"""Phase name -> whether the publisher encodes every batch afresh."""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=64, help="transitions per batch")
    parser.add_argument("--batches", type=int, default=8000, help="batches per phase")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of all phases")
    parser.add_argument("--mode", choices=("client", "peer"), default="client",
                        help="session mode of publisher and receiver (client: every "
                             "sample crosses the router; peer: direct after discovery)")
    args = parser.parse_args()

    from learner.ingest import Ingest
    from learner.replay import ReplayBuffer
    from deploy.runtime.session import free_tcp_endpoint, open_session

    endpoint = free_tcp_endpoint()
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    control, done = ctx.Queue(), ctx.Queue()
    router = ctx.Process(target=_router, args=(endpoint, ready, stop), daemon=True)
    router.start()
    if not ready.wait(30):
        raise SystemExit("router did not start")
    publisher = ctx.Process(target=_publisher, daemon=True, args=(
        endpoint, args.mode, args.batch_size, control, done))
    publisher.start()
    cfg = _config(endpoint, args.mode)
    keys = Keys(cfg.run.name)
    session = open_session(cfg, "learner")
    ingest = Ingest(keys, ReplayBuffer(100_000, OBS_DIM, ACT_DIM))
    rates: dict[str, list[float]] = {name: [] for name in PHASES}
    cpu: dict[str, list[float]] = {name: [] for name in PHASES}
    publish_s = bytes_per_batch = 0.0
    try:
        key_id = 0
        for _ in range(args.rounds):
            for name, fresh in PHASES.items():
                phase = _Phase(args.batches)
                if name == "zenav":
                    def on_sample(sample, phase=phase) -> None:
                        payload = sample.payload.to_bytes()
                        ingest.ingest(str(sample.key_expr), payload)
                        phase.arrived(len(payload))
                else:
                    def on_sample(sample, phase=phase) -> None:
                        phase.arrived(len(sample.payload.to_bytes()))
                sub = session.declare_subscriber(keys.transitions(key_id), on_sample)
                control.put(("go", key_id, args.batches, fresh))
                status = done.get(timeout=120)
                if status[0] != "sent" or not phase.finished.wait(60):
                    raise SystemExit(f"{name}: {status}, received {phase.count} of "
                                     f"{args.batches} batches")
                sub.undeclare()
                rates[name].append(phase.transitions_per_s(args.batch_size))
                cpu[name].append(phase.cpu_us_per_batch())
                if name == "bare":
                    publish_s, bytes_per_batch = status[2], phase.nbytes / phase.count
                key_id += 1
    finally:
        control.put(("stop",))
        session.close()
        publisher.join(30)
        stop.set()
        router.join(30)
        for p in (publisher, router):
            if p.is_alive():
                p.kill()
    best = {name: max(r) for name, r in rates.items()}
    totals = ingest.metrics()
    print(json.dumps({
        "bare_transitions_per_s": round(best["bare"]),
        "zenav_ingest_transitions_per_s": round(best["zenav"]),
        "ratio_ingest_to_bare": round(best["zenav"] / best["bare"], 3),
        "bare_preencoded_ceiling_transitions_per_s": round(best["ceiling"]),
        "ratio_ingest_to_preencoded_ceiling": round(best["zenav"] / best["ceiling"], 3),
        "actor_encode_and_put_us_per_batch": round(publish_s / args.batches * 1e6, 1),
        "receiver_cpu_us_per_batch": {k: round(min(v), 1) for k, v in cpu.items()},
        "bytes_per_transition": round(bytes_per_batch / args.batch_size, 1),
        "batch_size": args.batch_size,
        "batches_per_phase": args.batches,
        "rounds": args.rounds,
        "mode": args.mode,
        "transitions_sent": args.rounds * args.batches * args.batch_size,
        "transitions_received": totals["transitions_received"],
        "transitions_rejected": totals["transitions_rejected"],
        "sequence_gaps": totals["sequence_gaps"],
        "rounds_transitions_per_s": {k: [round(x) for x in v] for k, v in rates.items()},
        "ingest": "learner.ingest.Ingest into learner.replay.ReplayBuffer",
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
