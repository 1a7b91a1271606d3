"""The learner: SAC / DDPG, replay buffer, checkpoints (and, later, the Zenoh process).

The core is usable alone: build an agent with :func:`learner.make_agent`, feed it
minibatches from :class:`learner.replay.ReplayBuffer`, export its actor with
``agent.export_for(cfg)`` (with the run's sensor / action spec). ``deploy.train_local``
runs env + learner in one process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from learner.agent import Agent
    from deploy.runtime.config import RunConfig


def make_agent(cfg: RunConfig, obs_dim: int, act_dim: int, device: str | None = None) -> Agent:
    """The agent ``cfg.learner.algo`` names, built from its config section, on
    ``device`` (default ``cfg.learner.device``)."""
    from learner.ddpg import DDPG
    from learner.sac import SAC

    device = device or cfg.learner.device
    if cfg.learner.algo == "sac":
        return SAC(obs_dim, act_dim, cfg.sac, device)
    if cfg.learner.algo == "ddpg":
        return DDPG(obs_dim, act_dim, cfg.ddpg, device)
    raise ValueError(f"learner.algo {cfg.learner.algo!r} is not 'sac' or 'ddpg'")
