"""``zenav upgrade-policy``: give a ``zenav-policy/1`` file (no spec) its spec.

    zenav upgrade-policy OLD.npz --config RUN_DIR/config.toml --out NEW.npz
    zenav upgrade-policy OLD.npz --set laser.rays_per_beam=5 --lineage "SAC on env2" --out NEW.npz

The spec (sensor and action mapping, ``deploy.runtime.policy_spec``) is that of the
training run's configuration: its ``config.toml`` (also one with the key names from
before ``[env]`` was split) on defaults, then ``--set``. The weights, version and config
hash are kept; ``--out`` may be the file itself.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.runtime.config import RunConfig, apply_table, parse_override
from deploy.runtime.policy_spec import spec_from_config, spec_settings, training_config
from protocol.policy import ExportedPolicy, PolicyError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("policy", type=Path, help="a zenav-policy/1 file (.npz)")
    parser.add_argument("--out", type=Path, required=True, help="the zenav-policy/2 file")
    parser.add_argument("--config", metavar="FILE", type=Path,
                        help="the training run's config.toml (default: defaults)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="a training setting (repeatable)")
    parser.add_argument("--lineage", help="how the weights were made (default: the "
                        "algorithm, marked as upgraded)")


def run(args: argparse.Namespace) -> int:
    try:
        policy = ExportedPolicy.load(args.policy)
    except PolicyError as exc:
        raise SystemExit(f"zenav upgrade-policy: {exc}") from None
    if policy.observation is not None:
        raise SystemExit(f"zenav upgrade-policy: {args.policy} already carries its spec "
                         f"({policy.lineage})")
    cfg = training_config(args.config) if args.config else RunConfig()
    for text in args.overrides:
        section, key, value = parse_override(text)
        apply_table(cfg, {section: {key: value}}, f"--set {text}")
    lineage = args.lineage or f"{policy.algo.upper()} (upgraded from zenav-policy/1)"
    try:
        upgraded = policy.with_spec(*spec_from_config(cfg), lineage=lineage)
    except PolicyError as exc:  # e.g. n_beams that do not fit the weights
        raise SystemExit(f"zenav upgrade-policy: {exc}") from None
    upgraded.save(args.out)
    spec = spec_settings(upgraded.observation, upgraded.action)
    print(f"wrote {args.out}: {lineage}; " + ", ".join(f"{k} = {v}" for k, v in spec.items()))
    return 0
