"""Adam over a fixed list of tensors, one fused kernel per step.

``torch.optim.Adam(fused=True)`` runs the same kernel (``torch._fused_adam_``), but its
``step()`` re-discovers parameters, state and devices in Python on every call, which at
batch 128 costs about as much as the kernel itself. This class fixes the tensor lists
once. The update is the standard Adam of Kingma & Ba (bias-corrected, no weight decay),
bit-identical to ``torch.optim.Adam`` (``tests/test_sac.py`` checks it).

Gradients are read from ``grads`` (explicit tensors, e.g. views of a flat gradient
buffer) or, by default, from each parameter's ``.grad``.
"""

from __future__ import annotations

from typing import Any

import torch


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
