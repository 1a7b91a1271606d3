"""``zenav replay FILE.mcap``: republish a recording on Zenoh (a learner listening
trains from it)."""

from __future__ import annotations

import argparse
import signal
import threading

from deploy.commands.common import (
    add_config_arguments, add_zenoh_arguments, config_from_args, damage_exit_code,
)
from recorder.replay import replay
from deploy.runtime.session import open_session, stop_on_signals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="recording to replay")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, metavar="FACTOR",
                       help="speed factor over the recorded timing (default 1 = as recorded)")
    speed.add_argument("--max", action="store_true", help="as fast as possible")
    parser.add_argument("--topic", action="append", default=[], metavar="GLOB",
                        help="only topics matching this glob, on the full key or the part "
                             "after zenav/<run>/ (e.g. 'transitions/*'; repeatable)")
    parser.add_argument("--run", metavar="NAME", dest="run_name",
                        help="republish under zenav/NAME/ instead of the recorded run name")
    parser.add_argument("--wait", type=float, default=5.0, metavar="S",
                        help="wait up to S seconds for a transitions subscriber before "
                             "starting (default 5)")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 if the file is damaged (default: only if nothing "
                             "could be read)")
    add_zenoh_arguments(parser)
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if not args.max and not args.rate > 0:
        raise SystemExit(f"zenav replay: --rate must be > 0, got {args.rate}")
    stop = threading.Event()
    previous = stop_on_signals(stop, (signal.SIGTERM,))
    session = open_session(cfg, "replay", args.listen or None)
    try:
        report = replay(args.file, cfg, None if args.max else args.rate, args.topic or None,
                        args.run_name, session=session, wait_subscriber_s=args.wait, stop=stop)
    except KeyboardInterrupt:
        return 130
    finally:
        session.close()
        signal.signal(signal.SIGTERM, previous[signal.SIGTERM])
    print(report.read.describe())
    if report.subscriber_matched is False:
        print(f"zenav replay: warning: no transitions subscriber matched within {args.wait} s;"
              f" transitions published before one appeared reached nobody")
    print(f"zenav replay: published {report.total_published} messages on "
          f"{len(report.published)} keys in {report.elapsed_s:.2f} s "
          f"({report.messages_per_s:.0f} msg/s); {report.filtered} left out by --topic")
    for key in sorted(report.published):
        print(f"  {key}: {report.published[key]}")
    return damage_exit_code(report.read, args.strict)
