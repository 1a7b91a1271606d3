"""``zenav router``: the deployment's Zenoh router, e.g. ``--listen tcp/0.0.0.0:7447``.

With ``--set zenoh.config_file=ROUTER.json5`` (see ``deploy/tls/router.json5``) it
listens where that file says (unless ``--listen`` is given) and applies its TLS and
access-control settings."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading

from deploy.commands.common import add_role_arguments, role_config
from deploy.runtime.session import start_router, stop_on_signals, zenoh_config

log = logging.getLogger("zenav.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_role_arguments(parser)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = role_config(args)
    listen = cfg.zenoh.listen or None  # None: the config file's, else loopback
    conf = zenoh_config(cfg, "router", listen)
    endpoints = json.loads(conf.get_json("listen/endpoints"))
    acl = json.loads(conf.get_json("access_control/enabled"))
    stop = threading.Event()
    stop_on_signals(stop, (signal.SIGINT, signal.SIGTERM))
    router = start_router(listen, cfg)
    log.info("router %s listening on %s, access control %s (Ctrl-C to stop)",
             router.info.zid(), ", ".join(endpoints), "on" if acl else "off")
    try:
        stop.wait()
    finally:
        router.close()
    return 0
