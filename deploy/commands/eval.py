"""``zenav eval``: drive an evaluation world's 6 destinations with a trained policy.

    zenav eval --policy laser-env2 --world eval1 --runs 5 --json eval.json --plot eval.png

The policy is driven with the sensor and action mapping its file records (its spec:
``env.obs``, ``env.n_beams``, ``laser.*``, ``camera.*``, ``robot.v_min`` / ``v_max`` /
``w_max`` / ``control_dt_s``; ``deploy.runtime.policy_spec``), except keys the user sets
with ``--set`` (or ``--obs``). A ``zenav-policy/1`` file has no spec: it is read from the
``config.toml`` of the run folder it lies in, else the command says how to upgrade it.

In camera mode the pseudo-laser comes from the real depth service: this command starts
a loopback router and the service (``zenav depth``) for the evaluation, as ``zenav up``
does, unless ``--depth oracle`` asks for the ground-truth depth row instead.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path
from typing import TYPE_CHECKING

from actors.depth_client import DepthServiceClient
from actors.evaluate import eval_config, evaluate, plot_runs, resolve_policy
from deploy.runtime.cli_args import add_config_arguments
from deploy.runtime.config import keys_set, load_config
from deploy.runtime.policy_spec import (
    apply_policy_spec,
    spec_from_config,
    training_config,
)
from deploy.runtime.session import free_tcp_endpoint, open_session, start_router
from deploy.supervisor import Supervisor
from deploy.up import _wait_for_roles
from depth_service.service import run_depth_service
from learner.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    policy_from_checkpoint,
)
from protocol.policy import ExportedPolicy, PolicyError

if TYPE_CHECKING:
    from protocol.policy import ExportedPolicy


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True,
                        help="policy file (.npz), shipped name (laser-env2, camera-env2, ...), "
                        "checkpoint (.pt) or run folder")
    parser.add_argument("--world", default="eval1",
                        help="eval1, eval2, a scenario file, or validation routes in new "
                        "random layouts: rooms (training-like) or offices (built like eval1/2)")
    parser.add_argument("--runs", type=int, default=5, help="runs (seeds seed..seed+runs-1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first run")
    parser.add_argument("--obs", choices=("laser", "camera"),
                        help="observation source (default: the policy's; its other sensor "
                        "and action settings come from the policy file too unless --set)")
    parser.add_argument("--depth", choices=("service", "oracle", "raycast"), default="service",
                        help="camera mode: the depth network service, ground-truth depth, "
                             "or its ranges cast as rays (fast, no image)")
    parser.add_argument("--json", metavar="FILE", help="write the report here")
    parser.add_argument("--plot", metavar="FILE.png", help="draw the runs' paths here")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    policy, path = load_policy(args.policy)
    cfg = eval_config(load_config(args.config, args.overrides))
    changed = apply_policy_spec(cfg, policy,
                                keys_set(args.overrides) | ({"env.obs"} if args.obs else set()))
    if args.obs:
        cfg.env.obs = args.obs
    shown = {k: v for k, v in changed.items() if k != "env.obs"}
    if shown:
        print("the policy's spec: " + ", ".join(f"{k} = {v}" for k, v in shown.items()))
    cfg.camera.depth_backend = args.depth
    print(f"policy: {policy.lineage}")
    print(f"evaluating {path.name} ({policy.algo}, version {policy.version}) on "
          f"{args.world}, {cfg.env.obs} observations, {args.runs} runs", flush=True)
    if cfg.env.obs == "camera" and args.depth == "service":
        result, runs = _with_depth_service(cfg, policy, args)
    else:
        result, runs = evaluate(policy, args.world, args.runs, cfg, seed=args.seed,
                                progress=True)
    result["policy"] = str(args.policy)
    text = json.dumps(result, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    if args.plot:
        plot_runs(runs, args.world, args.plot,
                  title=f"{args.policy} on {args.world} ({cfg.env.obs})")
    print(f"finished {result['finished_destinations_mean']:.2f} destinations on average, "
          f"{result['all_finished_runs']}/{result['n_runs']} runs all done; return "
          f"{result['final_return_mean']:.1f}, {result['travel_time_s_mean']:.1f} s, "
          f"{result['travel_distance_m_mean']:.2f} m"
          + (f" (shortest route {result['shortest_route_m']:.2f} m)"
             if result.get("shortest_route_m") else ""))
    return 0


def load_policy(spec: str) -> tuple[ExportedPolicy, Path]:
    """(policy with its spec, path) from a policy file, a shipped name, a checkpoint
    (``.pt``: the spec of its stored configuration) or a run folder (the newer of its
    ``policy.npz`` and its newest checkpoint); SystemExit with the reason otherwise."""
    path = Path(spec)
    if path.is_dir():
        # the newer of the two: a resumed run still training has the policy.npz of its
        # last leg and newer checkpoints
        exported, ckpt = path / "policy.npz", latest_checkpoint(path)
        candidates = [c for c in (exported, ckpt) if c is not None and c.exists()]
        if not candidates:
            raise SystemExit(f"zenav eval: {spec}: a folder without policy.npz or "
                             "checkpoints/ckpt-*.pt")
        path = max(candidates, key=lambda c: c.stat().st_mtime)
    if path.suffix == ".pt":
        try:
            policy, _ = policy_from_checkpoint(path)
        except CheckpointError as exc:
            raise SystemExit(f"zenav eval: {exc}") from None
        return policy, path
    try:
        path = resolve_policy(path)
        policy = ExportedPolicy.load(path)
    except PolicyError as exc:
        raise SystemExit(f"zenav eval: {exc}") from None
    return (policy if policy.observation is not None else _spec_from_run(policy, path)), path


def _spec_from_run(policy: ExportedPolicy, path: Path) -> ExportedPolicy:
    """A ``zenav-policy/1`` file's spec, from the ``config.toml`` of the run folder it
    lies in (``zenav up`` and ``zenav distill`` write one beside their policies)."""
    run_config = path.parent / "config.toml"
    if not run_config.exists():
        raise SystemExit(
            f"zenav eval: {path} is a zenav-policy/1 file, which does not record the sensor "
            "and action mapping it was trained with, and there is no config.toml beside it. "
            f"Write a zenav-policy/2 copy from its training run's configuration: zenav "
            f"upgrade-policy {path} --config RUN_DIR/config.toml --out NEW.npz (or name the "
            "keys it was trained with: --set laser.rays_per_beam=5 ...)")
    return policy.with_spec(*spec_from_config(training_config(run_config)),
                            lineage=f"{policy.algo.upper()}, a zenav-policy/1 file (spec "
                                    f"from {run_config.name} beside it)")


def _with_depth_service(cfg, policy, args):
    """Evaluate in camera mode with the depth service running in a child process."""
    endpoint = free_tcp_endpoint()
    child = copy.deepcopy(cfg)
    child.zenoh.mode, child.zenoh.connect = "client", [endpoint]
    router = start_router([endpoint], cfg)
    session = open_session(child, "eval")
    try:
        with Supervisor() as sup:
            sup.add("depth", run_depth_service, child.to_toml())
            _wait_for_roles(session, child, sup, ["depth"])
            backend = DepthServiceClient(session, child, 0)
            return evaluate(policy, args.world, args.runs, child, depth_backend=backend,
                            seed=args.seed, progress=True)
    finally:
        session.close()
        router.close()
