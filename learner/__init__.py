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
    """The agent ``cfg.learner.algo`` names, computing its updates the way
    ``cfg.learner.backend`` names, built from its config section, on ``device`` (default
    ``cfg.learner.device``)."""
    # here, not at the top: `import learner` (the replay buffer, checkpoints) must not
    # import torch.compile's machinery or the backends until an agent is made
    from learner.compiled import CompiledDDPG, CompiledSAC
    from learner.ddpg import DDPG
    from learner.sac import SAC

    classes = {("sac", "autograd"): SAC, ("sac", "compiled"): CompiledSAC,
               ("ddpg", "autograd"): DDPG, ("ddpg", "compiled"): CompiledDDPG}
    algo, backend = cfg.learner.algo, cfg.learner.backend
    if (algo, backend) not in classes:
        raise ValueError(f"learner.algo {algo!r} with learner.backend {backend!r}: no such "
                         f"learner (have {sorted(classes)})")
    section = cfg.sac if algo == "sac" else cfg.ddpg
    return classes[algo, backend](obs_dim, act_dim, section, device or cfg.learner.device)
