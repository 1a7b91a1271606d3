"""``zenav router``: the deployment's Zenoh router, e.g. ``--listen tcp/0.0.0.0:7447``."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from deploy.commands.common import add_role_arguments, role_config

log = logging.getLogger("zenav.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_role_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from protocol.session import DEFAULT_ROUTER_ENDPOINT, start_router

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = role_config(args)
    listen = cfg.zenoh.listen or [DEFAULT_ROUTER_ENDPOINT]
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    router = start_router(listen, cfg)
    log.info("router %s listening on %s (Ctrl-C to stop)", router.info.zid(), ", ".join(listen))
    try:
        stop.wait()
    finally:
        router.close()
    return 0
