"""Sizes of the MDP's observation and action vectors, from the run configuration.

The state ``s_t = [o_t, p_t, a_{t-1}]`` (DESIGN.md section 1): ``n_beams`` ranges,
the goal in polar coordinates (distance, angle) and the previous action (v, w). The
env (actors) produces it and the learner sizes its networks from it; both read the
numbers here so they agree without importing each other.
"""

from __future__ import annotations

from protocol.config import EnvSection, RunConfig

ACT_DIM = 2
"""Actions: normalised linear and angular velocity in [-1, 1]."""


def obs_dim(cfg: RunConfig | EnvSection) -> int:
    """Observation length: ``n_beams + 2`` (goal distance, angle) ``+ ACT_DIM``."""
    env = cfg.env if isinstance(cfg, RunConfig) else cfg
    return env.n_beams + 2 + ACT_DIM
