"""DDPG (Lillicrap et al. 2016) as used by Tai et al. 2017, the paper's baseline.

One :meth:`DDPG.update` on a minibatch of size ``B``:

1. target  ``y = r + gamma (1 - terminated) Q'(s', mu'(s'))`` (target actor and critic);
2. critic  ``L_Q = mean_B (Q(s, a) - y)^2``, one Adam step;
3. actor   ``L_mu = -mean_B Q(s, mu(s))`` with the just-updated critic (whose weights
   it does not train);
4. Polyak  on both target networks.

:class:`DDPG` is the autograd backend; ``learner.compiled.CompiledDDPG`` computes the same
update as one compiled graph.

Exploration noise is not part of the update: the exported policy carries it
(``protocol.policy.ActionNoise``: Gaussian or Ornstein-Uhlenbeck) and actors apply it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from learner.agent import Agent, frozen_copy, grads_finite, guarded_step, make_adam
from learner.networks import Critic, DeterministicActor
from deploy.runtime.config import DDPGSection
from protocol.policy import ActionNoise, ExportedPolicy


class DDPG(Agent):
    """Deterministic actor, one critic, target networks for both.

    ``cfg`` supplies ``hidden``, ``activation``, learning rates, ``gamma``, ``tau`` and
    the exploration noise (``noise`` gaussian | ou, ``noise_std``, ``ou_theta``).
    Metrics: critic_loss, actor_loss, q_mean.
    """

    algo = "ddpg"
    backend = "autograd"
    metric_names = ("critic_loss", "actor_loss", "q_mean")

    def __init__(self, obs_dim: int, act_dim: int, cfg: DDPGSection, device: str = "cpu") -> None:
        super().__init__(obs_dim, act_dim, device)
        self.cfg = cfg
        self.gamma, self.tau = cfg.gamma, cfg.tau
        dev = self.device
        shape = (obs_dim, act_dim, cfg.hidden, cfg.activation)
        self.actor = DeterministicActor(*shape, device=dev)
        self.actor_target = frozen_copy(self.actor)
        self.critic = Critic(*shape, n=1, device=dev)
        self.critic_target = frozen_copy(self.critic)
        self.critic_opt = make_adam(list(self.critic.parameters()), cfg.lr_critic)
        self.actor_opt = make_adam(list(self.actor.parameters()), cfg.lr_actor)
        self._nets = {"actor": self.actor, "actor_target": self.actor_target,
                      "critic": self.critic, "critic_target": self.critic_target}
        self._optims = {"critic": self.critic_opt, "actor": self.actor_opt}
        self.noise_spec: dict[str, Any] = {"kind": cfg.noise, "std": cfg.noise_std}
        if cfg.noise == "ou":
            self.noise_spec["theta"] = cfg.ou_theta
        self.noise = ActionNoise(self.noise_spec)
        # Seeded from torch's generator, so torch.manual_seed makes acting reproducible.
        self.noise_rng = np.random.default_rng(int(torch.randint(2**62, ()).item()))

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs, action, reward = batch["obs"], batch["action"], batch["reward"]
        next_obs, done = batch["next_obs"], batch["terminated"].to(torch.float32)

        # 1. the Bellman target, from the target actor and critic
        with torch.no_grad():
            next_q = self.critic_target(next_obs, self.actor_target(next_obs))[0]
            target = reward + self.gamma * (1.0 - done) * next_q

        # 2. the critic regresses onto it
        q = self.critic(obs, action)[0]
        critic_loss = (q - target).square().mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        ok = grads_finite(critic_loss, self.critic_opt)  # the guard: learner.agent
        guarded_step(self.critic_opt, ok)

        # 3. the actor maximises the updated critic's Q
        actor_loss = -self.critic(obs, self.actor(obs))[0].mean()
        self.actor_opt.zero_grad()
        actor_loss.backward(inputs=list(self.actor.parameters()))  # not the critic's
        ok = ok & grads_finite(actor_loss, self.actor_opt)
        guarded_step(self.actor_opt, ok)

        # 4. both targets trail their networks (weight 0: unchanged, bit for bit)
        with torch.no_grad():
            torch._foreach_lerp_(
                list(self.critic_target.parameters()) + list(self.actor_target.parameters()),
                list(self.critic.parameters()) + list(self.actor.parameters()), self.tau * ok)
        return self._record([critic_loss, actor_loss, q.mean()], ok)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """``tanh(mu(s))``; with ``deterministic=False`` plus the configured noise,
        clipped to ``[-1, 1]`` (OU state restarts on :meth:`reset_noise`)."""
        x, single = self._obs_tensor(obs)
        a = self.actor(x).cpu().numpy()
        if not deterministic:
            a = self.noise(a, self.noise_rng)
        return a[0] if single else a

    def reset_noise(self) -> None:
        """Restart the Ornstein-Uhlenbeck process at zero."""
        self.noise.reset()

    def export_policy(self, config_hash: str = "", version: int | None = None) -> ExportedPolicy:
        return ExportedPolicy(
            algo="ddpg", obs_dim=self.obs_dim, act_dim=self.act_dim,
            hidden=list(self.cfg.hidden), activation=self.cfg.activation,
            config_hash=config_hash, version=self.updates if version is None else version,
            weights=self.actor.export_weights(), noise=dict(self.noise_spec))

    def _extra_state(self) -> dict[str, Any]:
        return {"noise_rng": self.noise_rng.bit_generator.state}

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        self.noise_rng.bit_generator.state = state["noise_rng"]
