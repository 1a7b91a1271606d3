"""``zenav record``: record a run's Zenoh traffic to MCAP until Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from protocol.mcap_log.cli_common import (
    add_config_arguments, add_zenoh_arguments, config_from_args,
)
from protocol.mcap_log.recorder import Recorder
from protocol.session import open_session


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="FILE", help="MCAP file to write (default: "
                        "recorder.path, else RUN_DIR/run.mcap)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--progress-every", type=float, default=10.0, metavar="S",
                        help="print counts this often (0 = never)")
    add_zenoh_arguments(parser)
    add_config_arguments(parser)


def out_path(cfg_path: str, run_dir: str, out: str | None) -> Path:
    """``--out``, else ``recorder.path``, else ``RUN_DIR/run.mcap``."""
    return Path(out or cfg_path or Path(run_dir) / "run.mcap")


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    path = out_path(cfg.recorder.path, cfg.run.run_dir, args.out)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(cfg, "recorder", args.listen or None)
    recorder = Recorder(cfg, path, session=session).start()
    print(f"zenav record: zenav/{cfg.run.name}/** -> {path} (Ctrl-C to stop)", flush=True)
    t0 = time.monotonic()
    next_progress = t0 + args.progress_every if args.progress_every > 0 else float("inf")
    try:
        while not stop.wait(0.2):
            now = time.monotonic()
            if args.duration is not None and now - t0 >= args.duration:
                break
            if now >= next_progress:
                next_progress = now + args.progress_every
                print(f"  {now - t0:7.1f} s  {recorder.stats.received} received, "
                      f"{recorder.stats.total_messages} written", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        stats = recorder.stop()
        session.close()
        signal.signal(signal.SIGTERM, previous)
    w = stats.write
    elapsed = time.monotonic() - t0
    print(f"zenav record: {path}: {stats.received} samples received in {elapsed:.1f} s, "
          f"{w.total_messages} messages on {len(w.messages)} channels, "
          f"{w.file_bytes / 1e6:.2f} MB; {stats.invalid} undecodable, {stats.errors} errors")
    for topic in sorted(w.messages):
        print(f"  {topic}: {w.messages[topic]}")
    return 0 if stats.errors == 0 else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="zenav record")
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
