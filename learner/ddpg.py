"""DDPG (Lillicrap et al. 2016) as used by Tai et al. 2017, the paper's baseline.

One :meth:`DDPG.update` on a minibatch of size ``B``:

1. target  ``y = r + gamma (1 - terminated) Q'(s', mu'(s'))`` (target actor and critic);
2. critic  ``L_Q = mean_B (Q(s, a) - y)^2``, ``dL/dQ = 2 (Q - y) / B``, by hand;
3. actor   ``L_mu = -mean_B Q(s, mu(s))`` with the just-updated critic, whose input
   gradient ``dQ/da`` is handed to the actor (no critic weight gradients);
4. Polyak  on both target networks.

Exploration noise is not part of the update: the exported policy carries it
(``protocol.policy.ActionNoise``: Gaussian or Ornstein-Uhlenbeck) and actors apply it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from learner.agent import Agent
from learner.networks import DeterministicActor, EnsembleCritic
from learner.optim import FusedAdam
from deploy.runtime.config import DDPGSection
from protocol.policy import ActionNoise, ExportedPolicy


class DDPG(Agent):
    """Deterministic actor, one critic, target networks for both.

    ``cfg`` supplies ``hidden``, ``activation``, learning rates, ``gamma``, ``tau`` and
    the exploration noise (``noise`` gaussian | ou, ``noise_std``, ``ou_theta``).
    Metrics: critic_loss, actor_loss, q_mean.
    """

    algo = "ddpg"
    metric_names = ("critic_loss", "actor_loss", "q_mean")

    def __init__(self, obs_dim: int, act_dim: int, cfg: DDPGSection, device: str = "cpu") -> None:
        super().__init__(obs_dim, act_dim, device)
        self.cfg = cfg
        self.gamma, self.tau = cfg.gamma, cfg.tau
        dev = self.device
        shape = (obs_dim, act_dim, cfg.hidden, cfg.activation)
        self.actor = DeterministicActor(*shape, device=dev)
        self.actor_target = DeterministicActor(*shape, device=dev)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic = EnsembleCritic(*shape, n=1, device=dev)
        self.critic_target = EnsembleCritic(*shape, n=1, device=dev)
        self.critic_target.copy_from(self.critic)
        for p in self.actor_target.parameters():
            p.requires_grad_(False)
        self.critic_opt = FusedAdam([self.critic.flat], cfg.lr_critic,
                                    grads=[self.critic.flat_grad])
        actor_params, actor_grads = self.actor.optim_params()
        self.actor_opt = FusedAdam(actor_params, cfg.lr_actor, grads=actor_grads)
        self._actor_tensors = [self.actor.trunk.flat, self.actor.head.weight,
                               self.actor.head.bias]
        self._actor_target_tensors = [self.actor_target.trunk.flat,
                                      self.actor_target.head.weight,
                                      self.actor_target.head.bias]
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
        n_batch = obs.shape[0]

        with torch.no_grad():
            next_q = self.critic_target(next_obs, self.actor_target(next_obs))[0]
            target = reward + self.gamma * (1.0 - done) * next_q

        q, acts = self.critic.forward_train(torch.cat([obs, action], dim=-1))
        td = q[0, :, 0] - target
        critic_loss = td.square().mean()
        self.critic.backward(acts, (2.0 / n_batch * td)[None, :, None])
        self.critic_opt.step()

        feats, trunk_acts = self.actor.features(obs)
        action_mu = self.actor.action_from(feats)
        q_mu, acts = self.critic.forward_train(torch.cat([obs, action_mu.detach()], dim=-1))
        grad_q = torch.full_like(q_mu, -1.0 / n_batch)  # d(-mean_B Q)/dQ
        grad_action = self.critic.backward(acts, grad_q, weight_grads=False,
                                           input_grad=True)[:, self.obs_dim:]
        self.actor_opt.zero_grad()
        torch.autograd.backward([action_mu], [grad_action],
                                inputs=[self.actor.head.weight, self.actor.head.bias, feats])
        self.actor.trunk_backward(feats, trunk_acts)
        self.actor_opt.step()

        self._polyak([self.critic_target.flat] + self._actor_target_tensors,
                     [self.critic.flat] + self._actor_tensors, self.tau)
        return self._record([critic_loss, -q_mu.mean(), q.mean()])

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
