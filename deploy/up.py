"""``zenav up``: a whole training on this machine.

Checks what it can before it starts anything (the world file, the Zenoh configuration
file), then starts a Zenoh router in this process (loopback, multicast scouting off),
spawns the learner, the recorder, the depth service (camera mode) and ``actors.count``
actors; shows live progress; stops once every actor has done its share of ``--steps``
env steps (counted by each actor process itself: a metrics message cannot end the run,
see :mod:`deploy.run_totals`), on Ctrl-C or SIGTERM, or when a role fails for good (a
role that exits with a configuration error is not restarted); shuts the roles down in the
order that loses nothing (actors flush, then the learner drains and checkpoints, then the
recorder closes its file); writes ``summary.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from actors.process import limit_threads, run_actor
from actors.scenario_reader import load_scenario
from deploy.errors import EX_CONFIG
from deploy.progress import ProgressDisplay
from deploy.run_totals import RunTotals
from deploy.runtime.cli_args import add_config_arguments
from deploy.runtime.config import RunConfig, load_config
from deploy.runtime.session import (
    AliveWatcher,
    free_tcp_endpoint,
    open_session,
    start_router,
    stop_on_signals,
    zenoh_config,
)
from deploy.supervisor import Supervisor
from depth_service.service import run_depth_service
from learner.checkpoint import CheckpointError, checkpoint_counters, latest_checkpoint
from learner.ingest import Ingest
from learner.process import run_learner
from protocol.keys import Keys
from protocol.messages import ProtocolError, decode_episode, decode_metrics
from recorder.reader import load_transitions
from recorder.recorder import run_recorder

log = logging.getLogger("zenav.up")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--steps", type=int, default=None,
                        help="stop after this many env steps in total (default: until Ctrl-C)")
    parser.add_argument("--actors", type=int, default=None, help="actor processes (actors.count)")
    parser.add_argument("--obs", choices=("laser", "camera"), help="env.obs")
    parser.add_argument("--algo", choices=("sac", "ddpg"), help="learner.algo")
    parser.add_argument("--world", help="env.world: env1, env2, eval1, eval2 or a scenario file")
    parser.add_argument("--run-dir", help="run.run_dir: checkpoints, run.mcap, summary.json")
    parser.add_argument("--json", metavar="FILE", help="also write the summary here")
    parser.add_argument("--no-record", action="store_true", help="recorder.enabled = false")
    parser.add_argument("--quiet", action="store_true", help="no live display")


def flag_overrides(args: argparse.Namespace) -> list[str]:
    """The ``--set`` equivalents of the convenience flags (flags win over --set)."""
    # --obs camera means the paper's proposal: ranges from the depth service (a
    # --set camera.depth_backend=oracle still wins, coming later).
    out = ["camera.depth_backend=service"] if args.obs == "camera" else []
    out += list(args.overrides)
    for flag, key in (("actors", "actors.count"), ("obs", "env.obs"),
                      ("algo", "learner.algo"), ("world", "env.world"),
                      ("run_dir", "run.run_dir")):
        value = getattr(args, flag)
        if value is not None:
            out.append(f"{key}={json.dumps(value)}")
    if args.no_record:
        out.append("recorder.enabled=false")
    return out


def _listen(totals: RunTotals, session, cfg: RunConfig) -> list:
    keys = Keys(cfg.run.name)

    def decoded(decode: Callable[[bytes], Any], handle: Callable[[Any], None]):
        """A callback that hands each valid message on and counts a malformed one."""
        def callback(sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
            except ProtocolError as exc:
                totals.ignore("malformed", str(sample.key_expr), str(exc))
                return
            handle(msg)
        return callback

    on_metrics = decoded(decode_metrics, lambda m: totals.on_metrics(m.component, m.values))
    on_episode = decoded(decode_episode, totals.on_episode)

    return [session.declare_subscriber(keys.metrics_all, on_metrics),
            session.declare_subscriber(keys.episodes_all, on_episode)]


def child_config(cfg: RunConfig, endpoint: str) -> RunConfig:
    """The children's configuration: clients of the in-process router."""
    child = copy.deepcopy(cfg)
    child.zenoh.mode = "client"
    child.zenoh.connect = [endpoint]
    return child


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = load_config(args.config, flag_overrides(args))
    if args.steps is not None and args.steps < 1:
        raise SystemExit("zenav up: --steps must be positive")
    return launch(cfg, steps=args.steps, json_path=args.json, quiet=args.quiet)


def check_before_start(cfg: RunConfig) -> None:
    """What would make every role fail at once, checked before anything starts: the
    world (a built-in or a readable scenario file: ScenarioError) and the Zenoh
    configuration file (ConfigError)."""
    load_scenario(cfg.env.world)
    zenoh_config(cfg, "launcher")


def launch(cfg: RunConfig, steps: int | None = None, json_path: str | None = None,
           quiet: bool = False) -> int:
    """Run the whole system until ``steps`` env steps (or a signal); 0 on success."""
    check_before_start(cfg)
    run_dir = Path(cfg.run.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    kept = keep_previous_leg(run_dir, _mcap_path(cfg) if cfg.recorder.enabled else None)
    if kept:
        log.info("%s holds an earlier run (its learner resumes from the newest checkpoint): "
                 "kept its files as %s", run_dir, ", ".join(p.name for p in kept))
    (run_dir / "config.toml").write_text(cfg.to_toml())
    resumed = resumed_accounting(run_dir)
    endpoint = (cfg.zenoh.listen or [free_tcp_endpoint()])[0]
    child = child_config(cfg, endpoint)
    toml = child.to_toml()

    stop = threading.Event()
    previous = stop_on_signals(stop, (signal.SIGINT, signal.SIGTERM))
    limit_threads(1)  # inherited by the spawned children
    router = start_router([endpoint], cfg)
    monitor = open_session(child, "launcher")
    sup = Supervisor()
    count = cfg.actors.count
    per_actor = math.ceil(steps / count) if steps else None
    actor_ids = [cfg.actors.first_id + i for i in range(count)]
    actor_names = [f"actor-{i}" for i in actor_ids]
    totals = RunTotals(frozenset(actor_ids), per_actor, lambda name: _starts(sup, name))
    subs = _listen(totals, monitor, cfg)
    started = time.monotonic()
    failure: str | None = None
    try:
        # A learner that dies is restarted: it resumes from its newest checkpoint.
        sup.add("learner", run_learner, toml, str(run_dir), False, load_transitions,
                restart=True)
        if cfg.recorder.enabled:
            sup.add("recorder", run_recorder, toml, str(_mcap_path(cfg)))
        if cfg.env.obs == "camera" and cfg.camera.depth_backend == "service":
            sup.add("depth", run_depth_service, toml)
        # Actors publish only once the learner (and recorder) listen: nothing is lost.
        _wait_for_roles(monitor, cfg, sup, [n for n in ("learner", "recorder", "depth")
                                            if any(c.name == n for c in sup.children)])
        for ident, name in zip(actor_ids, actor_names):
            # A restarted actor does what is left of its share (its earlier processes'
            # checked metrics say how much they did).
            remaining = None if per_actor is None else (
                lambda ident=ident: (toml, ident, max(0, per_actor - totals.done_by(ident))))
            sup.add(name, run_actor, toml, ident, per_actor, restart=cfg.actors.restart,
                    restart_args=remaining)
        display = ProgressDisplay(totals, steps, quiet=quiet)
        failed: set[str] = set()
        with display:
            while not stop.is_set():
                dead = sup.poll()
                failed |= {c.name for c in dead}
                misconfigured = [c.name for c in dead if c.exit_codes[-1] == EX_CONFIG]
                if misconfigured:
                    failure = (f"{misconfigured[0]} cannot start: configuration error (see "
                               f"its message above); stopping the run")
                    break
                if any(c.name == "learner" for c in dead):
                    code = sup.child("learner").exit_codes[-1]
                    failure = f"the learner died (exit code {code}); stopping the run"
                    break
                if any(c.name not in actor_names for c in dead):
                    failure = f"{dead[0].name} died; stopping the run"
                    break
                # Each actor stops itself after its share: the run ends by their own
                # counts, never by what metrics messages claim.
                if all(_finished(c) or c.name in failed for c in sup.children
                       if c.name in actor_names):
                    if failed:
                        failure = f"{', '.join(sorted(failed))} failed for good"
                    break
                display.update()
                time.sleep(0.2)
            display.update()
    except RuntimeError as exc:  # a role failed to start
        failure = str(exc)
    finally:
        if failure:
            log.error(failure)
        # Order matters: actors flush their last batch, then the learner drains it.
        sup.stop(actor_names, grace_s=45.0)  # they wait for the learner's receipt
        sup.stop(["depth"])
        sup.stop(["learner"], grace_s=60.0)
        sup.stop(["recorder"])
        sup.stop()
        for sub in subs:
            sub.undeclare()
        monitor.close()
        router.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    summary = make_summary(cfg, totals, run_dir, time.monotonic() - started, sup, resumed)
    summary["failure"] = failure
    text = json.dumps(summary, indent=2)
    (run_dir / "summary.json").write_text(text)
    if json_path:
        Path(json_path).write_text(text)
    log.info("run finished: %d env steps, %d updates, %d lost, summary in %s",
             summary["env_steps"], summary["updates"], summary["transitions_lost"],
             run_dir / "summary.json")
    if not failure:
        inspect = f"  |  zenav inspect {_mcap_path(cfg)}" if cfg.recorder.enabled else ""
        log.info("next: zenav eval --policy %s --world eval1 --plot eval1.png  |  "
                 "zenav plot %s --out curve.png%s", run_dir, run_dir, inspect)
    return 1 if failure else 0


def _wait_for_roles(session, cfg: RunConfig, sup: Supervisor, roles: list[str],
                    timeout_s: float = 120.0) -> None:
    """Block until every role in ``roles`` holds its liveliness token; a child that
    dies meanwhile or a time-out raises RuntimeError naming it."""
    watcher = AliveWatcher(session, Keys(cfg.run.name))
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            up = {role for role, _ in watcher.members()}
            missing = [r for r in roles if r not in up]
            if not missing:
                return
            dead = sup.poll()
            if dead and dead[0].exit_codes[-1] == EX_CONFIG:
                raise RuntimeError(f"{dead[0].name} cannot start: configuration error (see "
                                   f"its message above)")
            if dead:
                raise RuntimeError(f"{dead[0].name} exited with code "
                                   f"{dead[0].exit_codes[-1]} while starting")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{', '.join(missing)} did not come up within "
                                   f"{timeout_s:.0f} s")
            time.sleep(0.05)
    finally:
        watcher.undeclare()


def _finished(child) -> bool:
    return child.process is None and bool(child.exit_codes) and child.exit_codes[-1] == 0


def _starts(sup: Supervisor, name: str) -> dict[int, float]:
    """``{pid: start time}`` of child ``name``'s processes (empty before it starts)."""
    try:
        return sup.child(name).starts
    except KeyError:
        return {}


LEG_FILES = ("summary.json", "config.toml", "learner.json")
"""Files of one ``zenav up`` in its run folder (plus the recording)."""


def keep_previous_leg(run_dir: Path, mcap: Path | None) -> list[Path]:
    """Rename the files an earlier ``zenav up`` left in ``run_dir`` (a resumed
    training) with that leg's number, ``summary-1.json``, ``run-1.mcap``, ... (the
    first number free for all of them), so that this run does not overwrite them;
    returns the new paths (empty for a fresh folder). The checkpoints stay: the learner
    resumes from them."""
    old = [run_dir / name for name in LEG_FILES] + ([mcap] if mcap is not None else [])
    old = [p for p in old if p.exists()]
    if not old:
        return []
    leg = 1
    while any(p.with_name(f"{p.stem}-{leg}{p.suffix}").exists() for p in old):
        leg += 1
    kept = [p.with_name(f"{p.stem}-{leg}{p.suffix}") for p in old]
    for src, dst in zip(old, kept):
        src.rename(dst)
    return kept


def resumed_accounting(run_dir: Path) -> dict[str, int]:
    """The learner's accounting in the checkpoint this run resumes from (its counters
    go on from there), so that the summary counts this run alone; empty for a fresh run
    or an unreadable checkpoint (which the learner then reports when it fails on it)."""
    path = latest_checkpoint(run_dir)
    if path is None:
        return {}
    try:
        counters = checkpoint_counters(path)
    except CheckpointError:
        return {}
    return {**Ingest.totals_of(counters), "updates": counters["updates"],
            "weight_versions": int(counters.get("broadcasts", 0))}


def _mcap_path(cfg: RunConfig) -> Path:
    return Path(cfg.recorder.path) if cfg.recorder.path else Path(cfg.run.run_dir) / "run.mcap"


def make_summary(cfg: RunConfig, totals: RunTotals, run_dir: Path, wall_s: float,
                 sup: Supervisor, resumed: dict[str, int] | None = None) -> dict[str, Any]:
    """``summary.json``: counts from the actors' final metrics and the learner's report.

    Counts are this run's: a resumed learner's counters go on from its checkpoint
    (``resumed``, :func:`resumed_accounting`), which is taken off; ``updates`` stays the
    policy's total (``resumed_updates`` of them before this run)."""
    learner_file = run_dir / "learner.json"
    learner = json.loads(learner_file.read_text()) if learner_file.exists() else totals.learner
    resumed = resumed or {}

    def learner_count(key: str) -> int:
        """This run's part of a learner counter (0 when the learner never reported it)."""
        return int(learner[key]) - int(resumed.get(key, 0)) if key in learner else 0

    sent = totals.total("transitions_sent")
    received = learner_count("transitions_received")
    env_steps = totals.total("env_steps")
    updates = int(learner.get("updates", 0))
    run_updates = learner_count("updates")
    with totals.lock:
        per_actor = {str(i): {k: v.get(k, 0) for k in (
            "env_steps", "transitions_sent", "weights_received", "policy_version",
            "env_steps_per_s", "throttled_s")} for i, v in sorted(totals.actors.items())}
    return {
        "run": cfg.run.name, "run_dir": str(run_dir), "obs": cfg.env.obs,
        "algo": cfg.learner.algo, "world": cfg.env.world, "actors": cfg.actors.count,
        "env_steps": env_steps, "updates": updates,
        "resumed_updates": int(resumed.get("updates", 0)),
        "transitions_sent": sent, "transitions_received": received,
        "transitions_lost": max(0, sent - received),
        "transitions_rejected": learner_count("transitions_rejected"),
        "sequence_gaps": learner_count("sequence_gaps"),
        "weight_versions": learner_count("weight_versions"),
        "episodes": totals.total("episodes"), "goals_reached": totals.total("goals_reached"),
        "collisions": totals.total("collisions"),
        "wall_s": wall_s, "env_steps_per_s": env_steps / wall_s if wall_s else 0.0,
        "updates_per_s": run_updates / wall_s if wall_s else 0.0,
        # Sum of the actors' own rates (acting time only, no start-up): the throughput
        # of the running system, comparable across actor counts.
        "acting_env_steps_per_s": sum(a["env_steps_per_s"] for a in per_actor.values()),
        "learner_updates_per_s": float(learner.get("updates_per_s_mean", 0.0)),
        # The rate limiter: the most and the mean updates the (last) learner owed, against
        # learner.max_behind; the actors' time held by it.
        "max_behind": cfg.learner.max_behind,
        "owed_updates_max": int(learner.get("owed_updates_max", 0)),
        "owed_updates_mean": round(float(learner.get("owed_updates_mean", 0.0)), 1),
        "actors_throttled_s": round(sum(float(a["throttled_s"])
                                        for a in per_actor.values()), 1),
        "actor_restarts": sum(c.restarts for c in sup.children
                              if c.name.startswith("actor-")),
        "learner_restarts": sum(c.restarts for c in sup.children if c.name == "learner"),
        "per_actor": per_actor, "checkpoint": learner.get("checkpoint"),
        # Metrics and episodes messages that failed the checks of deploy.run_totals
        # (forged or malformed), by reason; they count nowhere above.
        "metrics_ignored": totals.ignored_counts(),
    }
