"""Soft Actor-Critic (Haarnoja et al. 2018, "SAC: algorithms and applications").

One :meth:`SAC.update` on a minibatch of size ``B``, in the order of the reference code
and Stable-Baselines3 (alpha is read before it is updated):

1. target  ``y = r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s'))``,
   ``a' ~ pi(.|s')``, with the Polyak-averaged target critics ``Q'``;
2. critic  ``L_Q = 0.5 sum_k mean_B (Q_k(s, a) - y)^2``; both Qs in one ensemble forward,
   gradients ``dL/dQ_k = (Q_k - y) / B`` back-propagated by hand, one fused Adam step;
3. actor   ``L_pi = mean_B (alpha log pi(a~|s) - min_k Q_k(s, a~))``, ``a~ ~ pi(.|s)``,
   with the just-updated critic; the critic hands ``dL_pi/da~`` to the actor's autograd
   graph without computing its own weight gradients;
4. alpha   ``L_alpha = -mean_B log_alpha (log pi(a~|s) + target_entropy)`` (autotune);
5. Polyak  ``theta' <- (1 - tau) theta' + tau theta``, one ``lerp_`` on the flat critic.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from learner.agent import Agent
from learner.networks import EnsembleCritic, SquashedGaussianActor
from learner.optim import FusedAdam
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
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.activation, 2, dev)
        self.critic_target = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.activation, 2,
                                            dev)
        self.critic_target.copy_from(self.critic)
        self.log_alpha = torch.tensor(math.log(cfg.alpha), device=dev,
                                      requires_grad=self.autotune)
        self.critic_opt = FusedAdam([self.critic.flat], cfg.lr_critic,
                                    grads=[self.critic.flat_grad])
        actor_params, actor_grads = self.actor.optim_params()
        self.actor_opt = FusedAdam(actor_params, cfg.lr_actor, grads=actor_grads)
        self.alpha_opt = FusedAdam([self.log_alpha], cfg.lr_alpha) if self.autotune else None
        self._head_params = [self.actor.head.weight, self.actor.head.bias] + (
            [self.log_alpha] if self.autotune else [])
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
        n_batch = obs.shape[0]

        with torch.no_grad():
            next_action, next_logp = self.actor.sample(next_obs)
            next_q = torch.amin(self.critic_target(next_obs, next_action), 0)
            target = reward + self.gamma * (1.0 - done) * (next_q - alpha * next_logp)

        q, acts = self.critic.forward_train(torch.cat([obs, action], dim=-1))
        q = q.squeeze(-1)
        td = q - target
        critic_loss = 0.5 * td.square().mean(1).sum()
        self.critic.backward(acts, (td / n_batch).unsqueeze(-1))
        self.critic_opt.step()

        feats, trunk_acts = self.actor.features(obs)
        action_pi, logp = self.actor.sample_from(feats)
        q_pi, acts = self.critic.forward_train(torch.cat([obs, action_pi.detach()], dim=-1))
        min_q, argmin = q_pi.squeeze(-1).min(0)
        # d(-mean_B min_k Q_k)/da: -1/B through the member that attains the min.
        if self.device.type == "cpu":  # back-propagate only each member's own rows
            grad_x = self.critic.input_grad_selected(
                acts, torch.full_like(min_q, -1.0 / n_batch)[:, None], argmin)
        else:  # no host sync: the full backward of a zero-masked gradient
            grad_q = torch.zeros_like(q_pi).scatter_(0, argmin[None, :, None], -1.0 / n_batch)
            grad_x = self.critic.backward(acts, grad_q, weight_grads=False, input_grad=True)
        grad_action = grad_x[:, self.obs_dim:]
        entropy_term = (alpha * logp).mean()
        actor_loss = entropy_term.detach() - min_q.mean()
        alpha_loss = (-(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
                      if self.autotune else self._zero)
        self.actor_opt.zero_grad()
        self.log_alpha.grad = None
        # One autograd pass for the actor head (entropy term + dQ/da) and log-alpha
        # (disjoint parameters); then the trunk by hand from the features' gradient.
        torch.autograd.backward([entropy_term + alpha_loss, action_pi], [None, grad_action],
                                inputs=self._head_params + [feats])
        self.actor.trunk_backward(feats, trunk_acts)
        self.actor_opt.step()
        if self.alpha_opt is not None:
            self.alpha_opt.step()

        self._polyak([self.critic_target.flat], [self.critic.flat], self.tau)
        return self._record([critic_loss, actor_loss, alpha, alpha_loss, q.mean(),
                             -logp.detach().mean()])

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        x, single = self._obs_tensor(obs)
        a = self.actor.deterministic(x) if deterministic else self.actor.sample(x)[0]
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
