"""An exported policy: actor weights plus the observation / action spec, in pure numpy.

The learner exports one of these (``learner``'s ``Agent.export_policy()``) and broadcasts
it; actors and evaluation act with it without torch and without any learner code.

Weight naming (every array float32, torch ``nn.Linear`` layout ``weight (out, in)``):

- ``hidden.{i}.weight`` ``(hidden[i], in_i)`` and ``hidden.{i}.bias`` ``(hidden[i],)``
  for ``i = 0 .. len(hidden) - 1``, where ``in_0 = obs_dim`` and ``in_i = hidden[i-1]``;
  each is followed by ``activation``.
- ``mu.weight`` ``(act_dim, hidden[-1])``, ``mu.bias`` ``(act_dim,)``: the pre-tanh
  action (SAC: the Gaussian mean; DDPG: the deterministic action).
- SAC only: ``log_std.weight`` ``(act_dim, hidden[-1])``, ``log_std.bias`` ``(act_dim,)``,
  clamped to ``[log_std_min, log_std_max]`` before use.

Acting: SAC deterministic is ``tanh(mu)``, stochastic ``tanh(mu + exp(log_std) * eps)``
with ``eps ~ N(0, I)``. DDPG is ``tanh(mu)`` plus exploration noise (``noise``: Gaussian
``{"kind": "gaussian", "std": s}`` or Ornstein-Uhlenbeck
``{"kind": "ou", "std": s, "theta": th}``, one step per call), clipped to ``[-1, 1]``.
Actions are normalised to ``[-1, 1]``; the env maps them to (v, w).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "zenav-policy/1"
ALGOS = ("sac", "ddpg")
ACTIVATIONS = ("relu", "elu", "tanh")
META_KEY = "__meta__"


class PolicyError(ValueError):
    """An exported policy, its file or an observation passed to it is malformed."""


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


def _elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0)))


_ACT_FN = {"relu": _relu, "elu": _elu, "tanh": np.tanh}


def weight_shapes(algo: str, obs_dim: int, act_dim: int,
                  hidden: list[int]) -> dict[str, tuple[int, ...]]:
    """The name -> shape table every policy of this spec must carry (see module doc)."""
    shapes: dict[str, tuple[int, ...]] = {}
    fan_in = obs_dim
    for i, width in enumerate(hidden):
        shapes[f"hidden.{i}.weight"] = (width, fan_in)
        shapes[f"hidden.{i}.bias"] = (width,)
        fan_in = width
    heads = ("mu", "log_std") if algo == "sac" else ("mu",)
    for head in heads:
        shapes[f"{head}.weight"] = (act_dim, fan_in)
        shapes[f"{head}.bias"] = (act_dim,)
    return shapes


class ActionNoise:
    """DDPG exploration noise on actions in ``[-1, 1]``; the result is clipped to it.

    ``spec``: ``{"kind": "none"}``, ``{"kind": "gaussian", "std": s}`` (i.i.d.
    ``N(0, s^2)`` per call) or ``{"kind": "ou", "std": s, "theta": th}``
    (Ornstein-Uhlenbeck, one control step per call: ``x += -th * x + s * N(0, 1)``; its
    state has the shape of the last action batch and restarts at 0 on :meth:`reset`).
    """

    def __init__(self, spec: dict[str, Any]) -> None:
        self.kind = spec.get("kind", "none")
        if self.kind not in ("none", "gaussian", "ou"):
            raise PolicyError(f"noise kind {self.kind!r} is not none, gaussian or ou")
        self.std = float(spec.get("std", 0.0))
        self.theta = float(spec.get("theta", 0.0))
        if not (self.std >= 0.0 and self.theta >= 0.0):
            raise PolicyError(f"noise std and theta must be >= 0, got {spec}")
        self.state: np.ndarray | None = None

    def reset(self) -> None:
        self.state = None

    def __call__(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.kind == "none":
            return action
        eps = rng.standard_normal(action.shape, dtype=np.float32)
        if self.kind == "gaussian":
            return np.clip(action + np.float32(self.std) * eps, -1.0, 1.0)
        if self.state is None or self.state.shape != action.shape:
            self.state = np.zeros(action.shape, np.float32)
        self.state += np.float32(-self.theta) * self.state + np.float32(self.std) * eps
        return np.clip(action + self.state, -1.0, 1.0)


@dataclass(eq=False)
class ExportedPolicy:
    """Actor weights and spec; ``act`` runs in numpy (batch 1 in a few tens of us).

    ``version`` counts learner updates at export time (actors stamp it on transitions);
    ``config_hash`` is ``RunConfig.hash()`` of the run that trained it.
    """

    algo: str
    obs_dim: int
    act_dim: int
    hidden: list[int]
    activation: str
    config_hash: str
    version: int
    weights: dict[str, np.ndarray]
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    noise: dict[str, Any] = field(default_factory=dict)
    _rng: np.random.Generator | None = field(default=None, init=False, repr=False,
                                             compare=False)

    def __post_init__(self) -> None:
        self.hidden = [int(h) for h in self.hidden]
        self._validate()

    def _validate(self) -> None:
        if self.algo not in ALGOS:
            raise PolicyError(f"policy algo {self.algo!r} is not one of {list(ALGOS)}")
        if self.activation not in ACTIVATIONS:
            raise PolicyError(f"policy activation {self.activation!r} is not one of "
                              f"{list(ACTIVATIONS)}")
        if self.obs_dim < 1 or self.act_dim < 1 or not self.hidden or min(self.hidden) < 1:
            raise PolicyError(f"policy dims must be positive: obs_dim={self.obs_dim}, "
                              f"act_dim={self.act_dim}, hidden={self.hidden}")
        expected = weight_shapes(self.algo, self.obs_dim, self.act_dim, self.hidden)
        if set(self.weights) != set(expected):
            raise PolicyError(f"policy weights: expected names {sorted(expected)}, got "
                              f"{sorted(self.weights)}")
        for name, shape in expected.items():
            w = self.weights[name]
            if not isinstance(w, np.ndarray) or w.dtype != np.float32 or w.shape != shape:
                got = (f"{w.dtype} {w.shape}" if isinstance(w, np.ndarray)
                       else type(w).__name__)
                raise PolicyError(f"policy weight {name}: expected float32 {shape}, got {got}")
            if not np.isfinite(w).all():
                raise PolicyError(f"policy weight {name} has non-finite values")
        self._noise = ActionNoise(self.noise)
        # Pre-transposed contiguous copies: x @ W.T without a strided view per call.
        self._layers = [(np.ascontiguousarray(self.weights[f"hidden.{i}.weight"].T),
                         self.weights[f"hidden.{i}.bias"]) for i in range(len(self.hidden))]
        self._mu = (np.ascontiguousarray(self.weights["mu.weight"].T), self.weights["mu.bias"])
        if self.algo == "sac":
            self._log_std = (np.ascontiguousarray(self.weights["log_std.weight"].T),
                             self.weights["log_std.bias"])

    # -- acting -------------------------------------------------------------------------

    def act(self, obs: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """Action(s) in ``[-1, 1]`` for ``obs`` of shape ``(obs_dim,)`` or ``(B, obs_dim)``.

        Returns float32 of shape ``(act_dim,)`` or ``(B, act_dim)``. ``rng`` draws the
        exploration noise when ``deterministic`` is False (default: the policy's own).
        The OU noise state is kept per policy object; call :meth:`reset_noise` at an
        episode start.
        """
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        if single:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise PolicyError(f"obs: expected shape ({self.obs_dim},) or (B, {self.obs_dim}), "
                              f"got {np.shape(obs)}")
        if not np.isfinite(x).all():
            raise PolicyError("obs has non-finite values")
        fn = _ACT_FN[self.activation]
        h = x
        for w_t, b in self._layers:
            h = fn(h @ w_t + b)
        mu = h @ self._mu[0] + self._mu[1]
        if deterministic:
            a = np.tanh(mu)
        else:
            a = self._explore(mu, h, rng if rng is not None else self._default_rng())
        return a[0] if single else a

    def _explore(self, mu: np.ndarray, h: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """SAC: tanh of a Gaussian sample. DDPG: tanh(mu) + noise, clipped to [-1, 1]."""
        if self.algo == "sac":
            log_std = np.clip(h @ self._log_std[0] + self._log_std[1],
                              self.log_std_min, self.log_std_max)
            eps = rng.standard_normal(mu.shape, dtype=np.float32)
            return np.tanh(mu + np.exp(log_std) * eps)
        return self._noise(np.tanh(mu), rng)

    def reset_noise(self) -> None:
        """Restart the Ornstein-Uhlenbeck process at zero (an episode start)."""
        self._noise.reset()

    def _default_rng(self) -> np.random.Generator:
        if self._rng is None:
            self._rng = np.random.default_rng()
        return self._rng

    # -- serialisation ------------------------------------------------------------------

    def meta(self) -> dict[str, Any]:
        """The JSON-able description (everything but the weights)."""
        return {"format": FORMAT, "algo": self.algo, "obs_dim": self.obs_dim,
                "act_dim": self.act_dim, "hidden": list(self.hidden),
                "activation": self.activation, "config_hash": self.config_hash,
                "version": self.version, "log_std_min": self.log_std_min,
                "log_std_max": self.log_std_max, "noise": dict(self.noise)}

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A flat ``name -> float32 array`` dict and a JSON-able meta dict (for the codec)."""
        return dict(self.weights), self.meta()

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> ExportedPolicy:
        """Inverse of :meth:`to_arrays`; validates names, shapes, dtypes and finiteness."""
        if meta.get("format") != FORMAT:
            raise PolicyError(f"policy meta format {meta.get('format')!r}, expected {FORMAT!r}")
        try:
            return cls(algo=meta["algo"], obs_dim=int(meta["obs_dim"]),
                       act_dim=int(meta["act_dim"]), hidden=list(meta["hidden"]),
                       activation=meta["activation"], config_hash=str(meta["config_hash"]),
                       version=int(meta["version"]), weights=dict(arrays),
                       log_std_min=float(meta["log_std_min"]),
                       log_std_max=float(meta["log_std_max"]), noise=dict(meta["noise"]))
        except (KeyError, TypeError) as exc:
            raise PolicyError(f"policy meta is missing or has a bad field: {exc!r}") from None

    def save(self, path: str | Path) -> None:
        """Write ``.npz``: the weights plus ``__meta__`` (UTF-8 JSON as uint8)."""
        arrays, meta = self.to_arrays()
        blob = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with open(path, "wb") as f:  # a file object: np.savez would append ".npz"
            np.savez(f, **arrays, **{META_KEY: blob})

    @classmethod
    def load(cls, path: str | Path) -> ExportedPolicy:
        """Read a file written by :meth:`save` (no pickle)."""
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (OSError, ValueError) as exc:
            raise PolicyError(f"{path}: not a readable policy .npz: {exc}") from None
        if META_KEY not in arrays:
            raise PolicyError(f"{path}: no {META_KEY} entry; not a zenav policy file")
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode())
        return cls.from_arrays(arrays, meta)


__all__ = ["ActionNoise", "ExportedPolicy", "PolicyError", "weight_shapes", "FORMAT"]
