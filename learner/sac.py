"""Soft Actor-Critic (Haarnoja et al. 2018, "SAC: algorithms and applications").

:class:`SAC` is the autograd backend (``learner.backend = "autograd"``): one update, top to
bottom, in the order of the reference code and Stable-Baselines3 (alpha is read before it
is updated), on a minibatch of size ``B``:

1. target  ``y = r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s'))``,
   ``a' ~ pi(.|s')``, with the Polyak-averaged target critics ``Q'``;
2. critic  ``L_Q = 0.5 sum_k mean_B (Q_k(s, a) - y)^2`` (both Qs), one Adam step;
3. actor   ``L_pi = mean_B (alpha log pi(a~|s) - min_k Q_k(s, a~))``, ``a~ ~ pi(.|s)``,
   with the just-updated critic (whose weights it does not train);
4. alpha   ``L_alpha = -mean_B log_alpha (log pi(a~|s) + target_entropy)`` (autotune);
5. Polyak  ``theta' <- (1 - tau) theta' + tau theta``.

``learner.compiled.CompiledSAC`` computes the same update as one compiled graph.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from learner.agent import Agent, frozen_copy, grads_finite, guarded_step, make_adam
from learner.networks import Critic, SquashedGaussianActor
from deploy.runtime.config import SACSection
from protocol.policy import ExportedPolicy


class SAC(Agent):
    """SAC with twin critics, target critics and (optionally) auto-tuned temperature.

    ``cfg`` supplies ``hidden``, ``activation``, learning rates, ``gamma``, ``tau``,
    ``alpha`` (initial or fixed), ``autotune_alpha`` and ``target_entropy``.
    Metrics (means over updates): critic_loss, actor_loss, alpha, alpha_loss, q_mean
    (mean of both Qs on the batch), entropy (``-mean log pi``, nats).
    """

    algo = "sac"
    backend = "autograd"
    metric_names = ("critic_loss", "actor_loss", "alpha", "alpha_loss", "q_mean", "entropy")

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACSection, device: str = "cpu") -> None:
        super().__init__(obs_dim, act_dim, device)
        if not cfg.alpha > 0.0:
            raise ValueError(f"sac.alpha must be > 0 (log alpha is stored), got {cfg.alpha}")
        self.cfg = cfg
        self.gamma, self.tau = cfg.gamma, cfg.tau
        self.target_entropy = cfg.target_entropy
        self.autotune = cfg.autotune_alpha
        dev = self.device
        self.actor = SquashedGaussianActor(obs_dim, act_dim, cfg.hidden, cfg.activation, dev)
        self.critic = Critic(obs_dim, act_dim, cfg.hidden, cfg.activation, 2, dev)
        self.critic_target = frozen_copy(self.critic)
        self.log_alpha = torch.tensor(math.log(cfg.alpha), device=dev,
                                      requires_grad=self.autotune)
        self.critic_opt = make_adam(list(self.critic.parameters()), cfg.lr_critic)
        self.actor_opt = make_adam(list(self.actor.parameters()), cfg.lr_actor)
        self.alpha_opt = make_adam([self.log_alpha], cfg.lr_alpha) if self.autotune else None
        self._nets = {"actor": self.actor, "critic": self.critic,
                      "critic_target": self.critic_target}
        self._optims = {"critic": self.critic_opt, "actor": self.actor_opt}
        if self.alpha_opt is not None:
            self._optims["alpha"] = self.alpha_opt
        self._zero = torch.zeros((), device=dev)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs, action, reward = batch["obs"], batch["action"], batch["reward"]
        next_obs, done = batch["next_obs"], batch["terminated"].to(torch.float32)
        alpha = self.log_alpha.detach().exp()

        # 1. the soft Bellman target, from the target critics and a fresh a' ~ pi(.|s')
        with torch.no_grad():
            next_action, next_logp = self.actor(next_obs)
            next_q = self.critic_target(next_obs, next_action).amin(0)
            target = reward + self.gamma * (1.0 - done) * (next_q - alpha * next_logp)

        # 2. both critics regress onto it
        q = self.critic(obs, action)
        critic_loss = 0.5 * (q - target).square().mean(1).sum()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        ok = grads_finite(critic_loss, self.critic_opt)  # the guard: learner.agent
        guarded_step(self.critic_opt, ok)

        # 3. the actor maximises the updated critics' min Q plus the entropy bonus
        action_pi, logp = self.actor(obs)
        actor_loss = (alpha * logp - self.critic(obs, action_pi).amin(0)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward(inputs=list(self.actor.parameters()))  # not the critic's
        ok = ok & grads_finite(actor_loss, self.actor_opt)
        guarded_step(self.actor_opt, ok)

        # 4. the temperature moves the policy's entropy toward target_entropy (a finite
        # actor loss means finite log pi, so a finite alpha loss and gradient)
        alpha_loss = self._zero
        if self.alpha_opt is not None:
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            guarded_step(self.alpha_opt, ok)

        # 5. the target critics trail the critics (weight 0: unchanged, bit for bit)
        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()),
                                 list(self.critic.parameters()), self.tau * ok)
        return self._record([critic_loss, actor_loss, alpha, alpha_loss, q.mean(),
                             -logp.detach().mean()], ok)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        x, single = self._obs_tensor(obs)
        a = self.actor.deterministic(x) if deterministic else self.actor(x)[0]
        a = a.cpu().numpy()
        return a[0] if single else a

    def export_policy(self, config_hash: str = "", version: int | None = None) -> ExportedPolicy:
        return ExportedPolicy(
            algo="sac", obs_dim=self.obs_dim, act_dim=self.act_dim,
            hidden=list(self.cfg.hidden), activation=self.cfg.activation,
            config_hash=config_hash, version=self.updates if version is None else version,
            weights=self.actor.export_weights(), log_std_min=self.actor.log_std_min,
            log_std_max=self.actor.log_std_max)

    def _extra_state(self) -> dict[str, Any]:
        return {"log_alpha": self.log_alpha.detach().clone()}

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
