"""``zenav actors --count N [--first-id K | --first-id auto]``: N actor processes on this
machine, ids K .. K+N-1.

Actor ids must never collide across machines (the learner accounts per id). Either give
each machine its own range (``--first-id 0``, ``--first-id 100``, ...), or let each
machine derive one with ``--first-id auto``: the block of :data:`AUTO_BLOCK` ids picked
by a hash of this host's name (stable across restarts, so the learner sees a restarted
actor, not a new one), moved to the next candidate block while any id of it is held by
a live actor or claimed by another ``zenav actors`` (liveliness ``alive/actors/<first
id>``, declared as soon as the block is chosen, kept until this command exits).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import signal
import socket
import threading
import time

from actors.process import limit_threads, run_actor
from actors.scenario_reader import load_scenario
from deploy.commands.common import add_role_arguments, role_config
from deploy.runtime.config import set_key
from deploy.runtime.session import (
    ROUTER_WAIT_S,
    AliveWatcher,
    declare_alive,
    open_session,
    stop_on_signals,
)
from deploy.supervisor import Supervisor
from protocol.keys import Keys

log = logging.getLogger("zenav.actors")

AUTO_BLOCK = 1024
"""Ids per machine with ``--first-id auto`` (actors.count is at most 1024)."""
AUTO_BLOCKS = 2 ** 20 - 1  # candidate blocks: ids stay below 2^30
CLAIM_ROLE = "actors"  # liveliness role of a claimed block: alive/actors/<first id>
HISTORY_WAIT_S = 1.0  # time for the liveliness history (live tokens) to arrive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_role_arguments(parser)
    parser.add_argument("--count", type=int, help="actor processes (actors.count)")
    parser.add_argument("--first-id", metavar="K|auto",
                        help="id of the first actor (actors.first_id); give each machine "
                             "its own range, or 'auto' to derive a free block from the "
                             "host name")
    parser.add_argument("--steps", type=int, help="env steps per actor, then stop")


def auto_first_id(hostname: str, count: int, taken: set[int], claimed: set[int]) -> int:
    """The first id of this host's block: the first candidate (hash of ``hostname`` and
    attempt number) with no id in ``taken`` (live actors) and not in ``claimed`` (blocks
    of other ``zenav actors``)."""
    if not 1 <= count <= AUTO_BLOCK:
        raise ValueError(f"--first-id auto: --count must be 1..{AUTO_BLOCK}, got {count}")
    for attempt in range(256):
        digest = hashlib.sha256(f"{hostname}/{attempt}".encode()).digest()
        base = (1 + int.from_bytes(digest[:8], "big") % AUTO_BLOCKS) * AUTO_BLOCK
        if base not in claimed and not any(base + i in taken for i in range(count)):
            return base
    raise RuntimeError("--first-id auto: no free block of actor ids after 256 tries")


def claim_first_id(session, cfg, count: int, hostname: str | None = None):
    """Choose this machine's block (:func:`auto_first_id` against the live tokens) and
    claim it; returns ``(first_id, claim token)`` (keep the token while the actors run)."""
    keys = Keys(cfg.run.name)
    watcher = AliveWatcher(session, keys)
    try:
        time.sleep(HISTORY_WAIT_S)
        members = watcher.members()
    finally:
        watcher.undeclare()
    taken = {i for role, i in members if role == "actor" and isinstance(i, int)}
    claimed = {i for role, i in members if role == CLAIM_ROLE and isinstance(i, int)}
    first = auto_first_id(hostname or socket.gethostname(), count, taken, claimed)
    return first, declare_alive(session, keys, CLAIM_ROLE, first)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = role_config(args)
    if args.count is not None:
        set_key(cfg, "actors.count", args.count, "--count")
    if args.steps is not None and args.steps < 1:
        raise SystemExit("zenav actors: --steps must be positive")
    if args.first_id not in (None, "auto"):
        try:
            first_id = int(args.first_id)
        except ValueError:
            raise SystemExit(f"zenav actors: --first-id must be an integer or 'auto', "
                             f"got {args.first_id!r}") from None
        set_key(cfg, "actors.first_id", first_id, "--first-id")
    load_scenario(cfg.env.world)  # a missing world fails here once, not in every actor
    session = claim = None
    if args.first_id == "auto":
        session = open_session(cfg, "actors", wait_s=ROUTER_WAIT_S)
        cfg.actors.first_id, claim = claim_first_id(session, cfg, cfg.actors.count)
        log.info("--first-id auto: actor ids %d..%d", cfg.actors.first_id,
                 cfg.actors.first_id + cfg.actors.count - 1)
    stop = threading.Event()
    stop_on_signals(stop, (signal.SIGINT, signal.SIGTERM))
    limit_threads(1)
    toml = cfg.to_toml()
    ids = range(cfg.actors.first_id, cfg.actors.first_id + cfg.actors.count)
    failed: list[str] = []
    try:
        with Supervisor() as sup:
            for i in ids:
                sup.add(f"actor-{i}", run_actor, toml, i, args.steps,
                        restart=cfg.actors.restart)
            while not stop.is_set():
                failed += [c.name for c in sup.poll()]
                if all(c.process is None and c.restart_at is None for c in sup.children):
                    break
                time.sleep(0.2)
    finally:
        if claim is not None:
            claim.undeclare()
        if session is not None:
            session.close()
    if failed:
        log.error("actors that failed for good: %s", ", ".join(failed))
    return 1 if failed else 0
