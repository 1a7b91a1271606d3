"""The ``zenav`` command line.

Each sub-command lives in the package of the role it runs and exposes two functions:
``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the chosen
command is imported, so ``zenav --help`` and light commands start fast.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from typing import Any, Sequence

from deploy.errors import EX_CONFIG, config_problem
from deploy.runtime.cli_args import add_config_arguments  # noqa: F401  (re-exported)

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "config": ("deploy.config_cli", "print the default run configuration (every key documented)"),
    "world": ("actors.world_cli", "look at a world: top-down map, camera frame and depth"),
    "up": ("deploy.up", "train on this machine: router, learner, actors, recorder, depth"),
    "router": ("deploy.commands.router", "run the deployment's Zenoh router"),
    "learner": ("deploy.commands.learner", "run the learner (replay buffer + SAC / DDPG)"),
    "actors": ("deploy.commands.actors", "run N actor processes"),
    "record": ("deploy.commands.record", "record a run's Zenoh traffic to MCAP"),
    "replay": ("deploy.commands.replay", "republish an MCAP recording on Zenoh"),
    "inspect": ("deploy.commands.inspect",
                "topics, counts, gaps, episodes and completeness of an MCAP log"),
    "plot": ("deploy.commands.plot", "learning curves from a run's MCAP log"),
    "eval": ("deploy.commands.eval", "drive an evaluation world's destinations with a policy"),
    "depth": ("deploy.commands.depth", "serve depth/infer: camera frames -> pseudo-laser ranges"),
    "depth-train": ("deploy.commands.depth_train",
                    "train the depth network on rendered simulator frames"),
    "depth-eval": ("deploy.commands.depth_eval",
                   "pseudo-laser and depth accuracy on the evaluation worlds"),
    "distill": ("deploy.commands.distill",
                "teach a camera policy to drive like a laser policy (DAgger)"),
    "upgrade-policy": ("deploy.commands.upgrade_policy",
                       "give a zenav-policy/1 file its sensor / action spec"),
    "certs": ("deploy.commands.certs", "make a CA and per-role TLS certificates"),
}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt."""


def _terminate(signum: int, frame: Any) -> None:
    # Further SIGTERMs must not cut short the clean-up this one starts (children
    # stopped, sessions closed, files flushed), so they are ignored from here on.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated()


def _top_help() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {n:<{width}}  {h}" for n, (_, h) in COMMANDS.items())
    return (f"usage: zenav COMMAND [options]\n\ncommands:\n{rows}\n\n"
            "`zenav COMMAND --help` shows a command's options.")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_top_help())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"zenav: unknown command {name!r}\n\n{_top_help()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"zenav {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)

    # A SIGTERM unwinds like Ctrl-C, through every ``finally`` and ``with``: a command
    # that started children (``zenav eval``'s depth service) stops them. Long-running
    # roles (``up``, ``router``, ``actors``, ...) install their own handler over this.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return int(module.run(args) or 0)
    except Terminated:
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        return 130
    except ConnectionError as exc:  # open_session: no router answered, a port in use
        print(f"zenav {name}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:
        problem = config_problem(exc)
        if problem is None:
            raise  # a bug: its traceback
        print(f"zenav {name}: configuration error: {problem}", file=sys.stderr)
        return EX_CONFIG
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
