"""The interface every learning algorithm offers, and the pieces SAC and DDPG share.

An :class:`Agent` is updated from minibatches (``ReplayBuffer.sample_torch`` output),
acts from numpy observations, exports its actor as a :class:`protocol.policy.ExportedPolicy`
(with the run's observation / action spec: :meth:`Agent.export_for`) and round-trips
through ``state_dict`` for checkpoints.

Host syncs: ``update`` never calls ``.item()``; it returns detached 0-d tensors and adds
them to a running sum on the device. :meth:`Agent.metrics` syncs once and returns the
means since its previous call.

The update guard: an update whose losses or gradients are not all finite changes nothing
(parameters, Adam moments and step counts, targets, log alpha stay bit for bit), adds
nothing to the metrics and is counted in ``skipped_updates``; it still counts in
``updates`` (an attempt: the update-to-data ratio and policy versions go by attempts).
The check is a 0-d ``ok`` tensor on the device, so the guard costs no host sync. Each
step is checked on what it has computed so far: the critic step on the critic loss and
its gradients; the actor step (and alpha, Polyak) on those and the actor loss and its
gradients, computed on the already-stepped critic. So a non-finite *actor* loss after a
finite critic step leaves that critic step in place (undoing an Adam step is not exact
without a copy of the critic): the update is then counted as skipped, and its critic
Adam has stepped once more than the actor's.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import math
import warnings
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch
from torch import nn

from deploy.runtime.config import RunConfig
from deploy.runtime.policy_spec import run_lineage, spec_from_config
from protocol.policy import ExportedPolicy


def resolve_device(device: str) -> torch.device:
    """``"cpu"`` or ``"cuda"``; CUDA falls back to CPU (with a warning) when unavailable."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r} is not 'cpu' or 'cuda'")
    if device == "cuda" and not torch.cuda.is_available():
        warnings.warn("learner.device = cuda but CUDA is not available; using the CPU",
                      RuntimeWarning, stacklevel=3)
        return torch.device("cpu")
    return torch.device(device)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt() parameters
_kept = False


def keep_freed_memory() -> None:
    """Make glibc's malloc keep freed memory for the next allocation (once per process).

    An update allocates its activations and gradients afresh (MBs at 512 wide), and by
    default glibc hands blocks over 128 KiB back to the kernel when freed, so the next
    update faults every page in again and the kernel zeroes it: ~1,800 page faults per
    512x512x512 update of the compiled backend, ~15 % of its time. Blocks up to 32 MiB
    now come from the heap, which shrinks only past 1 GiB free. No-op without glibc.
    """
    global _kept
    if _kept:
        return
    _kept = True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)
        libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, musl): leave it
        pass


class Agent(ABC):
    """Common interface of :class:`learner.sac.SAC` and :class:`learner.ddpg.DDPG`.

    Subclasses set ``algo``, ``actor`` and the ``metric_names`` they record, and list
    the networks / optimisers that make up their state in ``_nets`` / ``_optims``.
    """

    algo: str
    backend: str  # learner.backend: how update() computes gradients
    layout = "linear"  # parameter layout in checkpoints: nn.Linear modules, torch.optim.Adam
    metric_names: tuple[str, ...]
    actor: nn.Module
    cfg: Any  # the algorithm's config section (SACSection / DDPGSection)

    def __init__(self, obs_dim: int, act_dim: int, device: str) -> None:
        if obs_dim < 1 or act_dim < 1:
            raise ValueError(f"obs_dim and act_dim must be positive, got {obs_dim}, {act_dim}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.device = resolve_device(device)
        keep_freed_memory()
        self.updates = 0  # attempted updates, skipped ones included
        # sums of each metric over the finite updates, and (last) their count
        self._metric_sum = torch.zeros(len(self.metric_names) + 1, device=self.device)
        self._metrics_from = 0  # self.updates at the last metrics() call
        self._skipped = 0  # skipped updates before _metrics_from
        self._nets: dict[str, nn.Module] = {}
        self._optims: dict[str, torch.optim.Optimizer] = {}

    # -- the interface ------------------------------------------------------------------

    @abstractmethod
    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step on a minibatch (``obs, next_obs (B, obs_dim)``,
        ``action (B, act_dim)``, ``reward (B,)``, ``terminated (B,)``); returns the step's
        metrics as detached 0-d tensors (no host sync)."""

    @abstractmethod
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Action(s) in ``[-1, 1]`` (float32, ``(act_dim,)`` or ``(B, act_dim)``)."""

    @abstractmethod
    def export_policy(self, config_hash: str = "", version: int | None = None) -> ExportedPolicy:
        """The actor alone, as numpy weights (``version`` defaults to ``updates``), without
        a spec: :meth:`export_for` is what files and broadcasts carry."""

    def export_for(self, cfg: RunConfig, version: int | None = None,
                   config_hash: str | None = None, lineage: str | None = None
                   ) -> ExportedPolicy:
        """The actor with the spec of the run ``cfg`` configures (its sensor and action
        mapping), stamped with ``cfg.hash()`` (or ``config_hash``) and
        :func:`~deploy.runtime.policy_spec.run_lineage` (or ``lineage``)."""
        policy = self.export_policy(cfg.hash() if config_hash is None else config_hash,
                                    version=version)
        return policy.with_spec(*spec_from_config(cfg),
                                lineage=run_lineage(cfg) if lineage is None else lineage)

    def reset_noise(self) -> None:
        """Restart stateful exploration noise (an episode start); a no-op by default."""

    def spec(self) -> dict[str, Any]:
        """What a checkpoint or exported policy must match: algo, dims, network shape and
        parameter layout (the backend that wrote it is informational)."""
        return {"algo": self.algo, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "hidden": list(self.cfg.hidden), "activation": self.cfg.activation,
                "layout": self.layout, "backend": self.backend}

    def metrics(self) -> dict[str, float]:
        """Means of the recorded metrics over the finite updates since the last call, and
        ``updates_skipped`` (all so far); one host sync; {} if no update since. Where
        every update since was skipped, only ``updates_skipped``: never a non-finite
        value."""
        attempted = self.updates - self._metrics_from
        if attempted == 0:
            return {}
        *sums, n_ok = self._metric_sum.tolist()
        self._metric_sum.zero_()
        self._metrics_from = self.updates
        self._skipped += attempted - round(n_ok)
        out = {"updates_skipped": self._skipped}
        if n_ok:
            out.update({k: v / n_ok for k, v in zip(self.metric_names, sums)})
        return out

    @property
    def skipped_updates(self) -> int:
        """Updates the guard skipped (non-finite loss or gradient), all so far; syncs."""
        return self._skipped + (self.updates - self._metrics_from
                                - round(float(self._metric_sum[-1])))

    def state_dict(self) -> dict[str, Any]:
        """Networks (incl. targets), optimisers and counters; tensors and plain types only."""
        return {"algo": self.algo, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "updates": self.updates, "skipped_updates": self.skipped_updates,
                "nets": {k: m.state_dict() for k, m in self._nets.items()},
                "optims": {k: o.state_dict() for k, o in self._optims.items()},
                "extra": self._extra_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output (same algo, dims and network sizes)."""
        for key, mine in (("algo", self.algo), ("obs_dim", self.obs_dim),
                          ("act_dim", self.act_dim)):
            if state[key] != mine:
                raise ValueError(f"agent state has {key}={state[key]!r}, this agent "
                                 f"{key}={mine!r}")
        for k, m in self._nets.items():
            m.load_state_dict(state["nets"][k])
        for k, o in self._optims.items():
            # lr / betas / eps stay as constructed: a resumed run takes them from its config
            kept = [{h: g[h] for h in ("lr", "betas", "eps")} for g in o.param_groups]
            o.load_state_dict(state["optims"][k])
            for g, h in zip(o.param_groups, kept):
                g.update(h)
        self._load_extra_state(state["extra"])
        self.updates = self._metrics_from = int(state["updates"])
        self._skipped = int(state.get("skipped_updates", 0))  # older checkpoints: none
        self._metric_sum.zero_()

    # -- helpers for subclasses ---------------------------------------------------------

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        pass

    def _record(self, values: list[torch.Tensor], ok: torch.Tensor) -> dict[str, torch.Tensor]:
        """Add one update's metrics (0-d tensors) to the running sum where ``ok``; returns
        them, zeros for a skipped update."""
        stacked = torch.stack([v.detach().float() for v in values] + [ok.float()])
        return self._record_row(torch.where(ok, stacked, 0.0))

    def _record_row(self, row: torch.Tensor) -> dict[str, torch.Tensor]:
        """Add ``row`` (the metrics, zeros where skipped, then ``ok`` as 0. / 1.)."""
        self._metric_sum += row
        self.updates += 1
        return dict(zip(self.metric_names, row.unbind()))

    def _obs_tensor(self, obs: np.ndarray) -> tuple[torch.Tensor, bool]:
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        if x.shape[-1:] != (self.obs_dim,) or x.ndim > 2:
            raise ValueError(f"obs: expected shape ({self.obs_dim},) or (B, {self.obs_dim}), "
                             f"got {x.shape}")
        t = torch.from_numpy(x[None] if single else x).to(self.device)
        return t, single


ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8  # Kingma & Ba, torch's defaults


def make_adam(params: list[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam (bias-corrected, no weight decay), fused: one kernel for all of ``params``
    per step."""
    return torch.optim.Adam(params, lr=lr, betas=ADAM_BETAS, eps=ADAM_EPS, fused=True)


def grads_finite(loss: torch.Tensor, opt: torch.optim.Optimizer) -> torch.Tensor:
    """0-d bool: ``loss`` and the gradients of ``opt``'s parameters are all finite (the
    max-norm keeps inf and NaN and cannot overflow)."""
    grads = [p.grad for p in opt.param_groups[0]["params"]]
    return torch.isfinite(torch.stack([loss.detach(), *torch._foreach_norm(grads, math.inf)])
                          ).all()


def guarded_step(opt: torch.optim.Optimizer, ok: torch.Tensor) -> None:
    """``opt.step()`` unless ``ok`` is False, decided on the device: fused Adam takes
    GradScaler's ``found_inf`` and then leaves parameters, moments and step count as
    they were."""
    opt.found_inf = (~ok).float()
    opt.step()


def frozen_copy(module: nn.Module) -> nn.Module:
    """A target network: a deep copy with gradients off."""
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target
