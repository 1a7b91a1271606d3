"""``zenav plot RUN_DIR_or_FILE.mcap --out FILE.png``: learning curves from a log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from recorder.plot import plot, resolve_log


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="RUN_DIR_or_FILE.mcap",
                        help="a run directory (its run.mcap) or an MCAP file")
    parser.add_argument("--out", metavar="FILE.png",
                        help="image to write (default: curves.png next to the log)")
    parser.add_argument("--window", type=int, default=20, metavar="N",
                        help="episodes in each rolling mean (default 20)")


def run(args: argparse.Namespace) -> int:
    if args.window < 1:
        raise SystemExit(f"zenav plot: --window must be >= 1, got {args.window}")
    try:
        log = resolve_log(args.path)
        out = Path(args.out) if args.out else log.with_name("curves.png")
        titles = plot(log, out, args.window)
    except (FileNotFoundError, ValueError) as exc:
        print(f"zenav plot: {exc}", file=sys.stderr)
        return 1
    print(f"zenav plot: {out}: {', '.join(titles)}")
    return 0
