"""``zenav record``: record a run's Zenoh traffic to MCAP until Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from deploy.commands.common import (
    add_config_arguments, add_zenoh_arguments, config_from_args,
)
from recorder.recorder import RecordStats, record_until_stopped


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


def _progress(elapsed_s: float, stats: RecordStats) -> None:
    print(f"  {elapsed_s:7.1f} s  {stats.received} received, {stats.total_messages} "
          f"written, {stats.duplicates} duplicates", flush=True)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    path = out_path(cfg.recorder.path, cfg.run.run_dir, args.out)
    print(f"zenav record: zenav/{cfg.run.name}/** -> {path} (Ctrl-C to stop)", flush=True)
    t0 = time.monotonic()
    every = args.progress_every
    stats = record_until_stopped(cfg, path, args.listen or None, args.duration,
                                 _progress if every > 0 else None, every or 1.0)
    w = stats.write
    print(f"zenav record: {path}: {stats.received} samples received in "
          f"{time.monotonic() - t0:.1f} s, {w.total_messages} messages on "
          f"{len(w.messages)} channels, {w.file_bytes / 1e6:.2f} MB; {stats.invalid} "
          f"undecodable, {stats.duplicates} duplicate batches (resent, not written), "
          f"{stats.errors} errors")
    for topic in sorted(w.messages):
        print(f"  {topic}: {w.messages[topic]}")
    return 0 if stats.errors == 0 else 1


if __name__ == "__main__":  # python -m deploy.commands.record (tests, bench)
    parser = argparse.ArgumentParser(prog="zenav record")
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
