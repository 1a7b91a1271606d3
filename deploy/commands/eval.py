"""``zenav eval``: drive an evaluation world's 6 destinations with a trained policy.

    zenav eval --policy laser-env2 --world eval1 --runs 5 --json eval.json --plot eval.png

In camera mode the pseudo-laser comes from the real depth service: this command starts
a loopback router and the service (``zenav depth``) for the evaluation, as ``zenav up``
does, unless ``--depth oracle`` asks for the ground-truth depth row instead.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from deploy.runtime.cli_args import add_config_arguments
from deploy.runtime.config import keys_set, load_config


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
                        help="observation source (default: the policy's training run's; "
                        "its other sensor settings, actors.evaluate.SENSOR_KEYS, are used "
                        "too unless --set)")
    parser.add_argument("--depth", choices=("service", "oracle", "raycast"), default="service",
                        help="camera mode: the depth network service, ground-truth depth, "
                             "or its ranges cast as rays (fast, no image)")
    parser.add_argument("--json", metavar="FILE", help="write the report here")
    parser.add_argument("--plot", metavar="FILE.png", help="draw the runs' paths here")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from actors.evaluate import apply_sensor, eval_config, evaluate, plot_runs

    policy, path, trained_env = load_policy(args.policy)
    cfg = eval_config(load_config(args.config, args.overrides))
    changed = apply_sensor(cfg, trained_env or {},
                           keys_set(args.overrides, "env") | ({"obs"} if args.obs else set()))
    if args.obs:
        cfg.env.obs = args.obs
    shown = {k: v for k, v in changed.items() if k != "obs"}
    if shown:
        print("the policy's training sensor: " + ", ".join(f"env.{k} = {v}"
                                                         for k, v in shown.items()))
    cfg.camera.depth_backend = args.depth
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


def load_policy(spec: str):
    """(policy, path, the ``[env]`` settings it was trained with or None) from a policy
    file, a shipped name, a checkpoint (``.pt``) or a run folder (the newer of its
    ``policy.npz`` and its newest checkpoint)."""
    from actors.evaluate import resolve_policy
    from protocol.policy import ExportedPolicy, PolicyError

    path = Path(spec)
    if path.is_dir():
        from learner.checkpoint import latest_checkpoint

        # the newer of the two: a resumed run still training has the policy.npz of its
        # last leg and newer checkpoints
        exported, ckpt = path / "policy.npz", latest_checkpoint(path)
        candidates = [c for c in (exported, ckpt) if c is not None and c.exists()]
        if not candidates:
            raise SystemExit(f"zenav eval: {spec}: a folder without policy.npz or "
                             "checkpoints/ckpt-*.pt")
        path = max(candidates, key=lambda c: c.stat().st_mtime)
    if path.suffix == ".pt":
        from learner.checkpoint import CheckpointError, policy_from_checkpoint
        try:
            policy, trained = policy_from_checkpoint(path)
        except CheckpointError as exc:
            raise SystemExit(f"zenav eval: {exc}") from None
        return policy, path, asdict(trained.env)
    try:
        path = resolve_policy(path)
        return ExportedPolicy.load(path), path, _trained_env(path)
    except PolicyError as exc:
        raise SystemExit(f"zenav eval: {exc}") from None


def _trained_env(policy_path: Path) -> dict | None:
    """The ``[env]`` settings a policy file was trained with: its run folder's
    ``config.toml`` (``policy.npz`` of a ``zenav up`` run), else the ``sensor`` (and
    ``obs``) of the record beside a shipped policy (``<name>.json``); None if neither."""
    run_config = policy_path.parent / "config.toml"
    if run_config.exists():
        return asdict(load_config(run_config).env)
    meta = policy_path.with_suffix(".json")
    if meta.exists():
        record = json.loads(meta.read_text())
        trained = {**record.get("sensor", {}), "obs": record.get("obs")}
        return {k: v for k, v in trained.items() if v is not None}
    return None


def _with_depth_service(cfg, policy, args):
    """Evaluate in camera mode with the depth service running in a child process."""
    import copy

    from actors.depth_client import DepthServiceClient
    from actors.evaluate import evaluate
    from deploy.supervisor import Supervisor
    from deploy.up import _wait_for_roles
    from depth_service.service import run_depth_service
    from deploy.runtime.session import free_tcp_endpoint, open_session, start_router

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
