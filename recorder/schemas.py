"""JSON schemas of everything the recorder writes.

- Raw channels (``message_encoding="msgpack"``): one schema per zenav message type,
  generated from the message dataclasses of :mod:`protocol.messages` (the same
  ``ARRAYS`` / ``OPTIONAL`` tables the codec checks), so it cannot drift from the wire
  format that ``protocol/MESSAGES.md`` describes. An array field is the codec's map
  ``{"dtype", "shape", "data"}``; ``data`` is msgpack ``bin``, which JSON Schema has no
  type for, so it is described but not typed.
- Foxglove channels (``message_encoding="json"``): the official schemas copied unchanged
  into ``recorder/foxglove_schemas/``.
- The plain JSON channels ``/episodes`` and ``/metrics/<component>``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import types
import typing
from importlib import resources
from typing import Any

import numpy as np

from protocol.codec import DTYPES, NAME_PATTERN, PROTOCOL_VERSION
from protocol.messages import MESSAGE_TYPES, NO_LIMIT, NO_POLICY, OUTCOMES, Message

JSONSCHEMA = "jsonschema"
"""``schema.encoding`` of every schema the recorder writes."""

FOXGLOVE_TYPES = ("foxglove.PoseInFrame", "foxglove.LaserScan", "foxglove.FrameTransform",
                  "foxglove.CompressedImage")

_CONSTRAINTS: dict[tuple[str, str], dict[str, Any]] = {
    ("episode", "outcome"): {"enum": list(OUTCOMES)},
    ("episode", "policy_version"): {"type": "integer", "minimum": NO_POLICY},
    ("episode", "wall_time_s"): {"type": "number", "minimum": 0},
    ("depth_reply", "model_ms"): {"type": "number", "minimum": 0},
    ("weights", "algo"): {"type": "string", "minLength": 1, "maxLength": 64},
    ("metrics", "component"): {"type": "string", "pattern": f"^{NAME_PATTERN}$"},
    ("receipts", "headroom"): {"type": "integer", "minimum": NO_LIMIT},
}
"""Field constraints of MESSAGES.md beyond the type (``(TYPE, field) -> schema``); every
other int field is >= 0, as :func:`protocol.codec.check_int` requires by default."""

_DATA = {"description": "raw little-endian C-order array bytes (msgpack bin)"}


def _dim_schema(dim: str | int, dims: dict[str, tuple[int, int]]) -> dict[str, Any]:
    """One shape entry: a fixed size, or a named size within ``dims[name]``."""
    if isinstance(dim, int):
        return {"const": dim}
    lo, hi = dims.get(dim, (0, None))
    return {"type": "integer", "minimum": lo, "description": dim} | (
        {"maximum": hi} if hi is not None else {})


def _array_schema(dtype: str | None, shape: tuple[str | int, ...] | None,
                  dims: dict[str, tuple[int, int]] | None = None) -> dict[str, Any]:
    """An array map; ``shape`` symbolic as in ``Message.ARRAYS`` (None = any shape).
    JSON Schema cannot say that a named size agrees across arrays; the codec checks it."""
    if shape is None:
        shape_schema: dict[str, Any] = {"type": "array",
                                        "items": {"type": "integer", "minimum": 0}}
    else:
        shape_schema = {"type": "array", "prefixItems": [_dim_schema(d, dims or {})
                                                         for d in shape],
                        "minItems": len(shape), "maxItems": len(shape),
                        "description": f"({', '.join(map(str, shape))})"}
    return {
        "type": "object",
        "description": "array: numpy dtype string, shape, C-order bytes",
        "properties": {
            "dtype": {"const": dtype} if dtype else {"enum": sorted(DTYPES)},
            "shape": shape_schema,
            "data": _DATA,
        },
        "required": ["dtype", "shape", "data"],
        "additionalProperties": False,
    }


def _hint_schema(hint: Any) -> dict[str, Any]:
    """JSON schema of one scalar / map field from its type hint."""
    if hint is int:
        return {"type": "integer", "minimum": 0}
    if hint is float:
        return {"type": "number"}
    if hint is str:
        return {"type": "string"}
    if typing.get_origin(hint) is dict:
        _, value_hint = typing.get_args(hint)
        if value_hint is np.ndarray:
            return {"type": "object", "additionalProperties": _array_schema(None, None)}
        if value_hint is Any:
            return {"type": "object"}
        names = {bool: "boolean", int: "integer", float: "number", str: "string"}
        return {"type": "object", "additionalProperties": {
            "type": [names[h] for h in typing.get_args(value_hint)]}}
    raise TypeError(f"no JSON schema for type hint {hint!r}")


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON schema of the msgpack map of message class ``cls``."""
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {"v": {"const": PROTOCOL_VERSION}, "type": {"const": cls.TYPE}}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in cls.ARRAYS:
            dtype, shape = cls.ARRAYS[f.name]
            schema = _array_schema(dtype, shape, cls.DIMS)
        else:
            schema = _hint_schema(_without_none(hints[f.name]))
        schema = _CONSTRAINTS.get((cls.TYPE, f.name), schema)
        if f.name in cls.OPTIONAL:
            schema = {"anyOf": [schema, {"type": "null"}]}
        props[f.name] = schema
    required = ["v", "type"] + [f.name for f in dataclasses.fields(cls)  # type: ignore
                                if f.name not in cls.OPTIONAL]
    return {
        "title": schema_name(cls),
        "description": " ".join((cls.__doc__ or "").split()),
        "type": "object",
        "properties": props,
        "required": required,
        "additionalProperties": False,
    }


def _without_none(hint: Any) -> Any:
    """``X`` from ``X | None``; any other hint unchanged."""
    if isinstance(hint, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def schema_name(cls: type[Message]) -> str:
    """``zenav.<ClassName>``, e.g. ``zenav.TransitionBatch``."""
    return f"zenav.{cls.__name__}"


@functools.cache
def message_schemas() -> dict[str, tuple[str, bytes]]:
    """``message TYPE -> (schema name, schema JSON bytes)`` for every zenav message."""
    return {t: (schema_name(c), _dump(message_schema(c))) for t, c in MESSAGE_TYPES.items()}


@functools.cache
def foxglove_schema(name: str) -> bytes:
    """The official JSON schema of Foxglove type ``name`` (``foxglove.LaserScan`` ...)."""
    if name not in FOXGLOVE_TYPES:
        raise ValueError(f"no Foxglove schema {name!r} shipped; have {list(FOXGLOVE_TYPES)}")
    file = resources.files("recorder.foxglove_schemas") / f"{name.split('.', 1)[1]}.json"
    return file.read_bytes()


_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0},
    "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"]}

EPISODE_JSON_SCHEMA: dict[str, Any] = {
    "title": "zenav.json.Episode",
    "description": "One finished episode of one actor (EpisodeStats as JSON).",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "actor_id": {"type": "integer", "minimum": 0},
        "episode": {"type": "integer", "minimum": 0},
        "episode_return": {"type": "number"},
        "length": {"type": "integer", "minimum": 0},
        "goals_reached": {"type": "integer", "minimum": 0},
        "outcome": {"enum": list(OUTCOMES)},
        "policy_version": {"type": "integer", "minimum": -1},
        "env_steps": {"type": "integer", "minimum": 0},
        "wall_time_s": {"type": "number", "minimum": 0},
    },
    "required": ["timestamp", "actor_id", "episode", "episode_return", "length",
                 "goals_reached", "outcome", "policy_version", "env_steps", "wall_time_s"],
    "additionalProperties": False,
}

METRICS_JSON_SCHEMA: dict[str, Any] = {
    "title": "zenav.json.Metrics",
    "description": "Named scalars of one component (Metrics as JSON); plot "
                   "/metrics/<component>.values.<name>.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "component": {"type": "string"},
        "values": {"type": "object", "additionalProperties": {
            "type": ["boolean", "integer", "number", "string"]}},
    },
    "required": ["timestamp", "component", "values"],
    "additionalProperties": False,
}


def _dump(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, indent=1).encode()


def json_schema(name: str) -> bytes:
    """Schema bytes of a JSON channel type: a Foxglove type or ``zenav.json.Episode`` /
    ``zenav.json.Metrics``."""
    if name == EPISODE_JSON_SCHEMA["title"]:
        return _dump(EPISODE_JSON_SCHEMA)
    if name == METRICS_JSON_SCHEMA["title"]:
        return _dump(METRICS_JSON_SCHEMA)
    return foxglove_schema(name)
