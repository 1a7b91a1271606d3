"""A flood on the learner's data key (issue 26, item 5), on real Zenoh over loopback: the
learner's ``transitions/*`` subscriber must neither stall its session's receive thread
(what else comes over that link keeps arriving) nor lose a batch of an actor that
holds a liveliness token. ``bench/soak.py --flood`` measures the same on ``zenav up``."""

from __future__ import annotations

import itertools
import random
import threading
import time

import deploy.runtime.session as session_module
from deploy.runtime.config import load_config
from deploy.runtime.session import (
    declare_alive,
    declare_publisher,
    open_session,
    transitions_publisher,
    transitions_subscriber,
    wait_for,
    wait_matching,
)
from protocol.keys import Keys

KEYS = Keys("hostile-flood")


def test_a_flood_of_unannounced_batches_neither_stalls_the_link_nor_costs_a_real_batch(
        router, monkeypatch):
    monkeypatch.setattr(session_module, "UNANNOUNCED_BATCHES", 1000)  # 6,000 will come
    cfg = load_config(None, ["zenoh.mode=client", f'zenoh.connect=["{router}"]',
                             "run.name=hostile-flood"])
    learner, actor, flooder = (open_session(cfg, r) for r in ("learner", "actor", "flood"))
    got: dict[str, int] = {}
    probes: list[float] = []
    done = threading.Event()
    try:
        sub = transitions_subscriber(learner, KEYS, 8)
        probe_sub = learner.declare_subscriber(KEYS.receipts,
                                               lambda s: probes.append(time.monotonic()))
        token = declare_alive(actor, KEYS, "actor", 5)
        assert wait_for(lambda: sub._watcher.is_alive("actor", 5), 10)
        pub = transitions_publisher(actor, KEYS, 5)
        probe = declare_publisher(actor, KEYS.receipts, "receipts")
        assert wait_matching(pub, 10) and wait_matching(probe, 10)

        def slow_learner() -> None:  # 50 batches/s: a learner busy with its updates
            while not done.is_set():
                sample = sub.try_recv()
                if sample is not None:
                    key = str(sample.key_expr).rsplit("/", 1)[-1]
                    got[key] = got.get(key, 0) + 1
                time.sleep(0.02)

        drainer = threading.Thread(target=slow_learner, daemon=True)
        drainer.start()

        def real_actor() -> None:  # its batches and a probe on the same link
            for _ in range(40):
                pub.put(b"real batch")
                probe.put(b"probe")
                time.sleep(0.05)

        acting = threading.Thread(target=real_actor)
        acting.start()
        flood_pub = flooder.declare_publisher(KEYS.transitions(77))  # Zenoh's default QoS
        junk = random.Random(0).randbytes(1000)
        t0 = time.monotonic()
        for i in range(6000):  # 6,000 puts in 2 s: far more than the learner drains
            flood_pub.put(junk)
            ahead = t0 + (i + 1) * 2.0 / 6000 - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        acting.join()
        # The real batches go first: all in by the end of the flood, junk still queued.
        assert wait_for(lambda: got.get("5", 0) == 40, 2.0), got
        t1 = time.monotonic()
        arrivals = [t0, *(t for t in probes if t0 <= t <= t1), t1]
        longest = max(b - a for a, b in itertools.pairwise(arrivals))
        # The probe came every 0.05 s over the learner's link all along.
        assert longest < 1.0, f"the link stalled for {longest:.2f} s"
        assert got["5"] == 40  # every real batch, none lost
        # The flood is held up to its bound (1,000 here), the rest dropped and counted.
        assert len(sub._unannounced) <= 1000 and sub.dropped > 0, sub.dropped
        assert got.get("77", 0) + len(sub._unannounced) + sub.dropped <= 6000
        token.undeclare()
        probe_sub.undeclare()
    finally:
        done.set()
        sub.undeclare()
        for s in (flooder, actor, learner):
            s.close()
