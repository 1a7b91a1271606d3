"""``zenav inspect FILE.mcap``: topics, counts, time range, rates, per-actor
transitions and episodes, and whether the file is complete."""

from __future__ import annotations

import argparse
import json
import sys

from deploy.commands.common import damage_exit_code
from recorder.inspection import format_text, inspect_log


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="recording to inspect")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 if the file is damaged (default: only if nothing "
                             "could be read)")


def run(args: argparse.Namespace) -> int:
    try:
        ins = inspect_log(args.file)
    except FileNotFoundError as exc:
        print(f"zenav inspect: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(ins.to_json(), indent=1) if args.json else format_text(ins))
    return damage_exit_code(ins.read, args.strict)
