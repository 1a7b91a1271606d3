"""Actor and critic networks for SAC and DDPG: plain ``nn.Linear`` MLPs, trained by autograd.

Shapes: observations ``(B, obs_dim)``, actions ``(B, act_dim)`` in ``[-1, 1]``.

Every layer is an ``nn.Linear`` with its default initialisation (uniform in
``+-1/sqrt(fan_in)``, as in Stable-Baselines3 and CleanRL). Both learner backends
(``learner.sac`` eager autograd, ``learner.compiled`` one compiled graph per update) train
these same modules, so their checkpoints are interchangeable.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)
ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


def check_hidden(hidden: list[int], activation: str) -> None:
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden widths must be a non-empty list of positive ints, got {hidden}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation {activation!r} is not one of {sorted(ACTIVATIONS)}")


def mlp(widths: list[int], activation: str, final_activation: bool,
        device: str | torch.device = "cpu") -> nn.Sequential:
    """``widths[0] -> ... -> widths[-1]``, the activation after every layer but the last
    (and after the last too with ``final_activation``: an actor trunk)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths, widths[1:])):
        layers.append(nn.Linear(a, b, device=device))
        if i < len(widths) - 2 or final_activation:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


class Critic(nn.Module):
    """``n`` Q networks ``Q_k(s, a)`` on ``cat(s, a)``: SAC ``n = 2`` (clipped double Q),
    DDPG ``n = 1``. ``forward`` returns ``(n, B)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 n: int = 2, device: str | torch.device = "cpu") -> None:
        super().__init__()
        check_hidden(hidden, activation)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.qs = nn.ModuleList(mlp([obs_dim + act_dim, *hidden, 1], activation, False, device)
                                for _ in range(n))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action], dim=-1)
        return torch.stack([q(x).squeeze(-1) for q in self.qs])


class SquashedGaussianActor(nn.Module):
    """SAC policy: ``a = tanh(u)``, ``u ~ N(mean(s), exp(log_std(s))^2)`` (Haarnoja et al.).

    An MLP trunk (activation after every layer) and one head of width ``2 * act_dim``
    for mean and log-std; ``log_std`` is clamped to ``[log_std_min, log_std_max]``
    (-20, 2 as in the SAC reference code).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 device: str | torch.device = "cpu", log_std_min: float = -20.0,
                 log_std_max: float = 2.0) -> None:
        super().__init__()
        check_hidden(hidden, activation)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.trunk = mlp([obs_dim, *hidden], activation, True, device)
        self.head = nn.Linear(hidden[-1], 2 * act_dim, device=device)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def gaussian(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)`` of the pre-tanh action, each ``(B, act_dim)``."""
        mean, log_std = self.head(self.trunk(obs)).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def forward(self, obs: torch.Tensor, eps: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action ``(B, act_dim)`` and its log-probability ``(B,)`` for
        the standard normal draw ``eps`` ``(B, act_dim)`` (drawn here when None).

        ``log pi(a) = log N(u) - sum log(1 - tanh(u)^2)`` with the stable identity
        ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
        """
        mean, log_std = self.gaussian(obs)
        if eps is None:
            eps = torch.randn_like(mean)
        u = mean + log_std.exp() * eps
        log_n = -0.5 * eps.square() - log_std - _HALF_LOG_2PI
        log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
        return torch.tanh(u), (log_n - log_det).sum(-1)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """``tanh(mean)``, ``(B, act_dim)``."""
        return torch.tanh(self.gaussian(obs)[0])

    def export_weights(self) -> dict[str, np.ndarray]:
        """float32 numpy copies named as :mod:`protocol.policy` documents."""
        out = _export_trunk(self.trunk)
        w, b = self.head.weight.detach().cpu().numpy(), self.head.bias.detach().cpu().numpy()
        a = self.act_dim
        out.update({"mu.weight": w[:a].copy(), "mu.bias": b[:a].copy(),
                    "log_std.weight": w[a:].copy(), "log_std.bias": b[a:].copy()})
        return out


class DeterministicActor(nn.Module):
    """DDPG policy (Tai et al. 2017): ``a = tanh(mu(s))``, ``(B, act_dim)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 device: str | torch.device = "cpu") -> None:
        super().__init__()
        check_hidden(hidden, activation)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.trunk = mlp([obs_dim, *hidden], activation, True, device)
        self.head = nn.Linear(hidden[-1], act_dim, device=device)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.trunk(obs)))

    def export_weights(self) -> dict[str, np.ndarray]:
        out = _export_trunk(self.trunk)
        out["mu.weight"] = self.head.weight.detach().cpu().numpy().copy()
        out["mu.bias"] = self.head.bias.detach().cpu().numpy().copy()
        return out


def _export_trunk(trunk: nn.Sequential) -> dict[str, np.ndarray]:
    out = {}
    for i, layer in enumerate(linears(trunk)):
        out[f"hidden.{i}.weight"] = layer.weight.detach().cpu().numpy().astype(np.float32)
        out[f"hidden.{i}.bias"] = layer.bias.detach().cpu().numpy().astype(np.float32)
    return out
