"""The hand-written backend (``learner.backend = "handwritten"``): SAC with MLP backward
passes written by hand and a custom fused Adam, kept here only to be measured against the
autograd backends (``bench/learner_speed.py``).

StackedMLP keeps ``n`` MLPs of equal shape as stacked weights ``(n, in, out)`` (one
``torch.bmm`` per layer evaluates both Q networks), stores every parameter as a view into one
flat tensor, and back-propagates by hand into a preallocated flat gradient buffer; the
optimiser step and the Polyak update are then one kernel each. Only the small actor head and
the tanh-Gaussian use autograd. Its checkpoints hold flat parameters and optimiser moments:
they do not load into the other backends (and theirs not into this one).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from learner.agent import Agent
from protocol.config import SACSection
from protocol.policy import ExportedPolicy

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)

# In-place activations, and their backward from the activation's *output* h, written
# into the incoming gradient g (aten's own backward kernels; a bool-mask masked_fill_ is
# an order of magnitude slower on CPU).
_ACTIVATE = {"relu": torch.relu_, "elu": F.elu_, "tanh": torch.tanh_}
_aten = torch.ops.aten
_BACKWARD_FROM_OUTPUT = {
    "relu": lambda g, h: _aten.threshold_backward.grad_input(g, h, 0.0, grad_input=g),
    "elu": lambda g, h: _aten.elu_backward.grad_input(g, 1.0, 1.0, 1.0, True, h,
                                                      grad_input=g),
    "tanh": lambda g, h: _aten.tanh_backward.grad_input(g, h, grad_input=g),
}


def _check_widths(hidden: list[int], activation: str) -> None:
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden widths must be a non-empty list of positive ints, got {hidden}")
    if activation not in _ACTIVATE:
        raise ValueError(f"activation {activation!r} is not one of {sorted(_ACTIVATE)}")


class StackedMLP(nn.Module):
    """``n`` MLPs ``widths[0] -> ... -> widths[-1]`` with stacked weights, one forward
    for all members, and a hand-written backward pass.

    Layer ``i`` holds ``layer{i}_weight (n, in_i, out_i)`` and ``layer{i}_bias
    (n, 1, out_i)``, all views of :attr:`flat`; their gradients are views of
    :attr:`flat_grad`. ``final_activation`` applies the activation after the last layer
    too (an actor trunk) or not (a critic). Parameters have ``requires_grad=False``:
    autograd never sees them. Build it on its device; ``.to()`` would split the views.
    """

    def __init__(self, n: int, widths: list[int], activation: str,
                 final_activation: bool, device: str | torch.device = "cpu") -> None:
        super().__init__()
        _check_widths(widths[1:], activation)
        self.n, self.widths = n, list(widths)
        self.activation, self.final_activation = activation, final_activation
        shapes = [s for a, b in zip(widths, widths[1:]) for s in ((n, a, b), (n, 1, b))]
        numel = sum(math.prod(s) for s in shapes)
        self.flat = torch.empty(numel, device=device)
        self.flat_grad = torch.zeros(numel, device=device)
        self.weights: list[torch.Tensor] = []
        self.biases: list[torch.Tensor] = []
        self.weight_grads: list[torch.Tensor] = []
        self.bias_grads: list[torch.Tensor] = []
        offset = 0
        for i, shape in enumerate(shapes):
            size = math.prod(shape)
            view = self.flat[offset:offset + size].view(shape)
            grad = self.flat_grad[offset:offset + size].view(shape)
            offset += size
            layer, is_bias = divmod(i, 2)
            bound = 1.0 / math.sqrt(widths[layer])
            with torch.no_grad():
                view.uniform_(-bound, bound)
            name = f"layer{layer}_{'bias' if is_bias else 'weight'}"
            self.register_parameter(name, nn.Parameter(view, requires_grad=False))
            (self.biases if is_bias else self.weights).append(getattr(self, name))
            (self.bias_grads if is_bias else self.weight_grads).append(grad)
        self._activate = _ACTIVATE[activation]
        self._deriv = _BACKWARD_FROM_OUTPUT[activation]

    def _apply(self, fn, recurse=True):  # nn.Module's hook behind .to() / .cuda() / .float()
        raise RuntimeError(f"{type(self).__name__} keeps its parameters as views of one flat "
                           "tensor; build it on its device instead of converting it")

    @torch.no_grad()
    def forward_train(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Outputs ``(n, B, widths[-1])`` for ``x`` ``(B, widths[0])`` (shared by all
        members), and the layer activations :meth:`backward` needs."""
        h = x.unsqueeze(0).expand(self.n, *x.shape)
        acts = [h]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            # bmm then an in-place bias add: baddbmm first copies the broadcast bias into
            # a fresh (cold) output, ~10% slower at 512 wide.
            h = torch.bmm(h, w).add_(b)
            if i < last or self.final_activation:
                self._activate(h)
            acts.append(h)
        return h, acts

    @torch.no_grad()
    def backward(self, acts: list[torch.Tensor], grad_out: torch.Tensor, *,
                 weight_grads: bool = True, input_grad: bool = False) -> torch.Tensor | None:
        """Back-propagate ``grad_out = dL/d output`` ``(n, B, widths[-1])`` through the
        activations of one :meth:`forward_train` call.

        ``weight_grads``: write ``dL/dparams`` into :attr:`flat_grad` (overwriting it).
        ``input_grad``: return ``dL/dx`` ``(B, widths[0])``, summed over members (all
        read the same ``x``). The actor loss needs only the critic's input gradient, so
        the critic's weight gradients are never computed for it.
        """
        g = grad_out
        last = len(self.weights) - 1
        for i in range(last, -1, -1):
            if i < last or self.final_activation:
                g = self._deriv(g.clone() if i == last else g, acts[i + 1])
            if weight_grads:
                torch.bmm(acts[i].transpose(1, 2), g, out=self.weight_grads[i])
                torch.sum(g, dim=1, keepdim=True, out=self.bias_grads[i])
            if i == 0 and not input_grad:
                return None
            w_t = self.weights[i].transpose(1, 2)
            # a width-1 output layer (the Q value): an outer product, cheaper as a multiply
            g = g * w_t if w_t.shape[1] == 1 else torch.bmm(g, w_t)
        return g.sum(0)

    @torch.no_grad()
    def input_grad_selected(self, acts: list[torch.Tensor], grad_out: torch.Tensor,
                            member: torch.Tensor) -> torch.Tensor:
        """``dL/dx`` ``(B, widths[0])`` when sample ``b``'s loss reads only member
        ``member[b]``'s output, with gradient ``grad_out[b]`` ``(B, widths[-1])``.

        That is the clipped double-Q actor loss (``min_k Q_k``): each member
        back-propagates only the rows where it is the minimum, half the matmul work of
        :meth:`backward` with a zero-masked gradient. (``nonzero`` makes this a host
        sync on CUDA; use the masked :meth:`backward` there.)
        """
        dx = torch.zeros(acts[0].shape[1:], dtype=grad_out.dtype, device=grad_out.device)
        last = len(self.weights) - 1
        for k in range(self.n):
            rows = torch.nonzero(member == k).squeeze(1)
            if rows.numel() == 0:
                continue
            g = grad_out.index_select(0, rows)
            for i in range(last, -1, -1):
                if i < last or self.final_activation:
                    g = self._deriv(g, acts[i + 1][k].index_select(0, rows))
                g = g @ self.weights[i][k].t()
            dx.index_add_(0, rows, g)
        return dx

    def copy_from(self, other: StackedMLP) -> None:
        """Copy all parameters from a network of the same shape (a hard target update)."""
        with torch.no_grad():
            self.flat.copy_(other.flat)


class EnsembleCritic(StackedMLP):
    """``n`` Q networks ``Q_k(s, a)`` on ``cat(s, a)``: SAC ``n = 2`` (clipped double Q),
    DDPG ``n = 1``. :meth:`forward` returns ``(n, B)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 n: int = 2, device: str | torch.device = "cpu") -> None:
        super().__init__(n, [obs_dim + act_dim, *hidden, 1], activation,
                         final_activation=False, device=device)
        self.obs_dim, self.act_dim = obs_dim, act_dim

    @torch.no_grad()
    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.forward_train(torch.cat([obs, action], dim=-1))[0].squeeze(-1)


class _Actor(nn.Module):
    """Shared parts of the actors: a :class:`StackedMLP` trunk (``n = 1``, activation
    after every layer) and an autograd ``nn.Linear`` head of width ``head_dim``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 head_dim: int, device: str | torch.device) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.hidden_sizes, self.activation = list(hidden), activation
        self.trunk = StackedMLP(1, [obs_dim, *hidden], activation, final_activation=True,
                                device=device)
        self.head = nn.Linear(hidden[-1], head_dim, device=device)

    def features(self, obs: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Trunk output ``(B, hidden[-1])`` as an autograd leaf, and the trunk activations."""
        h, acts = self.trunk.forward_train(obs)
        return h[0].requires_grad_(), acts

    def trunk_backward(self, feats: torch.Tensor, acts: list[torch.Tensor]) -> None:
        """After autograd filled ``feats.grad``: write the trunk's gradients."""
        self.trunk.backward(acts, feats.grad[None])

    def optim_params(self) -> tuple[list[torch.Tensor], list[torch.Tensor | None]]:
        """Tensors the optimiser updates and where their gradients are (None = ``.grad``)."""
        return ([self.trunk.flat, self.head.weight, self.head.bias],
                [self.trunk.flat_grad, None, None])

    def _export_trunk(self) -> dict[str, np.ndarray]:
        out = {}
        for i, (w, b) in enumerate(zip(self.trunk.weights, self.trunk.biases)):
            out[f"hidden.{i}.weight"] = w[0].detach().t().cpu().numpy().astype(np.float32)
            out[f"hidden.{i}.bias"] = b[0, 0].detach().cpu().numpy().astype(np.float32)
        return out


class SquashedGaussianActor(_Actor):
    """SAC policy: ``a = tanh(u)``, ``u ~ N(mean(s), exp(log_std(s))^2)`` (Haarnoja et al.).

    One head of width ``2 * act_dim`` gives mean and log-std; ``log_std`` is clamped to
    ``[log_std_min, log_std_max]`` (-20, 2 as in the SAC reference code).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 device: str | torch.device = "cpu", log_std_min: float = -20.0,
                 log_std_max: float = 2.0) -> None:
        super().__init__(obs_dim, act_dim, hidden, activation, 2 * act_dim, device)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def gaussian(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)`` of the pre-tanh action, each ``(B, act_dim)``."""
        mean, log_std = self.head(feats).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample_from(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action ``(B, act_dim)`` and its log-probability ``(B,)``.

        ``log pi(a) = log N(u) - sum log(1 - tanh(u)^2)`` with the stable identity
        ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
        """
        mean, log_std = self.gaussian(feats)
        eps = torch.randn_like(mean)
        u = mean + log_std.exp() * eps
        log_n = -0.5 * eps.square() - log_std - _HALF_LOG_2PI
        log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
        return torch.tanh(u), (log_n - log_det).sum(-1)

    @torch.no_grad()
    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``sample_from`` without gradients: action ``(B, act_dim)``, log-prob ``(B,)``."""
        return self.sample_from(self.trunk.forward_train(obs)[0][0])

    @torch.no_grad()
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """``tanh(mean)``, ``(B, act_dim)``."""
        return torch.tanh(self.gaussian(self.trunk.forward_train(obs)[0][0])[0])

    def export_weights(self) -> dict[str, np.ndarray]:
        """float32 numpy copies named as :mod:`protocol.policy` documents."""
        out = self._export_trunk()
        w, b = self.head.weight.detach().cpu().numpy(), self.head.bias.detach().cpu().numpy()
        a = self.act_dim
        out.update({"mu.weight": w[:a].copy(), "mu.bias": b[:a].copy(),
                    "log_std.weight": w[a:].copy(), "log_std.bias": b[a:].copy()})
        return out


class FusedAdam:
    """Adam on ``params`` with learning rate ``lr``.

    ``grads``: where each parameter's gradient lives (e.g. a view of a flat gradient
    buffer); ``None`` (the whole list or an entry) means ``p.grad``, which must be set
    before :meth:`step`.
    """

    def __init__(self, params: list[torch.Tensor], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 grads: list[torch.Tensor | None] | None = None) -> None:
        if not params:
            raise ValueError("FusedAdam needs at least one tensor")
        grads = list(grads) if grads is not None else [None] * len(params)
        if len(grads) != len(params) or any(
                g is not None and g.shape != p.shape for p, g in zip(params, grads)):
            raise ValueError("FusedAdam: grads must match params in number and shape")
        self.params = list(params)
        self.grads = grads
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device)
                      for p in self.params]

    @torch.no_grad()
    def step(self) -> None:
        grads = [p.grad if g is None else g for p, g in zip(self.params, self.grads)]
        torch._foreach_add_(self.steps, 1.0)
        torch._fused_adam_(self.params, grads, self.exp_avg, self.exp_avg_sq, [],
                           self.steps, lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
                           weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

    def zero_grad(self) -> None:
        """Drop the ``.grad`` of autograd-managed parameters (autograd then stores fresh
        gradients instead of adding to old ones)."""
        for p, g in zip(self.params, self.grads):
            if g is None:
                p.grad = None

    def state_dict(self) -> dict[str, Any]:
        return {"lr": self.lr, "betas": list(self.betas), "eps": self.eps,
                "exp_avg": [t.clone() for t in self.exp_avg],
                "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
                "steps": [t.clone() for t in self.steps]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["exp_avg"]) != len(self.params):
            raise ValueError(f"optimiser state has {len(state['exp_avg'])} tensors, this "
                             f"optimiser {len(self.params)}")
        with torch.no_grad():
            for mine, theirs in zip(self.exp_avg + self.exp_avg_sq + self.steps,
                                    state["exp_avg"] + state["exp_avg_sq"] + state["steps"]):
                if mine.shape != theirs.shape:
                    raise ValueError(f"optimiser state shape {tuple(theirs.shape)} does not "
                                     f"match {tuple(mine.shape)}")
                mine.copy_(theirs)
        # lr / betas / eps stay as constructed: a resumed run takes them from its config.


class HandwrittenSAC(Agent):
    """SAC with twin critics, target critics and (optionally) auto-tuned temperature.

    ``cfg`` supplies ``hidden``, ``activation``, learning rates, ``gamma``, ``tau``,
    ``alpha`` (initial or fixed), ``autotune_alpha`` and ``target_entropy``.
    Metrics (means over updates): critic_loss, actor_loss, alpha, alpha_loss, q_mean
    (mean of both Qs on the batch), entropy (``-mean log pi``, nats).
    """

    algo = "sac"
    backend = "handwritten"
    layout = "stacked"  # flat stacked parameters, FusedAdam moments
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
