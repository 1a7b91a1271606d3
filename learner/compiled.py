"""The compiled backend (``learner.backend = "compiled"``): each update is one graph.

The update of :class:`learner.sac.SAC` (or :class:`learner.ddpg.DDPG`) written as a
function of its tensors: ``torch.func.grad`` differentiates each loss inside it, Adam and
the Polyak update are plain tensor arithmetic in it, and ``torch.compile`` (inductor)
turns the whole of it (forward passes, backward passes, optimiser steps, target update)
into one C++ graph: the matrix products call MKL, everything else is fused into vectorised
loops, and Python, autograd bookkeeping and fresh gradient buffers are gone from the step.

Same networks, the same ``torch.optim.Adam`` state (the graph steps it in place) and the
same random draws as the autograd backend, in the same order: the two agree to float
tolerance (``tests/test_sac.py``, ``tests/test_ddpg.py``) and checkpoints move between
them. Only the step differs.

The first update compiles (tens of seconds on a small CPU; torch caches the result on
disk, so a later process with the same shapes takes a few seconds). Each network shape
and batch size is one graph. Where compiling fails (no C++ compiler), the agent warns and
runs the autograd update instead.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable
from typing import Any

import torch
import torch._dynamo
from torch import nn
from torch.func import functional_call, grad, grad_and_value

from learner.agent import ADAM_BETAS, ADAM_EPS
from learner.ddpg import DDPG
from learner.sac import SAC
from deploy.runtime.config import DDPGSection, SACSection

log = logging.getLogger(__name__)

# One compiled graph per network shape / batch size / algorithm; a test session builds
# dozens, and past the default limit (8) dynamo would quietly run the function eagerly.
torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)

Tensors = dict[str, torch.Tensor]


def adam_state(opt: torch.optim.Optimizer) -> list[Tensors]:
    """``opt``'s per-parameter state (``step``, ``exp_avg``, ``exp_avg_sq``), created as
    ``torch.optim.Adam(fused=True)`` creates it on its first step where missing."""
    states = []
    for p in opt.param_groups[0]["params"]:
        s = opt.state[p]
        if not s:
            s["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            s["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            s["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        states.append(s)
    return states


def moments(opt: torch.optim.Optimizer) -> list[Tensors]:
    """The Adam moments the graph updates; the ``step`` counts stay outside it (one
    foreach op after the graph instead of a copy back per tensor)."""
    return [{"exp_avg": s["exp_avg"], "exp_avg_sq": s["exp_avg_sq"]} for s in adam_state(opt)]


def finite(loss: torch.Tensor, grads: Tensors) -> torch.Tensor:
    """0-d bool: ``loss`` and every gradient are finite (the update guard)."""
    ok = torch.isfinite(loss)
    for g in grads.values():
        ok = ok & torch.isfinite(g).all()
    return ok


def adam_(params: Tensors, grads: Tensors, states: list[Tensors], lr: torch.Tensor,
          bias: torch.Tensor, ok: torch.Tensor) -> None:
    """``torch.optim.Adam``'s step, in place, where ``ok`` (else parameters and moments
    keep their values, bit for bit); ``bias`` = ``(1 - beta1^t, sqrt(1 - beta2^t))`` for
    this step ``t``, computed outside the graph (inductor would recompute the powers in
    every iteration of its vectorised loops)."""
    beta1, beta2 = ADAM_BETAS
    for (name, p), s in zip(params.items(), states):
        g = grads[name]
        m = s["exp_avg"].lerp(g, 1.0 - beta1)
        v = (s["exp_avg_sq"] * beta2).addcmul_(g, g, value=1.0 - beta2)
        new_p = p - m / (v.sqrt() / bias[1] + ADAM_EPS) * (lr / bias[0])
        s["exp_avg"].copy_(torch.where(ok, m, s["exp_avg"]))
        s["exp_avg_sq"].copy_(torch.where(ok, v, s["exp_avg_sq"]))
        p.copy_(torch.where(ok, new_p, p))


def polyak_(targets: list[torch.Tensor], sources: list[torch.Tensor], tau: torch.Tensor,
            ok: torch.Tensor) -> None:
    """``target <- lerp(target, source, tau)`` in place, where ``ok``."""
    for t, src in zip(targets, sources):
        t.copy_(torch.where(ok, t.lerp(src, tau), t))


def sac_update(actor: nn.Module, critic: nn.Module, p: dict[str, Any],
               opt: dict[str, list[Tensors]], batch: Tensors, eps: tuple[torch.Tensor, ...],
               bias: torch.Tensor, c: torch.Tensor, autotune: bool
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """One SAC update on the tensors ``p`` (``actor``, ``critic``, ``critic_target``
    parameter dicts and ``log_alpha``) and Adam states ``opt``, in place; the steps of
    :meth:`learner.sac.SAC.update`. ``eps``: the standard normal draws ``(B, act_dim)``
    for ``a'`` and ``a~``. ``c``: gamma, tau, target_entropy and the critic, actor and
    alpha learning rates, as a tensor (one graph for all values). ``bias``: the critic's
    (row 0) and the actor's and alpha's (row 1) Adam bias corrections. Returns the metrics
    (zeros where skipped) and ``ok`` stacked ``(7,)``, and the critic's ``ok`` (0. / 1.):
    the guard of :mod:`learner.agent`, where a step whose losses or gradients so far are
    not finite changes nothing."""
    gamma, tau, target_entropy, lr_critic, lr_actor, lr_alpha = c.unbind()
    obs, action, reward = batch["obs"], batch["action"], batch["reward"]
    next_obs, done = batch["next_obs"], batch["terminated"].to(torch.float32)
    alpha = p["log_alpha"].exp()

    with torch.no_grad():  # 1. target
        next_action, next_logp = functional_call(actor, p["actor"], (next_obs, eps[0]))
        next_q = functional_call(critic, p["critic_target"], (next_obs, next_action)).amin(0)
        target = reward + gamma * (1.0 - done) * (next_q - alpha * next_logp)

    def critic_loss(q_params: Tensors) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        q = functional_call(critic, q_params, (obs, action))
        loss = 0.5 * (q - target).square().mean(1).sum()
        return loss, (loss.detach(), q.detach().mean())

    grads, (loss_q, q_mean) = grad(critic_loss, has_aux=True)(p["critic"])  # 2. critic
    ok_q = finite(loss_q, grads)
    adam_(p["critic"], grads, opt["critic"], lr_critic, bias[0], ok_q)

    def actor_loss(a_params: Tensors) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        action_pi, logp = functional_call(actor, a_params, (obs, eps[1]))
        q_pi = functional_call(critic, p["critic"], (obs, action_pi)).amin(0)  # updated
        loss = (alpha * logp - q_pi).mean()
        return loss, (loss.detach(), logp.detach())

    grads, (loss_pi, logp) = grad(actor_loss, has_aux=True)(p["actor"])  # 3. actor
    ok = ok_q & finite(loss_pi, grads)
    adam_(p["actor"], grads, opt["actor"], lr_actor, bias[1], ok)

    loss_alpha = torch.zeros_like(alpha)
    if autotune:  # 4. temperature
        def alpha_loss(log_alpha: torch.Tensor) -> torch.Tensor:
            return -(log_alpha * (logp + target_entropy)).mean()

        g, loss_alpha = grad_and_value(alpha_loss)(p["log_alpha"])
        adam_({"log_alpha": p["log_alpha"]}, {"log_alpha": g}, opt["alpha"], lr_alpha,
              bias[1], ok)

    with torch.no_grad():  # 5. Polyak
        polyak_(list(p["critic_target"].values()), list(p["critic"].values()), tau, ok)
    stats = torch.stack([loss_q, loss_pi, alpha, loss_alpha, q_mean, -logp.mean()])
    return torch.cat([torch.where(ok, stats, 0.0), ok.float()[None]]), ok_q.float()


def ddpg_update(actor: nn.Module, critic: nn.Module, p: dict[str, Tensors],
                opt: dict[str, list[Tensors]], batch: Tensors, bias: torch.Tensor,
                c: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """One DDPG update on the parameter dicts ``p`` (``actor``, ``actor_target``,
    ``critic``, ``critic_target``) and Adam states ``opt``, in place; the steps of
    :meth:`learner.ddpg.DDPG.update`. ``c``: gamma, tau and the two learning rates.
    ``bias`` and the returns: as for :func:`sac_update` (metrics ``(3,)`` and ``ok``)."""
    gamma, tau, lr_critic, lr_actor = c
    obs, action, reward = batch["obs"], batch["action"], batch["reward"]
    next_obs, done = batch["next_obs"], batch["terminated"].to(torch.float32)

    with torch.no_grad():  # 1. target
        next_action = functional_call(actor, p["actor_target"], (next_obs,))
        next_q = functional_call(critic, p["critic_target"], (next_obs, next_action))[0]
        target = reward + gamma * (1.0 - done) * next_q

    def critic_loss(q_params: Tensors) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        q = functional_call(critic, q_params, (obs, action))[0]
        loss = (q - target).square().mean()
        return loss, (loss.detach(), q.detach().mean())

    grads, (loss_q, q_mean) = grad(critic_loss, has_aux=True)(p["critic"])  # 2. critic
    ok_q = finite(loss_q, grads)
    adam_(p["critic"], grads, opt["critic"], lr_critic, bias[0], ok_q)

    def actor_loss(a_params: Tensors) -> torch.Tensor:
        mu = functional_call(actor, a_params, (obs,))
        return -functional_call(critic, p["critic"], (obs, mu))[0].mean()  # updated

    grads, loss_mu = grad_and_value(actor_loss)(p["actor"])  # 3. actor
    ok = ok_q & finite(loss_mu, grads)
    adam_(p["actor"], grads, opt["actor"], lr_actor, bias[1], ok)

    with torch.no_grad():  # 4. Polyak
        polyak_(list(p["critic_target"].values()) + list(p["actor_target"].values()),
                list(p["critic"].values()) + list(p["actor"].values()), tau, ok)
    stats = torch.stack([loss_q, loss_mu, q_mean])
    return torch.cat([torch.where(ok, stats, 0.0), ok.float()[None]]), ok_q.float()


_GRAPHS = {fn: torch.compile(fn, fullgraph=True, dynamic=False)
           for fn in (sac_update, ddpg_update)}


def _tensors(module: nn.Module) -> Tensors:
    """The module's parameters as plain tensors sharing their storage (updated in place)."""
    return {name: t.detach() for name, t in module.named_parameters()}


class _Compiled:
    """What both compiled agents share: running the graph, its first compile, the
    fallback to the autograd update."""

    backend = "compiled"
    compile_s: float | None = None  # the first update's time: tracing and compiling
    _broken = False  # compiling failed: the autograd update from then on
    updates: int
    device: torch.device
    _optims: dict[str, torch.optim.Optimizer]
    _betas: torch.Tensor  # (1, 2) float64: Adam's beta1, beta2, on the device

    def _run(self, fn: Callable[..., tuple[torch.Tensor, torch.Tensor]], *args: Any
             ) -> torch.Tensor | None:
        """``fn``'s compiled graph on ``args``, then the step count of each Adam that
        stepped + 1 (the critic's by its ``ok``, the others' by the update's); the
        metrics row for :meth:`~learner.agent.Agent._record_row`, or None where
        compiling failed (after a warning), and from then on."""
        if self._broken:
            return None
        t0 = time.perf_counter()
        if self.compile_s is None:
            log.info("%s: compiling the update graph (the first update: tens of seconds "
                     "once, the learner is silent meanwhile)", fn.__name__)
        try:
            row, ok_q = _GRAPHS[fn](*args)
        except torch._dynamo.exc.BackendCompilerFailed as exc:
            reason = str(exc).strip().splitlines()[0]
            warnings.warn(f"learner.backend = compiled: torch.compile failed ({reason}); "
                          "using the autograd update", RuntimeWarning, stacklevel=3)
            self._broken = True
            return None
        if self.compile_s is None:
            self.compile_s = time.perf_counter() - t0
            log.info("%s: the first update (compiling its graph) took %.1f s", fn.__name__,
                     self.compile_s)
        for k, o in self._optims.items():
            torch._foreach_add_([s["step"] for s in o.state.values()],
                                ok_q if k == "critic" else row[-1])
        return row

    def _bias(self) -> torch.Tensor:
        """``(1 - beta1^t, sqrt(1 - beta2^t))`` for the critic's (row 0) and the actor's
        (row 1; alpha's Adam steps with it) next step ``t``, from their step counts on the
        device (a skipped step does not count; no host sync), in float64 like the host's
        powers fused Adam takes."""
        steps = torch.stack([adam_state(self._optims[k])[0]["step"] for k in ("critic", "actor")])
        bias = 1.0 - self._betas ** (steps.double() + 1.0)[:, None]
        bias[:, 1].sqrt_()
        return bias.float()


class CompiledSAC(_Compiled, SAC):
    """:class:`learner.sac.SAC` with :func:`sac_update` compiled as its update."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACSection, device: str = "cpu"
                 ) -> None:
        super().__init__(obs_dim, act_dim, cfg, device)
        self._params = {"actor": _tensors(self.actor), "critic": _tensors(self.critic),
                        "critic_target": _tensors(self.critic_target),
                        "log_alpha": self.log_alpha.detach()}
        self._consts = torch.tensor([cfg.gamma, cfg.tau, cfg.target_entropy, cfg.lr_critic,
                                     cfg.lr_actor, cfg.lr_alpha], device=self.device)
        self._betas = torch.tensor([ADAM_BETAS], dtype=torch.float64, device=self.device)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        n = batch["obs"].shape[0]
        # the autograd backend's draws, in its order: a' ~ pi(.|s'), then a~ ~ pi(.|s)
        eps = tuple(torch.randn(n, self.act_dim, device=self.device) for _ in range(2))
        opt = {k: moments(o) for k, o in self._optims.items()}
        stats = self._run(sac_update, self.actor, self.critic, self._params, opt, batch, eps,
                          self._bias(), self._consts, self.autotune)
        return SAC.update(self, batch) if stats is None else self._record_row(stats)


class CompiledDDPG(_Compiled, DDPG):
    """:class:`learner.ddpg.DDPG` with :func:`ddpg_update` compiled as its update."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: DDPGSection, device: str = "cpu"
                 ) -> None:
        super().__init__(obs_dim, act_dim, cfg, device)
        self._params = {k: _tensors(m) for k, m in self._nets.items()}
        self._consts = torch.tensor([cfg.gamma, cfg.tau, cfg.lr_critic, cfg.lr_actor],
                                    device=self.device)
        self._betas = torch.tensor([ADAM_BETAS], dtype=torch.float64, device=self.device)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        opt = {k: moments(o) for k, o in self._optims.items()}
        stats = self._run(ddpg_update, self.actor, self.critic, self._params, opt, batch,
                          self._bias(), self._consts)
        return DDPG.update(self, batch) if stats is None else self._record_row(stats)
