"""``zenav actors --count N [--first-id K]``: N actor processes on this machine."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time

from deploy.commands.common import add_role_arguments, role_config

log = logging.getLogger("zenav.actors")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_role_arguments(parser)
    parser.add_argument("--count", type=int, help="actor processes (actors.count)")
    parser.add_argument("--first-id", type=int,
                        help="id of the first actor (actors.first_id); give each machine "
                             "its own range so ids never collide")
    parser.add_argument("--steps", type=int, help="env steps per actor, then stop")


def run(args: argparse.Namespace) -> int:
    from actors.process import limit_threads, run_actor
    from deploy.supervisor import Supervisor

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = role_config(args)
    if args.count is not None:
        cfg.actors.count = args.count
    if args.first_id is not None:
        cfg.actors.first_id = args.first_id
    if cfg.actors.count < 1:
        raise SystemExit("zenav actors: --count must be at least 1")
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    limit_threads(1)
    toml = cfg.to_toml()
    ids = range(cfg.actors.first_id, cfg.actors.first_id + cfg.actors.count)
    with Supervisor() as sup:
        for i in ids:
            sup.add(f"actor-{i}", run_actor, toml, i, args.steps, restart=cfg.actors.restart)
        while not stop.is_set():
            sup.poll()
            if all(c.process is None for c in sup.children):
                break
            time.sleep(0.2)
    return 0
