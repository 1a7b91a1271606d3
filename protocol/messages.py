"""zenav's messages: dataclasses that validate themselves, ``encode() -> bytes`` and
``decode(payload) -> Message``.

Every payload is a msgpack map ``{"v": PROTOCOL_VERSION, "type": <TYPE>, <fields>}``;
arrays use the map of :func:`protocol.codec.encode_array`. Constructing a message
checks it (a sender cannot publish what a receiver would reject), decoding checks the
wire layout and then constructs, so both paths share one set of rules. Every failure
is a :class:`ProtocolError` naming ``<type>.<field>``. Decoded arrays are read-only
views of the payload (a transitions batch: of one copy of its float columns); copy them
to modify. ``protocol/MESSAGES.md`` is the spec.

Transition batches, the stream the learner ingests, have two fast paths that accept
exactly what the generic rules accept, with fewer steps: :func:`_transitions_fast` on
the unpacked map, and :class:`TransitionsDecoder`, which learns each actor's byte
layout from a validated batch and then checks only what varies. Whatever a fast path
does not accept goes through the generic path, which rejects it and names the field
(``tests/test_codec.py`` checks that the paths agree).

Usage::

    payload = TransitionBatch(actor_id=0, seq=0, first_step=0, policy_version=0,
                              obs=obs, action=act, reward=r, next_obs=obs2,
                              terminated=term, truncated=trunc).encode()
    batch = decode_transitions(payload)
"""

from __future__ import annotations

import dataclasses
import numbers
import operator
import re
import struct
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self, TypeVar

import msgpack
import numpy as np

from protocol.codec import (
    DTYPES,
    INT64_MAX,
    MAX_MAP_LEN,
    MAX_PAYLOAD_BYTES,
    MAX_STR_LEN,
    NAME_PATTERN,
    PROTOCOL_VERSION,
    ProtocolError,
    all_finite,
    bool_bytes_ok,
    check_array,
    check_float,
    check_int,
    check_json,
    check_keys,
    check_str,
    check_values,
    decode_array,
    encode_array,
    pack,
    short,
    unpack,
)

MAX_ROWS = 65_536
"""Most transitions in one batch (``actors.batch_size`` has the same maximum)."""
MAX_DIM = 4096
"""Most entries of one observation, action, range vector or disparity row."""
MAX_IMAGE_SIDE = 4096
"""Largest camera frame height or width, pixels (``env.camera_*`` have the same max)."""

RECORDER_COLUMNS = ("pose", "ranges_m")
"""The optional columns of transitions: for the recorder, the learner omits them."""

NO_POLICY = -1
"""``policy_version`` of transitions taken before any PolicyWeights arrived (random)."""

OUTCOMES = ("collision", "timeout", "done", "aborted")
"""How an episode ended: bumper hit; time limit; the env ended it otherwise (e.g. a
scenario's last destination); the actor stopped mid-episode (shutdown)."""

_NAME_RE = re.compile(NAME_PATTERN)

M = TypeVar("M", bound="Message")


Shape = tuple["str | int", ...]


@dataclass(frozen=True)
class _ArrayField:
    """One array field of a message type, with what its checks need precomputed."""

    name: str
    where: str  # "<type>.<name>", for error messages
    dtype: np.dtype
    code: str  # the dtype's wire string, e.g. "<f4"
    shape: Shape
    ndim: int


@dataclass(frozen=True)
class _Layout:
    names: tuple[str, ...]
    required: frozenset[str]  # wire keys every payload must have
    scalars: tuple[str, ...]  # the fields that are not in ARRAYS
    arrays: tuple[_ArrayField, ...]


class Message:
    """Base of all messages. Subclasses are dataclasses that declare ``TYPE``; their
    array fields in ``ARRAYS`` as name -> (dtype, symbolic shape), e.g. ``("<f4", ("N",
    "obs_dim"))``: a named dimension must be the same in every array and lie within
    ``DIMS[name]``, an int dimension is fixed; and in ``OPTIONAL`` the fields that may be
    absent or nil on the wire (None in Python)."""

    TYPE: ClassVar[str]
    ARRAYS: ClassVar[dict[str, tuple[str, Shape]]] = {}
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {}
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()
    _layout_cache: ClassVar[_Layout]

    @classmethod
    def _layout(cls) -> _Layout:
        """Field names, required wire keys and array fields (computed once per class)."""
        if "_layout_cache" not in cls.__dict__:
            names = tuple(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type]
            cls._layout_cache = _Layout(
                names, frozenset(n for n in names if n not in cls.OPTIONAL) | {"v", "type"},
                tuple(n for n in names if n not in cls.ARRAYS),
                tuple(_ArrayField(n, f"{cls.TYPE}.{n}", np.dtype(d), d, shape, len(shape))
                      for n, (d, shape) in cls.ARRAYS.items()))
        return cls._layout_cache

    def _check_arrays(self) -> dict[str, int]:
        """Coerce and check every array field; returns the named dimensions' sizes.

        Arrays that already have the exact dtype and ndim (all decoded ones) are not
        copied; float arrays must be finite, bool arrays hold only bytes 0 / 1. This runs
        on every received message: keep it to plain comparisons and one numpy pass."""
        dims: dict[str, int] = {}
        for f in self._layout().arrays:
            a = getattr(self, f.name)
            if a is None and f.name in self.OPTIONAL:
                continue
            if a.__class__ is not np.ndarray or a.dtype != f.dtype or a.ndim != f.ndim:
                a = check_array(f.where, a, f.code, f.ndim)
                setattr(self, f.name, a)
            for sym, size in zip(f.shape, a.shape):
                if sym.__class__ is int:
                    if size != sym:
                        raise self._shape_error(f, a, dims)
                elif sym in dims:
                    if dims[sym] != size:
                        raise self._shape_error(f, a, dims)
                else:
                    lo, hi = self.DIMS[sym]
                    if not lo <= size <= hi:
                        raise ProtocolError(f"{f.where}: {sym} = {size} is outside "
                                            f"[{lo}, {hi}]")
                    dims[sym] = size
            check_values(f.where, a)
        return dims

    def _shape_error(self, f: _ArrayField, a: np.ndarray, dims: dict[str, int]
                     ) -> ProtocolError:
        expected = ", ".join(f"{d}={dims[d]}" if d in dims else str(d) for d in f.shape)
        return ProtocolError(f"{f.where}: expected shape ({expected}), got {a.shape}")

    def _wire_value(self, name: str, value: Any) -> Any:
        return encode_array(value) if isinstance(value, np.ndarray) else value

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map of this message (arrays as wire maps over their buffers)."""
        wire: dict[str, Any] = {"v": PROTOCOL_VERSION, "type": self.TYPE}
        for name in self._layout().names:
            value = getattr(self, name)
            if value is not None or name not in self.OPTIONAL:
                wire[name] = self._wire_value(name, value)
        return wire

    def encode(self) -> bytes:
        """The msgpack payload to put on Zenoh."""
        return pack(self.to_wire())

    @classmethod
    def _field_from_wire(cls, name: str, value: Any) -> Any:
        """A non-array field from the wire (subclasses decode nested arrays here)."""
        return value

    @classmethod
    def from_wire(cls, wire: dict[str, Any]) -> Self:
        """Build from an unpacked map whose ``v`` and ``type`` were already checked."""
        layout = cls._layout()
        check_keys(cls.TYPE, wire, layout.required, cls.OPTIONAL)
        kwargs = {name: cls._field_from_wire(name, wire[name])
                  for name in layout.scalars if name in wire}
        for f in layout.arrays:
            value = wire.get(f.name)
            if value is not None or f.name not in cls.OPTIONAL:
                kwargs[f.name] = decode_array(f.where, value, f.code, f.ndim)
        return cls(**kwargs)


def _ints(msg: Message, names: tuple[str, ...], lo: int = 0) -> None:
    """Check (and normalise to int) the integer fields ``names`` of ``msg``."""
    for name in names:
        v = getattr(msg, name)
        if v.__class__ is not int or not lo <= v <= INT64_MAX:  # fast path: a plain int
            setattr(msg, name, check_int(f"{msg.TYPE}.{name}", v, lo))


def _min_at_least(msg: Message, name: str, lo: float) -> None:
    a = getattr(msg, name)
    if a is not None and a.size and a.min() < lo:
        raise ProtocolError(f"{msg.TYPE}.{name}: must be >= {lo} (min {a.min()})")


@dataclass(eq=False)
class TransitionBatch(Message):
    """N consecutive transitions of one actor, columnar.

    Shapes: obs / next_obs (N, obs_dim) float32, action (N, act_dim) float32 in env
    units of [-1, 1], reward (N,) float32, terminated / truncated (N,) bool,
    policy_version (N,) int64 (an int is broadcast; NO_POLICY = -1 before any weights
    arrived), optional pose (N, 3) float32 (x m, y m, yaw rad) and ranges_m (N, n_ranges)
    float32 metres (>= 0). 1 <= N <= MAX_ROWS; obs_dim, act_dim, n_ranges <= MAX_DIM.
    ``seq`` counts this actor's batches from 0 (+1 per batch); ``first_step`` is the
    actor's env-step counter of row 0; ``sent_time_ns`` is Unix time in ns.
    """

    TYPE: ClassVar[str] = "transitions"
    ARRAYS: ClassVar[dict[str, tuple[str, Shape]]] = {
        "obs": ("<f4", ("N", "obs_dim")), "action": ("<f4", ("N", "act_dim")),
        "reward": ("<f4", ("N",)), "next_obs": ("<f4", ("N", "obs_dim")),
        "terminated": ("|b1", ("N",)), "truncated": ("|b1", ("N",)),
        "policy_version": ("<i8", ("N",)), "pose": ("<f4", ("N", 3)),
        "ranges_m": ("<f4", ("N", "n_ranges"))}
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {
        "N": (1, MAX_ROWS), "obs_dim": (1, MAX_DIM), "act_dim": (1, MAX_DIM),
        "n_ranges": (1, MAX_DIM)}
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"pose", "ranges_m"})

    actor_id: int
    seq: int
    first_step: int
    policy_version: np.ndarray | int
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    sent_time_ns: int = field(default_factory=time.time_ns)
    pose: np.ndarray | None = None
    ranges_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        _ints(self, ("actor_id", "seq", "first_step", "sent_time_ns"))
        if isinstance(self.policy_version, (int, np.integer)):
            version = check_int(f"{self.TYPE}.policy_version", self.policy_version,
                                lo=NO_POLICY)
            rows = len(self.obs) if hasattr(self.obs, "__len__") else 1
            self.policy_version = np.full(rows, version, dtype="<i8")
        self._check_arrays()
        _min_at_least(self, "policy_version", NO_POLICY)
        _min_at_least(self, "ranges_m", 0.0)

    @classmethod
    def from_wire(cls, wire: dict[str, Any]) -> TransitionBatch:
        """The receive hot path: :func:`_transitions_fast` accepts a valid batch with
        plain comparisons and one numpy pass per check; anything it does not accept
        takes the generic path, which rejects it and names the field."""
        msg = _transitions_fast(wire)
        return msg if msg is not None else super().from_wire(wire)

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.action.shape[1])


_F4, _I8, _B1 = np.dtype("<f4"), np.dtype("<i8"), np.dtype("|b1")
_TB_REQUIRED = TransitionBatch._layout().required
_TB_KEYS = _TB_REQUIRED | TransitionBatch.OPTIONAL


def _raw_array(obj: Any, code: str, itemsize: int, ndim: int
               ) -> tuple[list[int], bytes] | None:
    """``(shape, data)`` of an array wire map of dtype ``code`` with ``ndim`` dimensions,
    each an int >= 1, and exactly ``prod(shape) * itemsize`` data bytes; None otherwise."""
    if obj.__class__ is not dict or len(obj) != 3:
        return None
    shape, data = obj.get("shape"), obj.get("data")
    if (obj.get("dtype") != code or shape.__class__ is not list or len(shape) != ndim
            or data.__class__ is not bytes):
        return None
    size = itemsize
    for s in shape:
        if s.__class__ is not int or s < 1:
            return None
        size *= s
    return (shape, data) if len(data) == size else None


_TB_DTYPES = ("<f4", "<f4", "<f4", "<f4", "|b1", "|b1", "<i8")
"""Wire dtypes of obs, next_obs, action, reward, terminated, truncated, policy_version."""


def _transitions_fast(wire: dict[str, Any]) -> TransitionBatch | None:
    """A :class:`TransitionBatch` from a wire map (``v`` and ``type`` checked) that
    satisfies every rule of the generic path (``from_wire`` + ``__post_init__``), or None
    when anything differs; None never means valid, the generic path then decides.

    Same rules, fewer steps: the fields are matched against the one layout this type has
    (no symbolic shapes, no per-field calls), the four float columns are tested for
    NaN / Inf in one pass over their bytes joined, the bool columns and the sign of the
    policy versions on their raw bytes, and the message is built without re-running the
    checks of ``__post_init__``."""
    keys = wire.keys()
    if not (keys >= _TB_REQUIRED and keys <= _TB_KEYS):
        return None
    actor_id, seq, first_step, sent = (wire["actor_id"], wire["seq"], wire["first_step"],
                                       wire["sent_time_ns"])
    if not (actor_id.__class__ is int and seq.__class__ is int and first_step.__class__ is int
            and sent.__class__ is int and 0 <= actor_id <= INT64_MAX
            and 0 <= seq <= INT64_MAX and 0 <= first_step <= INT64_MAX
            and 0 <= sent <= INT64_MAX):
        return None
    # The seven array maps: dicts of exactly dtype, shape and data, of the right dtypes.
    o, x, a, r, t, u, p = (wire["obs"], wire["next_obs"], wire["action"], wire["reward"],
                           wire["terminated"], wire["truncated"], wire["policy_version"])
    if not (o.__class__ is x.__class__ is a.__class__ is r.__class__ is t.__class__
            is u.__class__ is p.__class__ is dict
            and len(o) == len(x) == len(a) == len(r) == len(t) == len(u) == len(p) == 3
            and (o.get("dtype"), x.get("dtype"), a.get("dtype"), r.get("dtype"),
                 t.get("dtype"), u.get("dtype"), p.get("dtype")) == _TB_DTYPES):
        return None
    # Shapes: (N, obs_dim) twice, (N, act_dim), (N,) four times; every entry an int
    # (not a bool, not a float that equals one) within its limits.
    o_s, x_s, a_s = o.get("shape"), x.get("shape"), a.get("shape")
    r_s, t_s, u_s, p_s = r.get("shape"), t.get("shape"), u.get("shape"), p.get("shape")
    if not (o_s.__class__ is x_s.__class__ is a_s.__class__ is r_s.__class__ is t_s.__class__
            is u_s.__class__ is p_s.__class__ is list
            and len(o_s) == len(x_s) == len(a_s) == 2
            and len(r_s) == len(t_s) == len(u_s) == len(p_s) == 1):
        return None
    n, obs_dim = o_s
    act_dim = a_s[1]
    if not (n.__class__ is int and obs_dim.__class__ is int and act_dim.__class__ is int
            and 1 <= n <= MAX_ROWS and 1 <= obs_dim <= MAX_DIM and 1 <= act_dim <= MAX_DIM
            and x_s[0].__class__ is x_s[1].__class__ is a_s[0].__class__ is r_s[0].__class__
            is t_s[0].__class__ is u_s[0].__class__ is p_s[0].__class__ is int
            and x_s == o_s and a_s[0] == r_s[0] == t_s[0] == u_s[0] == p_s[0] == n):
        return None
    # Data: bin of exactly the bytes the shape needs.
    ob, xb, ab, rb = o.get("data"), x.get("data"), a.get("data"), r.get("data")
    tb, ub, pb = t.get("data"), u.get("data"), p.get("data")
    k_obs, k_act = n * obs_dim, n * act_dim
    if not (ob.__class__ is xb.__class__ is ab.__class__ is rb.__class__ is tb.__class__
            is ub.__class__ is pb.__class__ is bytes
            and len(ob) == len(xb) == 4 * k_obs and len(ab) == 4 * k_act
            and len(rb) == 4 * n and len(tb) == len(ub) == n and len(pb) == 8 * n):
        return None
    pose = wire.get("pose")
    if pose is not None:
        if (raw := _raw_array(pose, "<f4", 4, 2)) is None or raw[0] != [n, 3]:
            return None
        pose = np.frombuffer(raw[1], _F4)
        if not all_finite(pose):
            return None
        pose = pose.reshape(n, 3)
    ranges = wire.get("ranges_m")
    if ranges is not None:
        if ((raw := _raw_array(ranges, "<f4", 4, 2)) is None or raw[0][0] != n
                or raw[0][1] > MAX_DIM):
            return None
        ranges = np.frombuffer(raw[1], _F4)
        if not all_finite(ranges) or ranges.min() < 0.0:
            return None
        ranges = ranges.reshape(raw[0])
    return _batch_from_columns(actor_id, seq, first_step, sent, pb, ob, ab, rb, xb, tb, ub,
                               n, obs_dim, act_dim, pose, ranges)


def _batch_from_columns(actor_id: int, seq: int, first_step: int, sent: int, pv: bytes,
                        o: bytes, a: bytes, r: bytes, x: bytes, t: bytes, u: bytes, n: int,
                        obs_dim: int, act_dim: int, pose: np.ndarray | None = None,
                        ranges: np.ndarray | None = None) -> TransitionBatch | None:
    """The batch built on the columns' raw data (sizes already checked) without copying
    them but once, or None when a value fails: floats finite, bools 0 / 1, policy
    versions >= NO_POLICY (-1). A version is negative iff its last (most significant)
    byte is >= 0x80: only when one is, the exact min runs. Both fast decode paths."""
    floats = np.frombuffer(b"".join((o, a, r, x)), _F4)  # one copy, one check
    flags = t + u
    if not (all_finite(floats) and bool_bytes_ok(flags)):
        return None
    versions = np.frombuffer(pv, _I8)
    if not pv[7::8].isascii() and versions.min() < NO_POLICY:
        return None
    bools = np.frombuffer(flags, _B1)
    k_obs = n * obs_dim
    k_rew = k_obs + n * act_dim
    msg = object.__new__(TransitionBatch)
    msg.__dict__ = {
        "actor_id": actor_id, "seq": seq, "first_step": first_step,
        "policy_version": versions, "obs": floats[:k_obs].reshape(n, obs_dim),
        "action": floats[k_obs:k_rew].reshape(n, act_dim), "reward": floats[k_rew:k_rew + n],
        "next_obs": floats[k_rew + n:].reshape(n, obs_dim), "terminated": bools[:n],
        "truncated": bools[n:], "sent_time_ns": sent, "pose": pose, "ranges_m": ranges}
    return msg


@dataclass(eq=False)
class PolicyWeights(Message):
    """A versioned snapshot of the learner's exported policy.

    ``meta`` and ``arrays`` are exactly ``ExportedPolicy.to_arrays()``: a JSON-like dict
    (str keys; None, bool, int, finite float, str, list, dict values) and named arrays
    (float arrays finite; any dtype of :data:`protocol.codec.DTYPES`, normally float32).
    ``version`` (>= 0) increases with every broadcast; ``updates`` is the learner's
    gradient-update count; ``time_ns`` Unix time in ns.
    """

    TYPE: ClassVar[str] = "weights"

    version: int
    algo: str
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]
    updates: int
    time_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        w = self.TYPE
        self.version = check_int(f"{w}.version", self.version)
        self.algo = check_str(f"{w}.algo", self.algo, max_len=64)
        self.updates = check_int(f"{w}.updates", self.updates)
        self.time_ns = check_int(f"{w}.time_ns", self.time_ns)
        if not isinstance(self.meta, dict):
            raise ProtocolError(f"{w}.meta: expected a map, got {type(self.meta).__name__}")
        self.meta = check_json(f"{w}.meta", self.meta)
        if not isinstance(self.arrays, dict) or len(self.arrays) > MAX_MAP_LEN:
            raise ProtocolError(f"{w}.arrays: expected a map of at most {MAX_MAP_LEN} "
                                f"named arrays")
        arrays = {}
        for name, a in self.arrays.items():
            where = f"{w}.arrays[{short(name)}]"
            check_str(where + " name", name)
            try:
                a = np.asarray(a)
                a = a.astype(a.dtype.newbyteorder("<"), copy=False)
            except (TypeError, ValueError) as exc:
                raise ProtocolError(f"{where}: not an array ({exc})") from None
            if a.dtype.str not in DTYPES:
                raise ProtocolError(f"{where}: dtype {a.dtype.str} is not one of "
                                    f"{sorted(DTYPES)}")
            check_values(where, a)
            arrays[name] = a
        self.arrays = arrays

    @classmethod
    def from_exported(cls, policy: Any, updates: int) -> PolicyWeights:
        """From a ``protocol.policy.ExportedPolicy`` (its ``to_arrays()``, ``version``,
        ``algo``); ``ExportedPolicy.from_arrays(msg.arrays, msg.meta)`` is the inverse."""
        arrays, meta = policy.to_arrays()
        return cls(version=policy.version, algo=policy.algo, meta=meta, arrays=arrays,
                   updates=updates)

    def _wire_value(self, name: str, value: Any) -> Any:
        if name == "arrays":
            return {k: encode_array(a) for k, a in value.items()}
        return super()._wire_value(name, value)

    @classmethod
    def _field_from_wire(cls, name: str, value: Any) -> Any:
        if name == "arrays" and isinstance(value, dict):
            return {k: decode_array(f"{cls.TYPE}.arrays[{short(k)}]", a)
                    for k, a in value.items()}
        return value


@dataclass(eq=False)
class EpisodeStats(Message):
    """One finished (or aborted) episode of one actor.

    ``episode_return`` is the sum of rewards, ``length`` env steps, ``goals_reached``
    goals reached during it, ``outcome`` one of :data:`OUTCOMES`, ``policy_version`` the
    newest version the actor used, ``env_steps`` the actor's total env steps so far,
    ``wall_time_s`` the episode's wall-clock duration (s), ``time_ns`` Unix time at its end.
    """

    TYPE: ClassVar[str] = "episode"

    actor_id: int
    episode: int
    episode_return: float
    length: int
    goals_reached: int
    outcome: str
    policy_version: int
    env_steps: int
    wall_time_s: float
    time_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        w = self.TYPE
        _ints(self, ("actor_id", "episode", "length", "goals_reached", "env_steps",
                     "time_ns"))
        self.policy_version = check_int(f"{w}.policy_version", self.policy_version,
                                        lo=NO_POLICY)
        self.episode_return = check_float(f"{w}.episode_return", self.episode_return)
        self.wall_time_s = check_float(f"{w}.wall_time_s", self.wall_time_s, lo=0.0)
        self.outcome = check_str(f"{w}.outcome", self.outcome, choices=OUTCOMES)


@dataclass(eq=False)
class Metrics(Message):
    """A flat set of named scalars from one component (``learner``, ``actor-3``, ...).

    ``values`` maps str -> bool, int, finite float or str; ``time_ns`` Unix time in ns.
    """

    TYPE: ClassVar[str] = "metrics"

    component: str
    values: dict[str, bool | int | float | str]
    time_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        w = self.TYPE
        self.component = check_str(f"{w}.component", self.component, max_len=128)
        if not _NAME_RE.fullmatch(self.component):
            raise ProtocolError(f"{w}.component: {short(self.component)} must match "
                                f"{NAME_PATTERN} (it is a key-expression chunk)")
        self.time_ns = check_int(f"{w}.time_ns", self.time_ns)
        if not isinstance(self.values, dict) or len(self.values) > MAX_MAP_LEN:
            raise ProtocolError(f"{w}.values: expected a map of at most {MAX_MAP_LEN} "
                                f"entries")
        values: dict[str, bool | int | float | str] = {}
        for key, v in self.values.items():
            where = f"{w}.values[{short(key)}]"
            check_str(where + " key", key)
            if isinstance(v, (bool, np.bool_)):
                values[key] = bool(v)
            elif isinstance(v, str):
                values[key] = check_str(where, v, MAX_STR_LEN, allow_empty=True)
            elif isinstance(v, numbers.Integral):
                values[key] = check_int(where, v, -2**63, 2**63 - 1)
            else:
                values[key] = check_float(where, v)
        self.values = values


@dataclass(eq=False)
class DepthRequest(Message):
    """A camera frame for the depth service: ``rgb`` (H, W, 3) uint8, 1 <= H, W <=
    MAX_IMAGE_SIDE. ``frame_id`` is the actor's frame counter, echoed in the reply."""

    TYPE: ClassVar[str] = "depth_request"
    ARRAYS: ClassVar[dict[str, tuple[str, Shape]]] = {"rgb": ("|u1", ("H", "W", 3))}
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {
        "H": (1, MAX_IMAGE_SIDE), "W": (1, MAX_IMAGE_SIDE)}

    actor_id: int
    frame_id: int
    rgb: np.ndarray
    sent_time_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        _ints(self, ("actor_id", "frame_id", "sent_time_ns"))
        self._check_arrays()


@dataclass(eq=False)
class DepthReply(Message):
    """The depth service's answer: ``ranges`` (n,) float32 metres (>= 0), optional
    ``disparity`` (W,) float32 row, ``model_ms`` forward-pass time of the batch (ms).
    On failure ``error`` says why and ``ranges`` may be empty (n = 0)."""

    TYPE: ClassVar[str] = "depth_reply"
    ARRAYS: ClassVar[dict[str, tuple[str, Shape]]] = {
        "ranges": ("<f4", ("n",)), "disparity": ("<f4", ("W",))}
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {"n": (0, MAX_DIM), "W": (1, MAX_IMAGE_SIDE)}
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"disparity", "error"})

    actor_id: int
    frame_id: int
    ranges: np.ndarray
    model_ms: float = 0.0
    disparity: np.ndarray | None = None
    error: str | None = None

    def __post_init__(self) -> None:
        _ints(self, ("actor_id", "frame_id"))
        self.model_ms = check_float(f"{self.TYPE}.model_ms", self.model_ms, lo=0.0)
        if self.error is not None:
            self.error = check_str(f"{self.TYPE}.error", self.error, max_len=4096)
        dims = self._check_arrays()
        if dims["n"] == 0 and self.error is None:
            raise ProtocolError(f"{self.TYPE}.ranges: empty, but no error is given")
        _min_at_least(self, "ranges", 0.0)

    @classmethod
    def failure(cls, actor_id: int, frame_id: int, error: str) -> DepthReply:
        """A reply that carries no ranges, only why."""
        return cls(actor_id, frame_id, np.zeros(0, np.float32), error=error)


MESSAGE_TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (
    TransitionBatch, PolicyWeights, EpisodeStats, Metrics, DepthRequest, DepthReply)}


def _message_class(wire: dict[str, Any]) -> type[Message]:
    typ = wire.get("type")
    if not isinstance(typ, str) or typ not in MESSAGE_TYPES:
        raise ProtocolError(f"payload.type: {short(typ)} is not one of "
                            f"{sorted(MESSAGE_TYPES)}")
    v = wire.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise ProtocolError(f"{typ}.v: protocol version {short(v)}, this decoder speaks "
                            f"{PROTOCOL_VERSION}")
    return MESSAGE_TYPES[typ]


def decode(payload: bytes | bytearray | memoryview, max_bytes: int = MAX_PAYLOAD_BYTES
           ) -> Message:
    """Any zenav message from its payload; raises ProtocolError, never anything else."""
    wire = unpack(payload, max_bytes)
    return _message_class(wire).from_wire(wire)


def _decode_as(cls: type[M], payload: bytes | bytearray | memoryview, max_bytes: int) -> M:
    wire = unpack(payload, max_bytes)
    got = _message_class(wire)
    if got is not cls:
        raise ProtocolError(f"{cls.TYPE}: got a {got.TYPE!r} message instead")
    return cls.from_wire(wire)


def decode_transitions(payload: bytes | bytearray | memoryview,
                       max_bytes: int = MAX_PAYLOAD_BYTES, omit: tuple[str, ...] = ()
                       ) -> TransitionBatch:
    """A :class:`TransitionBatch` (any other message type is a ProtocolError).

    ``omit`` names optional columns (``pose``, ``ranges_m``) the caller does not use:
    they are dropped unread (None in the result), which saves their validation (the
    learner's ingest hot path; the recorder reads them)."""
    if not omit:
        return _decode_as(TransitionBatch, payload, max_bytes)
    if omit != RECORDER_COLUMNS and not TransitionBatch.OPTIONAL.issuperset(omit):
        raise ValueError(f"omit: {sorted(set(omit) - TransitionBatch.OPTIONAL)} are not "
                         f"optional columns of transitions")
    wire = unpack(payload, max_bytes)
    if _message_class(wire) is not TransitionBatch:
        return _decode_as(TransitionBatch, payload, max_bytes)  # raises the usual error
    for name in omit:
        wire.pop(name, None)
    return TransitionBatch.from_wire(wire)


_VARYING_INTS = ("seq", "first_step", "sent_time_ns")
"""The int fields of transitions that change from one batch of an actor to the next."""
_UINT_SIZES = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
"""msgpack uint8 / 16 / 32 / 64 markers -> bytes of big-endian value that follow."""
_UINT_FORMATS = {1: "B", 2: "H", 4: "I", 8: "Q"}
"""Bytes of a big-endian uint -> its struct format (with ">")."""


@dataclass(frozen=True, slots=True)
class _BatchLayout:
    """The exact bytes of one actor's batches but for their varying parts, learnt from a
    payload that passed every check. A payload has this layout iff it is ``split.size``
    bytes of ``pieces[0]``, slot 0, ``pieces[1]``, slot 1, ..., ``pieces[-1]`` (every fixed
    byte the same): ``split`` unpacks exactly that sequence, the slots as the big-endian
    uints seq, first_step, sent_time_ns (``ints``: their slot indices; ``fixints``: the
    indices of those written as a positive fixint, the byte itself) and as the bin data
    of the columns (``columns``: the slot indices of policy_version, obs, action, reward,
    next_obs, terminated, truncated; any other slot: data of an omitted column).
    ``n, obs_dim, act_dim``: the shapes; ``actor_id``: the one value such payloads have."""

    split: struct.Struct
    pieces: tuple[bytes, ...]
    ints: operator.itemgetter
    fixints: tuple[int, ...]
    columns: operator.itemgetter
    actor_id: int
    n: int
    obs_dim: int
    act_dim: int


class TransitionsDecoder:
    """``decode_transitions(payload, max_bytes, omit)`` for the stream of batches of a
    few actors, faster: the learner's ingest hot path.

    Each actor's encoder writes every batch with the same bytes but for the varying
    values (seq, first_step, sent_time_ns, the columns' data). From a payload that
    passed every check, the decoder learns that layout: the bytes fixed, and where the
    varying values sit. A payload of the same length that holds exactly those fixed
    bytes has the same msgpack structure (keys, types, dtypes, shapes, sizes, map and
    bin headers), so only what varies is checked: the ints (<= int64), floats finite,
    bools 0 / 1, policy versions >= -1. Anything else (another length, any fixed byte
    different, any check failing) takes the full path, which rejects it and names the
    field. The omitted columns are dropped unread on both paths; a batch carrying a
    non-omitted optional column always takes the full path.

    ``stream`` (any hashable, e.g. the key expression) says whose batch it is, so that
    only that stream's layouts are tried; at most ``max_layouts`` layouts are kept (then
    all are forgotten). Not thread-safe: one decoder per receiving loop."""

    def __init__(self, omit: tuple[str, ...] = RECORDER_COLUMNS,
                 max_bytes: int = MAX_PAYLOAD_BYTES, max_layouts: int = 1024) -> None:
        if not TransitionBatch.OPTIONAL.issuperset(omit):
            raise ValueError(f"omit: {sorted(set(omit) - TransitionBatch.OPTIONAL)} are "
                             f"not optional columns of transitions")
        self.omit, self.max_bytes, self.max_layouts = tuple(omit), max_bytes, max_layouts
        self._layouts: dict[tuple[Any, int], list[_BatchLayout]] = {}  # (stream, size)
        self._count = 0
        self.hits = self.misses = 0  # batches decoded through a layout / the full path

    def decode(self, payload: bytes | bytearray | memoryview, stream: Any = None
               ) -> TransitionBatch:
        """The batch in ``payload``; raises ProtocolError exactly as decode_transitions."""
        if payload.__class__ is bytes and (
                layouts := self._layouts.get((stream, len(payload)))):
            for layout in layouts:
                msg = _match_layout(layout, payload)
                if msg is not None:
                    self.hits += 1
                    return msg
        self.misses += 1
        wire = unpack(payload, self.max_bytes)
        if _message_class(wire) is not TransitionBatch:
            return _decode_as(TransitionBatch, payload, self.max_bytes)  # raises
        learn = payload.__class__ is bytes and not any(
            wire.get(name) is not None for name in TransitionBatch.OPTIONAL
            if name not in self.omit)
        order = list(wire.items()) if learn else None
        for name in self.omit:
            wire.pop(name, None)
        msg = TransitionBatch.from_wire(wire)  # raises when not valid
        if order is not None and (layout := _learn_layout(payload, order, msg)) is not None:
            if self._count >= self.max_layouts:
                self._layouts.clear()
                self._count = 0
            self._layouts.setdefault((stream, layout.split.size), []).append(layout)
            self._count += 1
        return msg


def _learn_layout(payload: bytes, order: list[tuple[str, Any]], msg: TransitionBatch
                  ) -> _BatchLayout | None:
    """The layout of a valid payload (``order``: its unpacked map, in payload order), or
    None when its bytes are not what re-packing the map piece by piece gives back (a
    sender whose encoder differs from this one: its batches take the full path)."""
    packer = msgpack.Packer(use_bin_type=True)
    pieces: list[bytes] = []
    slot_formats: list[str] = []  # struct format of each slot, in payload order
    named: dict[str, int] = {}  # field -> its slot index
    fixints: list[str] = []
    piece, pos = bytearray(packer.pack_map_header(len(order))), 0

    def cut(name: str, size: int, fmt: str) -> None:  # end the fixed piece before a slot
        nonlocal piece, pos
        pieces.append(bytes(piece))
        named[name] = len(slot_formats)
        slot_formats.append(fmt)
        pos += len(piece) + size
        piece = bytearray()

    for key, value in order:
        piece += packer.pack(key)
        if key in _VARYING_INTS:
            packed = packer.pack(value)
            if packed[0] < 0x80:  # positive fixint: the byte is the value
                cut(key, 1, "B")
                fixints.append(key)
            elif _UINT_SIZES.get(packed[0]) == len(packed) - 1:
                piece += packed[:1]  # the uint marker is fixed, its value varies
                cut(key, len(packed) - 1, _UINT_FORMATS[len(packed) - 1])
            else:
                return None
        elif isinstance(value, dict) and key in TransitionBatch.ARRAYS:
            piece += packer.pack_map_header(len(value))
            for sub, item in value.items():
                piece += packer.pack(sub)
                if sub == "data" and isinstance(item, bytes) and item:
                    piece += packer.pack(item)[:-len(item)]  # the bin header is fixed
                    cut(key, len(item), f"{len(item)}s")
                else:
                    piece += packer.pack(item)
        else:
            piece += packer.pack(value)
    pieces.append(bytes(piece))
    pos += len(piece)
    columns = ("policy_version", "obs", "action", "reward", "next_obs", "terminated",
               "truncated")
    if pos != len(payload) or not all(c in named for c in (*columns, *_VARYING_INTS)):
        return None
    fmt = ">" + "".join(f"{len(p)}s{f}" for p, f in zip(pieces, slot_formats))
    layout = _BatchLayout(
        struct.Struct(f"{fmt}{len(pieces[-1])}s"), tuple(pieces),
        operator.itemgetter(*(named[k] for k in _VARYING_INTS)),
        tuple(named[k] for k in fixints), operator.itemgetter(*(named[c] for c in columns)),
        msg.actor_id, len(msg), msg.obs_dim, msg.act_dim)
    return layout if _match_layout(layout, payload) is not None else None  # bytes agree


def _match_layout(layout: _BatchLayout, q: bytes) -> TransitionBatch | None:
    """The batch in ``q`` if it has ``layout`` and its varying values pass the checks."""
    try:
        split = layout.split.unpack(q)  # exactly layout.split.size bytes, or struct.error
    except struct.error:
        return None
    if split[::2] != layout.pieces:  # every fixed byte in place
        return None
    slots = split[1::2]
    seq, first_step, sent = layout.ints(slots)
    if sent > INT64_MAX or first_step > INT64_MAX or seq > INT64_MAX:
        return None
    for i in layout.fixints:
        if slots[i] >= 0x80:  # not a positive fixint: another msgpack type
            return None
    return _batch_from_columns(layout.actor_id, seq, first_step, sent,
                               *layout.columns(slots), layout.n, layout.obs_dim,
                               layout.act_dim)


def decode_weights(payload: bytes | bytearray | memoryview,
                   max_bytes: int = MAX_PAYLOAD_BYTES) -> PolicyWeights:
    """A :class:`PolicyWeights` (any other message type is a ProtocolError)."""
    return _decode_as(PolicyWeights, payload, max_bytes)


def decode_episode(payload: bytes | bytearray | memoryview,
                   max_bytes: int = MAX_PAYLOAD_BYTES) -> EpisodeStats:
    """An :class:`EpisodeStats` (any other message type is a ProtocolError)."""
    return _decode_as(EpisodeStats, payload, max_bytes)


def decode_metrics(payload: bytes | bytearray | memoryview,
                   max_bytes: int = MAX_PAYLOAD_BYTES) -> Metrics:
    """A :class:`Metrics` (any other message type is a ProtocolError)."""
    return _decode_as(Metrics, payload, max_bytes)


def decode_depth_request(payload: bytes | bytearray | memoryview,
                         max_bytes: int = MAX_PAYLOAD_BYTES) -> DepthRequest:
    """A :class:`DepthRequest` (any other message type is a ProtocolError)."""
    return _decode_as(DepthRequest, payload, max_bytes)


def decode_depth_reply(payload: bytes | bytearray | memoryview,
                       max_bytes: int = MAX_PAYLOAD_BYTES) -> DepthReply:
    """A :class:`DepthReply` (any other message type is a ProtocolError)."""
    return _decode_as(DepthReply, payload, max_bytes)


__all__ = [
    "MAX_DIM",
    "MAX_IMAGE_SIDE",
    "MAX_ROWS",
    "MESSAGE_TYPES",
    "NO_POLICY",
    "OUTCOMES",
    "PROTOCOL_VERSION",
    "RECORDER_COLUMNS",
    "DepthReply",
    "DepthRequest",
    "EpisodeStats",
    "Message",
    "Metrics",
    "PolicyWeights",
    "ProtocolError",
    "TransitionBatch",
    "TransitionsDecoder",
    "decode",
    "decode_depth_reply",
    "decode_depth_request",
    "decode_episode",
    "decode_metrics",
    "decode_transitions",
    "decode_weights",
]
