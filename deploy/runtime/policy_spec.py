"""Between a run configuration and a policy's spec (``protocol.policy``): the spec the
learner stamps on what it exports, and the configuration ``zenav eval`` / ``zenav
distill`` drive a policy file with.

The spec's fields are configuration keys of the same name: ``observation.source`` and
``n_beams`` are ``env.obs`` and ``env.n_beams``, ``observation.laser.*`` ``laser.*``,
``observation.camera.*`` ``camera.*`` (camera policies) and ``action.*`` ``robot.*``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from deploy.runtime.config import RENAMED, ConfigError, RunConfig, apply_table
from protocol.policy import (ActionSpec, CameraSpec, ExportedPolicy, LaserSpec,
                             ObservationSpec, PolicyError)


SPEC_KEYS = frozenset({"env.obs", "env.n_beams"}
                      | {f"{section}.{f.name}" for section, spec_type in
                         (("laser", LaserSpec), ("camera", CameraSpec), ("robot", ActionSpec))
                         for f in dataclasses.fields(spec_type)})
"""Every configuration key a spec may set."""


def _values(section: Any, spec_type: type) -> dict[str, Any]:
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(spec_type)}


def spec_from_config(cfg: RunConfig) -> tuple[ObservationSpec, ActionSpec]:
    """The observation and action spec of a run configured by ``cfg``."""
    camera = CameraSpec(**_values(cfg.camera, CameraSpec)) if cfg.env.obs == "camera" else None
    observation = ObservationSpec(source=cfg.env.obs, n_beams=cfg.env.n_beams,
                                  laser=LaserSpec(**_values(cfg.laser, LaserSpec)),
                                  camera=camera)
    return observation, ActionSpec(**_values(cfg.robot, ActionSpec))


def run_lineage(cfg: RunConfig) -> str:
    """How a learner run's weights are made, e.g. ``"SAC on env2, laser observations,
    random layouts 0.75"``."""
    text = f"{cfg.learner.algo.upper()} on {cfg.env.world}, {cfg.env.obs} observations"
    if cfg.randomisation.random_layouts > 0.0:
        text += f", random layouts {cfg.randomisation.random_layouts:g}"
    return text


def spec_settings(observation: ObservationSpec, action: ActionSpec) -> dict[str, Any]:
    """The ``section.key -> value`` configuration a spec stands for (``camera.*`` only
    for a camera policy)."""
    settings: dict[str, Any] = {"env.obs": observation.source, "env.n_beams": observation.n_beams}
    settings.update({f"laser.{k}": v for k, v in observation.laser.to_dict().items()})
    if observation.camera is not None:
        settings.update({f"camera.{k}": v for k, v in observation.camera.to_dict().items()})
    settings.update({f"robot.{k}": v for k, v in action.to_dict().items()})
    return settings


def apply_policy_spec(cfg: RunConfig, policy: ExportedPolicy,
                      keep: set[str] | frozenset[str] = frozenset()) -> dict[str, Any]:
    """Set ``cfg``'s keys to ``policy``'s spec, except the ``section.key`` names in
    ``keep`` (the user's own); returns the keys that changed, with their new values.
    The values pass the configuration's checks (:class:`ConfigError` naming the policy)."""
    if policy.observation is None or policy.action is None:
        raise PolicyError("the policy has no observation / action spec (a zenav-policy/1 "
                          "file); see zenav upgrade-policy")
    wanted = {k: v for k, v in spec_settings(policy.observation, policy.action).items()
              if k not in keep}
    before = {k: _get(cfg, k) for k in wanted}
    table: dict[str, dict[str, Any]] = {}
    for key, value in wanted.items():
        section, name = key.split(".")
        table.setdefault(section, {})[name] = value
    apply_table(cfg, table, "the policy's spec")
    return {k: v for k, v in wanted.items() if before[k] != v}


def spec_mismatch(policy: ExportedPolicy, cfg: RunConfig) -> list[str]:
    """Where ``cfg`` differs from ``policy``'s spec, as ``"key: policy A, config B"``
    (empty when they agree or the policy has no spec)."""
    if policy.observation is None or policy.action is None:
        return []
    return [f"{k}: policy {v!r}, config {_get(cfg, k)!r}"
            for k, v in spec_settings(policy.observation, policy.action).items()
            if _get(cfg, k) != v]


def _get(cfg: RunConfig, key: str) -> Any:
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def training_config(path: str | Path) -> RunConfig:
    """The spec-relevant part of a training run's ``config.toml`` on defaults: also one
    written before ``[env]`` was split (its old key names are read as their new ones;
    every other key is left out, so removed ones do not matter)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    table: dict[str, dict[str, Any]] = {}
    for section, values in data.items():
        for name, value in (values.items() if isinstance(values, dict) else ()):
            key = RENAMED.get(f"{section}.{name}", f"{section}.{name}")
            if key in SPEC_KEYS:
                new_section, new_name = key.split(".")
                table.setdefault(new_section, {})[new_name] = value
    cfg = RunConfig()
    apply_table(cfg, table, str(path))
    return cfg


__all__ = ["SPEC_KEYS", "apply_policy_spec", "run_lineage", "spec_from_config",
           "spec_mismatch", "spec_settings", "training_config"]
