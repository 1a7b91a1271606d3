"""Actor and critic networks for SAC and DDPG, with hand-written MLP backward passes.

Shapes: observations ``(B, obs_dim)``, actions ``(B, act_dim)`` in ``[-1, 1]``.

Why not plain ``nn.Sequential`` + autograd: at the paper's batch of 128 the matmuls are
small, and on a CPU autograd's bookkeeping and the fresh gradient tensors it allocates on
every step cost about as much as the arithmetic. :class:`StackedMLP` therefore keeps
``n`` MLPs of equal shape as stacked weights ``(n, in, out)`` (one ``torch.bmm`` per
layer evaluates all members, e.g. both Q networks at once), stores every parameter as a
view into one flat tensor, and back-propagates by hand, writing gradients into a
preallocated flat buffer. The optimiser step and the Polyak update are then one kernel
each. Only the small actor heads and the tanh-Gaussian use autograd. ``tests/test_sac.py``
checks every gradient against autograd on a plain-tensor reference.

Every layer is initialised like ``nn.Linear`` (uniform in ``+-1/sqrt(fan_in)``), as in
Stable-Baselines3 and CleanRL.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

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


class DeterministicActor(_Actor):
    """DDPG policy (Tai et al. 2017): ``a = tanh(mu(s))``, ``(B, act_dim)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], activation: str,
                 device: str | torch.device = "cpu") -> None:
        super().__init__(obs_dim, act_dim, hidden, activation, act_dim, device)

    def action_from(self, feats: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(feats))

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action_from(self.trunk.forward_train(obs)[0][0])

    def export_weights(self) -> dict[str, np.ndarray]:
        out = self._export_trunk()
        out["mu.weight"] = self.head.weight.detach().cpu().numpy().copy()
        out["mu.bias"] = self.head.bias.detach().cpu().numpy().copy()
        return out
