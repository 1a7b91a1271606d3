"""An exported policy: actor weights plus the observation / action spec, in pure numpy.

The learner exports one of these (``learner``'s ``Agent.export_for(cfg)``) and broadcasts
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

What it takes to drive one (format ``zenav-policy/2``; the ``__meta__`` of a file, the
``meta`` of a ``PolicyWeights`` message): ``observation`` (:class:`ObservationSpec`: the
range source, beams, laser geometry and, for camera policies, the camera and its scan
memory), ``action`` (:class:`ActionSpec`: how ``[-1, 1]`` maps to m/s and rad/s, and the
control period) and ``lineage`` (how the weights were made, e.g. ``"DAgger from
laser-env2-sector into camera-env2-sector"``). ``zenav-policy/1`` files (no spec) still
load, with ``observation`` and ``action`` None: whoever drives one must supply them
(``zenav eval`` reads the run's ``config.toml`` beside it, or ``zenav upgrade-policy``
writes a ``zenav-policy/2`` copy).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol.spaces import ACT_DIM, obs_dim as layout_obs_dim

FORMAT = "zenav-policy/2"
FORMAT_V1 = "zenav-policy/1"
"""The first format: weights and network only, no observation / action spec."""
SOURCES = ("laser", "camera")
ALGOS = ("sac", "ddpg")
ACTIVATIONS = ("relu", "elu", "tanh")
META_KEY = "__meta__"


class PolicyError(ValueError):
    """An exported policy, its file or an observation passed to it is malformed."""


# -- the spec: what a policy sees and how its actions move the robot ----------------------

_KINDS = {"int": int, "float": float}


def _number(where: str, value: Any, kind: type) -> int | float:
    """``value`` as ``kind`` (int: an int; float: an int or float, finite), else PolicyError."""
    ok = isinstance(value, int) if kind is int else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok:
        raise PolicyError(f"{where}: expected {kind.__name__}, got {type(value).__name__} "
                          f"{value!r}")
    if not math.isfinite(value):
        raise PolicyError(f"{where}: must be finite, got {value!r}")
    return kind(value)


class _Section:
    """A flat spec section of int / float fields: coerced and checked on construction,
    read from and written to a JSON-able dict."""

    WHERE = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            object.__setattr__(self, f.name, _number(f"{self.WHERE}.{f.name}",
                                                     getattr(self, f.name), _KINDS[f.type]))
        for ok, message in self._rules():
            if not ok:
                raise PolicyError(f"{self.WHERE}: {message}")

    def _rules(self) -> list[tuple[bool, str]]:
        return []

    def to_dict(self) -> dict[str, int | float]:
        return asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, data: Any):
        if not isinstance(data, dict):
            raise PolicyError(f"{cls.WHERE}: expected a map, got {type(data).__name__}")
        names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
        if set(data) != set(names):
            raise PolicyError(f"{cls.WHERE}: expected the fields {names}, got {sorted(data)}")
        return cls(**data)


@dataclass(frozen=True)
class LaserSpec(_Section):
    """The ranges' geometry, laser or pseudo-laser: ``n_beams`` beams spread over
    ``fov_deg`` degrees, right to left (a camera policy's scan memory spans it too), each
    the minimum of ``rays_per_beam`` rays across its sector, clipped to
    ``[range_min_m, range_max_m]`` m; the observation holds ranges / ``range_max_m``."""

    WHERE = "observation.laser"
    fov_deg: float
    rays_per_beam: int
    range_min_m: float
    range_max_m: float

    def _rules(self) -> list[tuple[bool, str]]:
        return [(0.0 < self.fov_deg <= 360.0, f"fov_deg {self.fov_deg} is not in (0, 360]"),
                (self.rays_per_beam >= 1, f"rays_per_beam {self.rays_per_beam} is below 1"),
                (0.0 <= self.range_min_m < self.range_max_m,
                 f"needs 0 <= range_min_m < range_max_m, got {self.range_min_m}, "
                 f"{self.range_max_m}")]


@dataclass(frozen=True)
class CameraSpec(_Section):
    """A camera policy's camera: ``width`` x ``height`` pixels, ``hfov_deg`` degrees
    wide, ``columns_per_beam`` image columns per pseudo-laser beam (their minimum), and
    ``memory_s``: seconds its hits are remembered to observe a scan over the laser's
    ``fov_deg`` (0: the camera's own beams)."""

    WHERE = "observation.camera"
    width: int
    height: int
    hfov_deg: float
    columns_per_beam: int
    memory_s: float

    def _rules(self) -> list[tuple[bool, str]]:
        return [(self.width >= 1 and self.height >= 1,
                 f"image {self.width} x {self.height} is empty"),
                (0.0 < self.hfov_deg < 180.0, f"hfov_deg {self.hfov_deg} is not in (0, 180)"),
                (self.columns_per_beam >= 1,
                 f"columns_per_beam {self.columns_per_beam} is below 1"),
                (self.memory_s >= 0.0, f"memory_s {self.memory_s} is negative")]


@dataclass(frozen=True)
class ActionSpec(_Section):
    """How an action in ``[-1, 1]^2`` moves the robot: linear speed ``v_min`` (at -1) to
    ``v_max`` (at +1) m/s, angular speed ``+-w_max`` rad/s (CCW positive), each action
    held for ``control_dt_s`` seconds."""

    WHERE = "action"
    v_min: float
    v_max: float
    w_max: float
    control_dt_s: float

    def _rules(self) -> list[tuple[bool, str]]:
        return [(self.v_min <= self.v_max, f"v_min {self.v_min} exceeds v_max {self.v_max}"),
                (self.w_max >= 0.0, f"w_max {self.w_max} is negative"),
                (self.control_dt_s > 0.0, f"control_dt_s {self.control_dt_s} is not positive")]


@dataclass(frozen=True)
class ObservationSpec:
    """What a policy sees: ``n_beams`` ranges from the ``source`` (``laser`` or
    ``camera``: the depth network's pseudo-laser), shaped by ``laser``; ``camera`` for a
    camera policy only (None for a laser policy). The observation vector is
    ``protocol.spaces.obs_dim(n_beams)`` long."""

    source: str
    n_beams: int
    laser: LaserSpec
    camera: CameraSpec | None = None

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise PolicyError(f"observation.source {self.source!r} is not one of "
                              f"{list(SOURCES)}")
        n = _number("observation.n_beams", self.n_beams, int)
        if n < 1:
            raise PolicyError(f"observation.n_beams {n} is below 1")
        object.__setattr__(self, "n_beams", n)
        if not isinstance(self.laser, LaserSpec):
            raise PolicyError("observation.laser: expected a LaserSpec")
        if (self.source == "camera") != isinstance(self.camera, CameraSpec):
            raise PolicyError(f"observation.camera: a {self.source} policy "
                              + ("needs one" if self.source == "camera" else "has none"))

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "n_beams": self.n_beams, "laser": self.laser.to_dict(),
                "camera": None if self.camera is None else self.camera.to_dict()}

    @classmethod
    def from_dict(cls, data: Any) -> ObservationSpec:
        names = ["source", "n_beams", "laser", "camera"]
        if not isinstance(data, dict) or set(data) != set(names):
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise PolicyError(f"observation: expected the fields {names}, got {got}")
        camera = None if data["camera"] is None else CameraSpec.from_dict(data["camera"])
        return cls(source=data["source"], n_beams=data["n_beams"],
                   laser=LaserSpec.from_dict(data["laser"]), camera=camera)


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
    ``config_hash`` is ``RunConfig.hash()`` of the run that trained it. ``observation``,
    ``action`` and ``lineage`` say how to drive it (module doc); they come together, and
    only a policy that has them can be saved or sent (:meth:`with_spec` adds them to a
    bare agent export or a ``zenav-policy/1`` file).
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
    observation: ObservationSpec | None = None
    action: ActionSpec | None = None
    lineage: str = ""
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
        self._validate_spec()
        self._noise = ActionNoise(self.noise)
        # Pre-transposed contiguous copies: x @ W.T without a strided view per call.
        self._layers = [(np.ascontiguousarray(self.weights[f"hidden.{i}.weight"].T),
                         self.weights[f"hidden.{i}.bias"]) for i in range(len(self.hidden))]
        self._mu = (np.ascontiguousarray(self.weights["mu.weight"].T), self.weights["mu.bias"])
        if self.algo == "sac":
            self._log_std = (np.ascontiguousarray(self.weights["log_std.weight"].T),
                             self.weights["log_std.bias"])

    def _validate_spec(self) -> None:
        if self.observation is None and self.action is None and not self.lineage:
            return  # no spec (yet)
        if not isinstance(self.observation, ObservationSpec) or not isinstance(
                self.action, ActionSpec):
            raise PolicyError("policy spec: observation (ObservationSpec) and action "
                              "(ActionSpec) come together")
        if not isinstance(self.lineage, str) or not self.lineage.strip():
            raise PolicyError("policy lineage: a non-empty string saying how the weights "
                              "were made")
        want = layout_obs_dim(self.observation.n_beams)
        if (self.obs_dim, self.act_dim) != (want, ACT_DIM):
            raise PolicyError(f"policy dims obs_dim={self.obs_dim}, act_dim={self.act_dim} "
                              f"do not fit its spec: {self.observation.n_beams} beams make "
                              f"{want} observations, actions are {ACT_DIM}")

    def with_spec(self, observation: ObservationSpec, action: ActionSpec,
                  lineage: str) -> ExportedPolicy:
        """This policy (same weights, version, hash) with the given spec and lineage."""
        return replace(self, observation=observation, action=action, lineage=lineage)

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
        """The JSON-able description (everything but the weights), ``zenav-policy/2``;
        PolicyError for a policy without a spec."""
        if self.observation is None or self.action is None:
            raise PolicyError("policy without an observation / action spec (a bare agent "
                              "export or a zenav-policy/1 file): with_spec() first; a "
                              "policy is saved or sent only with what it takes to drive it")
        return {"format": FORMAT, "algo": self.algo, "obs_dim": self.obs_dim,
                "act_dim": self.act_dim, "hidden": list(self.hidden),
                "activation": self.activation, "config_hash": self.config_hash,
                "version": self.version, "log_std_min": self.log_std_min,
                "log_std_max": self.log_std_max, "noise": dict(self.noise),
                "observation": self.observation.to_dict(), "action": self.action.to_dict(),
                "lineage": self.lineage}

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A flat ``name -> float32 array`` dict and a JSON-able meta dict (for the codec)."""
        return dict(self.weights), self.meta()

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> ExportedPolicy:
        """Inverse of :meth:`to_arrays`; validates names, shapes, dtypes, finiteness and
        the spec. A ``zenav-policy/1`` meta gives a policy without a spec."""
        if not isinstance(meta, dict):
            raise PolicyError(f"policy meta: expected a map, got {type(meta).__name__}")
        fmt = meta.get("format")
        if fmt not in (FORMAT, FORMAT_V1):
            raise PolicyError(f"policy meta format {fmt!r}, expected {FORMAT!r} (or the "
                              f"older {FORMAT_V1!r})")
        try:
            spec = {} if fmt == FORMAT_V1 else {
                "observation": ObservationSpec.from_dict(meta["observation"]),
                "action": ActionSpec.from_dict(meta["action"]), "lineage": meta["lineage"]}
            return cls(algo=meta["algo"], obs_dim=int(meta["obs_dim"]),
                       act_dim=int(meta["act_dim"]), hidden=list(meta["hidden"]),
                       activation=meta["activation"], config_hash=str(meta["config_hash"]),
                       version=int(meta["version"]), weights=dict(arrays),
                       log_std_min=float(meta["log_std_min"]),
                       log_std_max=float(meta["log_std_max"]), noise=dict(meta["noise"]),
                       **spec)
        except (KeyError, TypeError) as exc:
            raise PolicyError(f"policy meta is missing or has a bad field: {exc!r}") from None

    def save(self, path: str | Path) -> None:
        """Write ``.npz``: the weights plus ``__meta__`` (UTF-8 JSON as uint8); only a
        policy with a spec (:meth:`meta`)."""
        arrays, meta = self.to_arrays()
        blob = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with open(path, "wb") as f:  # a file object: np.savez would append ".npz"
            np.savez(f, **arrays, **{META_KEY: blob})

    @classmethod
    def load(cls, path: str | Path) -> ExportedPolicy:
        """Read a file written by :meth:`save` (no pickle); a ``zenav-policy/1`` file
        loads without a spec."""
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (OSError, ValueError) as exc:
            raise PolicyError(f"{path}: not a readable policy .npz: {exc}") from None
        if META_KEY not in arrays:
            raise PolicyError(f"{path}: no {META_KEY} entry; not a zenav policy file")
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode())
        return cls.from_arrays(arrays, meta)


__all__ = ["ActionNoise", "ActionSpec", "CameraSpec", "ExportedPolicy", "LaserSpec",
           "ObservationSpec", "PolicyError", "weight_shapes", "FORMAT", "FORMAT_V1", "SOURCES"]
