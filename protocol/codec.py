"""Wire primitives shared by every zenav message: msgpack unpacking under hard size
limits, the numpy array encoding, and field validators that raise :class:`ProtocolError`.

Arrays travel as a msgpack map ``{"dtype": "<f4", "shape": [64, 14], "data": <bin>}``:
``dtype`` is a numpy array-interface type string from :data:`DTYPES` (little-endian
only), ``shape`` a list of non-negative ints, ``data`` the C-order raw bytes. No pickle,
no msgpack extension types. The message layer (:mod:`protocol.messages`) builds on these
helpers; see ``protocol/MESSAGES.md`` for the full wire description.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 3
"""Every message carries ``"v": PROTOCOL_VERSION``; a decoder accepts only its own."""

MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
"""Largest payload a decoder looks at (bytes); bigger ones are rejected unread."""

MAX_STR_LEN = 64 * 1024
MAX_ARRAY_LEN = 65_536
MAX_MAP_LEN = 4096
MAX_DEPTH = 16
"""Nesting limit of JSON-like values (``meta`` of weights); msgpack's own is ~1024."""

INT64_MAX = 2**63 - 1
MAX_NDIM = 32
MAX_EXTENT = 2**40
"""Limit of an array's shape: dimensions, and product of the non-zero sizes."""

DTYPES: frozenset[str] = frozenset({
    "|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8",
})
"""Dtypes an array may have on the wire (numpy ``dtype.str``; ``|`` = single byte)."""

_NP_DTYPES = {code: np.dtype(code) for code in DTYPES}
_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})

NAME_PATTERN = r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}"
"""A name that is one safe key-expression chunk: run names, roles, components."""


class ProtocolError(ValueError):
    """A payload or message field is malformed; the message names type and field."""


def short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for error messages about hostile input."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def unpack(payload: bytes | bytearray | memoryview, max_bytes: int = MAX_PAYLOAD_BYTES
           ) -> dict[str, Any]:
    """Parse one msgpack map under size limits; any failure becomes a ProtocolError."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload: expected bytes, got {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > max_bytes:
        raise ProtocolError(f"payload: {size} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(
            payload, raw=False, use_list=True, strict_map_key=True, timestamp=0,
            max_str_len=MAX_STR_LEN, max_bin_len=max_bytes, max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN, max_ext_len=0)
    except Exception as exc:  # noqa: BLE001 - msgpack raises ValueError, TypeError, its own...
        raise ProtocolError(f"payload: not a valid msgpack message "
                            f"({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"payload: expected a msgpack map, got {type(obj).__name__}")
    return obj


def pack(obj: dict[str, Any]) -> bytes:
    """msgpack-encode a wire map (``bin`` for bytes / memoryviews, ``str`` for text)."""
    return msgpack.packb(obj, use_bin_type=True)


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """The wire map of an array: little-endian, C order; no copy when already so."""
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    if a.dtype.str not in DTYPES:
        raise ProtocolError(f"array: dtype {a.dtype.str} is not one of {sorted(DTYPES)}")
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": memoryview(a).cast("B")}


def decode_array(where: str, obj: Any, dtype: str | None = None, ndim: int | None = None
                 ) -> np.ndarray:
    """Read-only array from its wire map, a view of its ``data`` bin (no copy); checks
    keys, dtype (``dtype`` if given, else the allow-list), ``ndim`` and that the byte
    count matches the shape exactly; values are :func:`check_values`' job."""
    try:
        dt, shape, data = obj["dtype"], obj["shape"], obj["data"]
        if len(obj) != 3:
            raise KeyError
    except (TypeError, KeyError):
        got = sorted(map(str, obj)) if isinstance(obj, dict) else type(obj).__name__
        raise ProtocolError(f"{where}: expected an array map with keys "
                            f"{sorted(_ARRAY_KEYS)}, got {short(got)}") from None
    if dtype is None:
        if dt.__class__ is not str or dt not in DTYPES:
            raise ProtocolError(f"{where}: dtype {short(dt)} is not one of "
                                f"{sorted(DTYPES)}")
    elif dt != dtype:  # (a dtype that a field fixes is one of DTYPES)
        raise ProtocolError(f"{where}: dtype must be {dtype!r}, got {short(dt)}")
    if shape.__class__ is not list or len(shape) > MAX_NDIM:
        raise ProtocolError(f"{where}: shape must be a list of <= {MAX_NDIM} ints, got "
                            f"{short(shape)}")
    if ndim is not None and len(shape) != ndim:
        raise ProtocolError(f"{where}: expected {ndim} dimension(s), got shape "
                            f"{short(shape)}")
    count = extent = 1  # extent: zero dims count as 1, so numpy can always build it
    for s in shape:
        if s.__class__ is not int or s < 0:
            raise ProtocolError(f"{where}: shape must hold non-negative ints, got "
                                f"{short(shape)}")
        count *= s
        extent *= s or 1
    if extent > MAX_EXTENT:
        raise ProtocolError(f"{where}: shape {short(shape)} is too large")
    np_dtype = _NP_DTYPES[dt]
    if data.__class__ is not bytes:
        raise ProtocolError(f"{where}: data must be msgpack bin, got {type(data).__name__}")
    if len(data) != count * np_dtype.itemsize:
        raise ProtocolError(f"{where}: {len(data)} data bytes do not match shape {shape} "
                            f"of {dt} ({count * np_dtype.itemsize} bytes)")
    return np.frombuffer(data, np_dtype).reshape(tuple(shape))


def check_array(where: str, value: Any, dtype: str, ndim: int) -> np.ndarray:
    """``value`` as an array of ``dtype`` and ``ndim``; casts only within a kind
    (float64 -> float32 yes, float -> bool no). Values are :func:`check_values`' job."""
    try:
        a = np.asarray(value)
        if a.dtype.str != dtype:
            if not np.can_cast(a.dtype, dtype, casting="same_kind"):
                raise ProtocolError(f"{where}: dtype {a.dtype.str} cannot become {dtype}")
            a = a.astype(dtype)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ProtocolError):
            raise
        raise ProtocolError(f"{where}: not an array of {dtype} ({exc})") from None
    if a.ndim != ndim:
        raise ProtocolError(f"{where}: expected {ndim} dimension(s), got shape {a.shape}")
    return a


def all_finite(a: np.ndarray) -> bool:
    """Whether a float array holds no NaN and no +-Inf (exact; raises no FP warning)."""
    return np.count_nonzero(np.isfinite(a)) == a.size  # not .all(): 2x faster


def bool_bytes_ok(data: bytes) -> bool:
    """Whether every byte of a ``|b1`` array's data is 0x00 or 0x01."""
    return not data.translate(None, b"\x00\x01")


def check_values(where: str, a: np.ndarray) -> None:
    """Float arrays must be finite; bool arrays must hold only the bytes 0 and 1."""
    kind = a.dtype.kind
    if kind == "f" and not all_finite(a):
        raise ProtocolError(f"{where}: contains NaN or Inf")
    if kind == "b" and not bool_bytes_ok(a.tobytes()):
        raise ProtocolError(f"{where}: bool bytes must be 0 or 1")


def check_int(where: str, value: Any, lo: int = 0, hi: int = INT64_MAX) -> int:
    """An integer (not a bool) in ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ProtocolError(f"{where}: expected an int, got {type(value).__name__}")
    value = int(value)
    if not lo <= value <= hi:
        raise ProtocolError(f"{where}: {value} is outside [{lo}, {hi}]")
    return value


def check_float(where: str, value: Any, lo: float = -math.inf, hi: float = math.inf
                ) -> float:
    """A finite real number in ``[lo, hi]`` (ints accepted)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ProtocolError(f"{where}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or not lo <= value <= hi:
        raise ProtocolError(f"{where}: {value} is not a finite number in [{lo}, {hi}]")
    return value


def check_str(where: str, value: Any, max_len: int = 256, choices: tuple[str, ...] = (),
              allow_empty: bool = False) -> str:
    """A string of at most ``max_len`` characters, one of ``choices`` when given."""
    if not isinstance(value, str):
        raise ProtocolError(f"{where}: expected a str, got {type(value).__name__}")
    if len(value) > max_len or (not value and not allow_empty):
        raise ProtocolError(f"{where}: string length {len(value)} is not within "
                            f"[{0 if allow_empty else 1}, {max_len}]")
    if choices and value not in choices:
        raise ProtocolError(f"{where}: {short(value)} is not one of {list(choices)}")
    return value


def check_json(where: str, value: Any, depth: int = 0) -> Any:
    """A JSON-like value: None, bool, int, finite float, str, list, str-keyed dict."""
    if depth > MAX_DEPTH:
        raise ProtocolError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return check_int(where, value, -INT64_MAX - 1, INT64_MAX)
    if isinstance(value, numbers.Real):
        return check_float(where, value)
    if isinstance(value, (list, tuple)):
        return [check_json(f"{where}[{i}]", v, depth + 1) for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {check_str(f"{where} key", k, allow_empty=True):
                check_json(f"{where}.{k}", v, depth + 1) for k, v in value.items()}
    raise ProtocolError(f"{where}: {type(value).__name__} is not JSON-like")


def check_keys(where: str, wire: dict[str, Any], required: frozenset[str],
               optional: frozenset[str] = frozenset()) -> None:
    """Exactly the ``required`` keys plus any of ``optional``; nothing unknown."""
    keys = wire.keys()
    if missing := required - keys:
        raise ProtocolError(f"{where}: missing field(s) {sorted(missing)}")
    if unknown := keys - required - optional:
        raise ProtocolError(f"{where}: unknown field(s) {sorted(map(str, unknown))}")
