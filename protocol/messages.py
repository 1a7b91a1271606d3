"""zenav's messages: dataclasses that validate themselves, ``encode() -> bytes`` and
``decode(payload) -> Message``.

Every payload is a msgpack map ``{"v": PROTOCOL_VERSION, "type": <TYPE>, <fields>}``;
arrays use the map of :func:`protocol.codec.encode_array`. Constructing a message
checks it (a sender cannot publish what a receiver would reject), decoding checks the
wire layout and then constructs, so both paths share one set of rules. Every failure
is a :class:`ProtocolError` naming ``<type>.<field>``. Decoded arrays are read-only
views of the payload; copy them to modify. ``protocol/MESSAGES.md`` is the spec.

Decoding is one path for every type, transitions included: :func:`protocol.codec.unpack`
the payload, check ``v`` and ``type``, :meth:`Message.from_wire` (exact fields, each
array map read as a numpy view of its msgpack bin), then the constructor's checks
(shapes, ranges, finite floats, bools 0 / 1). A batch of 64 transitions decodes in
~60 us on one core (~1 M transitions/s), far above what a learner consumes.

Usage::

    payload = TransitionBatch(actor_id=0, seq=0, first_step=0, policy_version=0,
                              obs=obs, action=act, reward=r, next_obs=obs2,
                              terminated=term, truncated=trunc).encode()
    batch = decode_transitions(payload)
"""

from __future__ import annotations

import dataclasses
import numbers
import re
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self, TypeVar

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
MAX_ACTORS = 65_536
"""Most actor rows in one receipts message."""
NO_LIMIT = -1
"""``headroom`` of receipts from a learner that sets no rate limit."""

NO_POLICY = -1
"""``policy_version`` of transitions taken before any PolicyWeights arrived (random)."""

OBS_LIMIT = 100.0
"""Largest magnitude of an observation entry (``obs``, ``next_obs``): zenav's are
normalised to [-1, 1] (``protocol/spaces.py``), a learner checks that tighter box."""
REWARD_LIMIT = 1e4
"""Largest magnitude of a reward (the paper's are at most 200)."""
POSE_LIMIT = 1e4
"""Largest magnitude of a pose entry (x, y in m, yaw in rad)."""
RANGE_LIMIT_M = 1000.0
"""Largest range of ``ranges_m`` (m; ``laser.range_max_m`` is at most 100)."""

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
    bounds: tuple[float, float] | None  # [lo, hi] of every value, or None


@dataclass(frozen=True)
class _Layout:
    names: tuple[str, ...]
    required: frozenset[str]  # wire keys every payload must have
    scalars: tuple[str, ...]  # the fields that are not in ARRAYS
    arrays: tuple[_ArrayField, ...]


class BoundsError(ProtocolError):
    """A finite value outside the range its field declares (``Message.BOUNDS``)."""


class Message:
    """Base of all messages. Subclasses are dataclasses that declare ``TYPE``; their
    array fields in ``ARRAYS`` as name -> (dtype, symbolic shape), e.g. ``("<f4", ("N",
    "obs_dim"))``: a named dimension must be the same in every array and lie within
    ``DIMS[name]``, an int dimension is fixed; in ``BOUNDS`` the float arrays whose
    values must lie in ``[lo, hi]`` (else :class:`BoundsError`); and in ``OPTIONAL`` the
    fields that may be absent or nil on the wire (None in Python)."""

    TYPE: ClassVar[str]
    ARRAYS: ClassVar[dict[str, tuple[str, Shape]]] = {}
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {}
    BOUNDS: ClassVar[dict[str, tuple[float, float]]] = {}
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
                tuple(_ArrayField(n, f"{cls.TYPE}.{n}", np.dtype(d), d, shape, len(shape),
                                  cls.BOUNDS.get(n))
                      for n, (d, shape) in cls.ARRAYS.items()))
        return cls._layout_cache

    def _check_arrays(self) -> dict[str, int]:
        """Coerce and check every array field; returns the named dimensions' sizes.

        Arrays that already have the exact dtype and ndim (all decoded ones) are not
        copied; float arrays must be finite (one numpy pass over all of them) and those
        with ``BOUNDS`` within them (a min and a max: NaN fails them too), bool arrays
        hold only bytes 0 / 1. This runs on every received message: keep it to plain
        comparisons and few numpy calls."""
        dims: dict[str, int] = {}
        floats: list[tuple[_ArrayField, np.ndarray]] = []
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
            if f.bounds is not None:
                lo, hi = f.bounds
                if a.size and not (lo <= a.min() and a.max() <= hi):  # False for NaN
                    check_values(f.where, a)  # NaN / Inf: malformed, not out of bounds
                    raise BoundsError(f"{f.where}: values must lie in [{lo:g}, {hi:g}], "
                                      f"got [{a.min():.4g}, {a.max():.4g}]")
            elif f.dtype.kind == "f":
                floats.append((f, a))
            else:
                check_values(f.where, a)
        if len(floats) > 1 and all_finite(np.concatenate([a.ravel() for _, a in floats])):
            return dims
        for f, a in floats:  # one array, or a NaN / Inf somewhere: name its field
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
    def decode(cls, payload: bytes | bytearray | memoryview,
               max_bytes: int = MAX_PAYLOAD_BYTES) -> Self:
        """A message of this type from its payload (any other type is a ProtocolError)."""
        return _decode_as(cls, payload, max_bytes)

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
    float32 metres. 1 <= N <= MAX_ROWS; obs_dim, act_dim, n_ranges <= MAX_DIM. Bounds
    (:class:`BoundsError`): |obs|, |next_obs| <= OBS_LIMIT, |reward| <= REWARD_LIMIT,
    |pose| <= POSE_LIMIT, 0 <= ranges_m <= RANGE_LIMIT_M.
    ``stream`` names the actor process's stream (zenav: its start, Unix us): a new value
    is a restarted actor, whose ``seq`` (its batches, +1 per batch) and ``first_step``
    (its env-step counter of row 0) count from 0 again; ``sent_time_ns`` is Unix time in
    ns.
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
    BOUNDS: ClassVar[dict[str, tuple[float, float]]] = {
        "obs": (-OBS_LIMIT, OBS_LIMIT), "next_obs": (-OBS_LIMIT, OBS_LIMIT),
        "reward": (-REWARD_LIMIT, REWARD_LIMIT), "pose": (-POSE_LIMIT, POSE_LIMIT),
        "ranges_m": (0.0, RANGE_LIMIT_M)}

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
    stream: int = 0

    def __post_init__(self) -> None:
        _ints(self, ("actor_id", "seq", "first_step", "sent_time_ns", "stream"))
        if isinstance(self.policy_version, (int, np.integer)):
            version = check_int(f"{self.TYPE}.policy_version", self.policy_version,
                                lo=NO_POLICY)
            rows = len(self.obs) if hasattr(self.obs, "__len__") else 1
            self.policy_version = np.full(rows, version, dtype="<i8")
        self._check_arrays()
        _min_at_least(self, "policy_version", NO_POLICY)

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.action.shape[1])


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
class Receipts(Message):
    """The learner's delivery receipts and rate-limiter credit, put every ~0.1 s for
    every actor (all counts in transitions, i.e. env steps of one actor).

    One row per actor the learner accounts for or sees alive, sorted by ``actor_id``
    (n,) int64, each id once; per row (n,) int64: ``stream`` the actor stream the row
    counts (``TransitionBatch.stream``; 0 before any batch), ``next_step`` that stream's
    step the learner expects next (it has received the stream up to there), ``credit``
    the transitions the actor may send beyond ``next_step``, ``durable_step`` (<=
    ``next_step``) the step up to which the learner's newest checkpoint holds the
    stream (a restarted learner resumes from there: the actor keeps what lies beyond, to
    send again). An actor without a row is not seen by the learner yet (:meth:`of` (0,
    0), :meth:`row` None). ``headroom``: transitions the learner can still take before
    it owes more than ``learner.max_behind`` updates, or NO_LIMIT (-1): no rate limit,
    then every credit and ``credit_cap`` are 0. ``credit_cap`` (>= 1 under a limit): the
    most credit one actor is granted (its 1/N share of the budget); a receiver takes at
    most that much. ``incarnation`` tells learner processes apart (Unix us at the
    process's start: a new value is a restarted learner); ``updates`` its gradient
    updates so far, ``owed_updates`` those it owes its update-to-data ratio,
    ``actors_alive`` the live actors it counts; ``time_ns`` Unix ns."""

    TYPE: ClassVar[str] = "receipts"
    ARRAYS: ClassVar[dict[str, tuple[str, Shape]]] = {
        "actor_id": ("<i8", ("n",)), "next_step": ("<i8", ("n",)),
        "credit": ("<i8", ("n",)), "durable_step": ("<i8", ("n",)),
        "stream": ("<i8", ("n",))}
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {"n": (0, MAX_ACTORS)}

    incarnation: int
    updates: int
    owed_updates: int
    headroom: int
    credit_cap: int
    actors_alive: int
    actor_id: np.ndarray
    next_step: np.ndarray
    credit: np.ndarray
    durable_step: np.ndarray
    stream: np.ndarray
    time_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        w = self.TYPE
        _ints(self, ("incarnation", "updates", "owed_updates", "credit_cap", "actors_alive",
                     "time_ns"))
        self.headroom = check_int(f"{w}.headroom", self.headroom, lo=NO_LIMIT)
        self._check_arrays()
        for name in ("actor_id", "next_step", "credit", "durable_step", "stream"):
            _min_at_least(self, name, 0)
        if (self.durable_step > self.next_step).any():
            raise ProtocolError(f"{w}.durable_step: must be <= next_step")
        if self.actor_id.size > 1 and not (self.actor_id[1:] > self.actor_id[:-1]).all():
            raise ProtocolError(f"{w}.actor_id: must be strictly increasing (one row per "
                                f"actor)")
        if self.headroom == NO_LIMIT and (self.credit_cap or self.credit.any()):
            raise ProtocolError(f"{w}.credit_cap: credit without a limit (headroom -1)")
        if self.headroom != NO_LIMIT and self.credit_cap < 1:
            raise ProtocolError(f"{w}.credit_cap: must be >= 1 under a limit")

    def of(self, actor_id: int) -> tuple[int, int]:
        """``(next_step, credit)`` of actor ``actor_id``; (0, 0) when it has no row."""
        row = self.row(actor_id)
        return (0, 0) if row is None else row[:2]

    def row(self, actor_id: int) -> tuple[int, int, int, int] | None:
        """``(next_step, credit, durable_step, stream)`` of actor ``actor_id``; None when
        it has no row."""
        i = int(np.searchsorted(self.actor_id, actor_id))
        if i < self.actor_id.size and self.actor_id[i] == actor_id:
            return (int(self.next_step[i]), int(self.credit[i]), int(self.durable_step[i]),
                    int(self.stream[i]))
        return None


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
    TransitionBatch, PolicyWeights, EpisodeStats, Receipts, Metrics, DepthRequest,
    DepthReply)}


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


decode_transitions = TransitionBatch.decode
decode_weights = PolicyWeights.decode
decode_episode = EpisodeStats.decode
decode_receipts = Receipts.decode
decode_metrics = Metrics.decode
decode_depth_request = DepthRequest.decode
decode_depth_reply = DepthReply.decode


__all__ = [
    "MAX_ACTORS",
    "MAX_DIM",
    "MAX_IMAGE_SIDE",
    "MAX_ROWS",
    "MESSAGE_TYPES",
    "NO_LIMIT",
    "NO_POLICY",
    "OUTCOMES",
    "OBS_LIMIT",
    "POSE_LIMIT",
    "PROTOCOL_VERSION",
    "RANGE_LIMIT_M",
    "REWARD_LIMIT",
    "BoundsError",
    "DepthReply",
    "DepthRequest",
    "EpisodeStats",
    "Message",
    "Metrics",
    "PolicyWeights",
    "ProtocolError",
    "Receipts",
    "TransitionBatch",
    "decode",
    "decode_depth_reply",
    "decode_depth_request",
    "decode_episode",
    "decode_metrics",
    "decode_receipts",
    "decode_transitions",
    "decode_weights",
]
