"""Message codec: round trips of every message, and rejection of malformed payloads
(random bytes, random msgpack, mutated valid payloads, NaN / Inf, bad shapes, dtypes,
versions, sizes) with ProtocolError and never another exception."""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocol import codec
from protocol.messages import (
    MAX_DIM,
    MAX_ROWS,
    MESSAGE_TYPES,
    NO_POLICY,
    RECORDER_COLUMNS,
    DepthReply,
    DepthRequest,
    EpisodeStats,
    Message,
    Metrics,
    PolicyWeights,
    ProtocolError,
    TransitionBatch,
    TransitionsDecoder,
    decode,
    decode_depth_reply,
    decode_depth_request,
    decode_episode,
    decode_metrics,
    decode_transitions,
    decode_weights,
)
from protocol.messages import _match_layout as match_layout
from protocol.messages import _transitions_fast as transitions_fast

ROOT = Path(__file__).resolve().parents[1]
FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


# -- strategies ---------------------------------------------------------------------------

def f32(shape, lo: float = -1e6, hi: float = 1e6):
    return hnp.arrays(np.float32, shape, elements=st.floats(lo, hi, width=32))


@st.composite
def transition_batches(draw) -> TransitionBatch:
    n = draw(st.integers(1, 12))
    obs_dim, act_dim = draw(st.integers(1, 20)), draw(st.integers(1, 4))
    per_row = draw(st.booleans())
    return TransitionBatch(
        actor_id=draw(st.integers(0, 2**40)), seq=draw(st.integers(0, 2**40)),
        first_step=draw(st.integers(0, 2**40)),
        policy_version=(draw(hnp.arrays(np.int64, n, elements=st.integers(NO_POLICY, 10**9)))
                        if per_row else draw(st.integers(NO_POLICY, 10**9))),
        obs=draw(f32((n, obs_dim))), action=draw(f32((n, act_dim), -1, 1)),
        reward=draw(f32(n)), next_obs=draw(f32((n, obs_dim))),
        terminated=draw(hnp.arrays(bool, n)), truncated=draw(hnp.arrays(bool, n)),
        sent_time_ns=draw(st.integers(0, 2**63 - 1)),
        pose=draw(st.none() | f32((n, 3))),
        ranges_m=draw(st.none() | f32((n, draw(st.integers(1, 16))), 0, 100)))


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**63 - 1)
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=4),
    max_leaves=12)


@st.composite
def policy_weights(draw) -> PolicyWeights:
    names = draw(st.lists(st.text(min_size=1, max_size=12), max_size=4, unique=True))
    arrays = {name: draw(f32(hnp.array_shapes(min_dims=1, max_dims=3, max_side=5)))
              for name in names}
    return PolicyWeights(version=draw(st.integers(0, 10**9)),
                         algo=draw(st.sampled_from(["sac", "ddpg"])),
                         meta=draw(st.dictionaries(st.text(max_size=8), json_like,
                                                   max_size=5)),
                         arrays=arrays, updates=draw(st.integers(0, 10**9)))


episode_stats = st.builds(
    EpisodeStats, actor_id=st.integers(0, 1000), episode=st.integers(0, 10**6),
    episode_return=st.floats(-1e6, 1e6), length=st.integers(0, 10**6),
    goals_reached=st.integers(0, 100),
    outcome=st.sampled_from(["collision", "timeout", "done", "aborted"]),
    policy_version=st.integers(NO_POLICY, 10**6), env_steps=st.integers(0, 10**9),
    wall_time_s=st.floats(0, 1e5))

metrics = st.builds(
    Metrics, component=st.from_regex(r"[a-z][a-z0-9_-]{0,15}", fullmatch=True),
    values=st.dictionaries(
        st.text(min_size=1, max_size=16),
        st.booleans() | st.integers(-2**63, 2**63 - 1) | st.text(max_size=20)
        | st.floats(allow_nan=False, allow_infinity=False), max_size=8))

depth_requests = st.builds(
    DepthRequest, actor_id=st.integers(0, 1000), frame_id=st.integers(0, 10**9),
    rgb=hnp.arrays(np.uint8, st.tuples(st.integers(1, 12), st.integers(1, 12),
                                       st.just(3))))


@st.composite
def depth_replies(draw) -> DepthReply:
    if draw(st.booleans()):
        return DepthReply.failure(draw(st.integers(0, 99)), draw(st.integers(0, 99)),
                                  draw(st.text(min_size=1, max_size=40)))
    return DepthReply(actor_id=draw(st.integers(0, 99)), frame_id=draw(st.integers(0, 99)),
                      ranges=draw(f32(st.integers(1, 20), 0, 100)),
                      model_ms=draw(st.floats(0, 1e4)),
                      disparity=draw(st.none() | f32(st.integers(1, 20), 0, 1)))


any_message = st.one_of(transition_batches(), policy_weights(), episode_stats, metrics,
                        depth_requests, depth_replies())

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats()
    | st.text(max_size=12) | st.binary(max_size=24),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.text(max_size=8), inner, max_size=4),
    max_leaves=16)


# -- helpers ------------------------------------------------------------------------------

def assert_same(a: Message, b: Message) -> None:
    """Field by field equality, arrays compared by dtype, shape and bytes."""
    assert type(a) is type(b)
    for name in a._layout().names:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
        elif isinstance(x, dict) and x and all(isinstance(v, np.ndarray) for v in x.values()):
            assert x.keys() == y.keys()
            for k in x:
                assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k])
        else:
            assert x == y, name


def decode_or_reject(payload: bytes) -> Message | None:
    """Decode; a rejection must be a ProtocolError (anything else fails the test). An
    accepted payload must describe a valid message that round trips."""
    try:
        msg = decode(payload)
    except ProtocolError:
        return None
    assert_same(decode(msg.encode()), msg)
    return msg


def batch(n: int = 4, obs_dim: int = 3, act_dim: int = 2, **changes) -> TransitionBatch:
    rng = np.random.default_rng(n)
    fields = {"actor_id": 1, "seq": 7, "first_step": 100, "policy_version": np.arange(n),
              "obs": rng.standard_normal((n, obs_dim)),
              "action": rng.uniform(-1, 1, (n, act_dim)), "reward": rng.standard_normal(n),
              "next_obs": rng.standard_normal((n, obs_dim)), "terminated": np.zeros(n, bool),
              "truncated": np.ones(n, bool)}
    fields.update(changes)
    return TransitionBatch(**fields)


def wire(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode())


def repack(w: dict) -> bytes:
    return msgpack.packb(w, use_bin_type=True)


def rejected(payload: bytes, match: str) -> ProtocolError:
    with pytest.raises(ProtocolError, match=match) as info:
        decode(payload)
    return info.value


# -- round trips --------------------------------------------------------------------------

@given(any_message)
@settings(max_examples=150, deadline=None)
def test_every_message_round_trips(msg: Message):
    payload = msg.encode()
    back = decode(payload)
    assert_same(back, msg)
    assert back.encode() == payload  # canonical: encoding is deterministic


def test_typed_decoders_return_their_type_and_refuse_others():
    cases = [(batch(), decode_transitions),
             (PolicyWeights(3, "sac", {"a": 1}, {"w": np.ones(2, np.float32)}, 9),
              decode_weights),
             (EpisodeStats(0, 1, 2.5, 10, 1, "timeout", 3, 99, 1.5), decode_episode),
             (Metrics("learner", {"updates_per_s": 12.5}), decode_metrics),
             (DepthRequest(0, 1, np.zeros((4, 5, 3), np.uint8)), decode_depth_request),
             (DepthReply(0, 1, np.ones(10, np.float32), 3.5), decode_depth_reply)]
    assert {type(m).TYPE for m, _ in cases} == set(MESSAGE_TYPES)
    for msg, typed in cases:
        assert_same(typed(msg.encode()), msg)
        other = cases[(cases.index((msg, typed)) + 1) % len(cases)][0]
        with pytest.raises(ProtocolError, match=f"{msg.TYPE}: got a"):
            typed(other.encode())


def test_transition_batch_conveniences():
    b = batch(5, 14, 2, policy_version=3, pose=np.zeros((5, 3)), ranges_m=np.ones((5, 10)))
    assert (len(b), b.obs_dim, b.act_dim) == (5, 14, 2)
    assert b.policy_version.tolist() == [3] * 5 and b.policy_version.dtype == np.int64
    assert b.obs.dtype == np.float32  # float64 input is cast within its kind
    back = decode_transitions(b.encode())
    assert back.ranges_m.shape == (5, 10) and back.pose.shape == (5, 3)
    assert not back.obs.flags.writeable  # a view of the payload: copy to modify
    assert decode_transitions(batch(2).encode()).pose is None


def test_policy_weights_carry_an_exported_policy_unchanged():
    class Exported:  # the protocol.policy.ExportedPolicy interface the message relies on
        version, algo = 12, "sac"

        def to_arrays(self):
            return ({"mu.weight": np.arange(6, dtype=np.float32).reshape(2, 3)},
                    {"format": "zenav-policy-1", "hidden": [256, 256], "log_std_min": -20.0})

    msg = decode_weights(PolicyWeights.from_exported(Exported(), updates=2400).encode())
    assert (msg.version, msg.algo, msg.updates) == (12, "sac", 2400)
    assert msg.meta == Exported().to_arrays()[1]
    assert np.array_equal(msg.arrays["mu.weight"], Exported().to_arrays()[0]["mu.weight"])


def test_depth_reply_failure_carries_no_ranges():
    back = decode_depth_reply(DepthReply.failure(2, 5, "model not loaded").encode())
    assert back.error == "model not loaded" and back.ranges.shape == (0,)
    with pytest.raises(ProtocolError, match="depth_reply.ranges: empty"):
        DepthReply(2, 5, np.zeros(0, np.float32))


# -- fuzzing: never anything but ProtocolError --------------------------------------------

@given(st.binary(max_size=300))
@FUZZ
def test_random_bytes_are_rejected_cleanly(data: bytes):
    decode_or_reject(data)


@given(msgpack_values)
@FUZZ
def test_random_msgpack_is_rejected_cleanly(value):
    assert decode_or_reject(msgpack.packb(value, use_bin_type=True)) is None


@given(st.sampled_from(sorted(MESSAGE_TYPES)),
       st.dictionaries(st.text(max_size=12), msgpack_values, max_size=8))
@FUZZ
def test_random_fields_under_a_valid_header_are_rejected_cleanly(typ, fields):
    decode_or_reject(repack({"v": codec.PROTOCOL_VERSION, "type": typ, **fields}))


@given(any_message, st.data())
@FUZZ
def test_mutated_valid_payloads_are_rejected_cleanly(msg, data):
    """Replace, drop or add one field (at the top or inside an array map)."""
    w = wire(msg)
    target = w
    arrays = [k for k, v in w.items() if isinstance(v, dict) and "data" in v]
    if arrays and data.draw(st.booleans()):
        target = w[data.draw(st.sampled_from(arrays))]
    key = data.draw(st.sampled_from(sorted(target)) | st.text(max_size=6))
    action = data.draw(st.sampled_from(["replace", "drop"]))
    if action == "drop":
        target.pop(key, None)
    else:
        target[key] = data.draw(msgpack_values)
    decode_or_reject(repack(w))


@given(any_message, st.data())
@FUZZ
def test_flipped_and_truncated_payloads_are_rejected_cleanly(msg, data):
    payload = bytearray(msg.encode())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] ^= data.draw(st.integers(1, 255))
    decode_or_reject(bytes(payload))
    cut = data.draw(st.integers(0, len(payload) - 1))
    assert decode_or_reject(msg.encode()[:cut]) is None


# -- targeted rejections: the error names type and field ----------------------------------

def test_version_and_type_are_checked_first():
    w = wire(batch())
    rejected(repack({**w, "v": 2}), r"transitions\.v: protocol version 2, this decoder "
                                     r"speaks 1")
    rejected(repack({**w, "v": "1"}), r"transitions\.v")
    rejected(repack({k: v for k, v in w.items() if k != "v"}), r"transitions\.v")
    rejected(repack({**w, "type": "transition"}), r"payload\.type: 'transition' is not one of")
    rejected(repack({**w, "type": [1]}), r"payload\.type")
    rejected(msgpack.packb([1, 2]), "expected a msgpack map, got list")
    rejected(b"", "not a valid msgpack message")
    rejected(batch().encode() + b"\x00", "not a valid msgpack message")


def test_missing_and_unknown_fields():
    w = wire(batch())
    rejected(repack({k: v for k, v in w.items() if k != "reward"}),
             r"transitions: missing field\(s\) \['reward'\]")
    rejected(repack({**w, "rewards": w["reward"]}),
             r"transitions: unknown field\(s\) \['rewards'\]")


@pytest.mark.parametrize("field", ["obs", "action", "reward", "next_obs"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_are_rejected(field, bad):
    w = wire(batch())
    a = np.frombuffer(w[field]["data"], np.float32).copy()
    a[-1] = bad
    w[field]["data"] = a.tobytes()
    rejected(repack(w), rf"transitions\.{field}: contains NaN or Inf")
    with pytest.raises(ProtocolError, match=rf"transitions\.{field}: contains NaN"):
        batch(**{field: a.reshape(np.shape(getattr(batch(), field)))})


def test_inconsistent_shapes_are_rejected():
    rejected(repack({**wire(batch()), "reward": codec.encode_array(np.zeros(3, np.float32))}),
             r"transitions\.reward: expected shape \(N=4\), got \(3,\)")
    rejected(repack({**wire(batch()), "next_obs": codec.encode_array(
        np.zeros((4, 5), np.float32))}), r"transitions\.next_obs: expected shape \(N=4, "
                                         r"obs_dim=3\), got \(4, 5\)")
    rejected(repack({**wire(batch()), "pose": codec.encode_array(
        np.zeros((4, 2), np.float32))}), r"transitions\.pose: expected shape \(N=4, 3\)")
    rejected(repack({**wire(batch()), "obs": codec.encode_array(np.zeros(4, np.float32))}),
             r"transitions\.obs: expected 2 dimension\(s\)")
    with pytest.raises(ProtocolError, match=r"transitions\.terminated: expected shape"):
        batch(terminated=np.zeros(5, bool))
    with pytest.raises(ProtocolError, match=r"transitions\.obs: N = 0 is outside"):
        batch(0)


def test_bad_dtypes_are_rejected():
    w = wire(batch())
    rejected(repack({**w, "obs": codec.encode_array(np.zeros((4, 3), np.float64))}),
             r"transitions\.obs: dtype must be '<f4', got '<f8'")
    big_endian = {**w["obs"], "dtype": ">f4"}
    rejected(repack({**w, "obs": big_endian}), r"transitions\.obs: dtype must be '<f4'")
    weights = wire(PolicyWeights(1, "sac", {}, {"w": np.ones(2, np.float32)}, 0))
    weights["arrays"]["w"]["dtype"] = "O"
    rejected(repack(weights), r"weights\.arrays\['w'\]: dtype 'O' is not one of")
    weights["arrays"]["w"]["dtype"] = "<c8"
    rejected(repack(weights), r"weights\.arrays\['w'\]: dtype '<c8'")
    with pytest.raises(ProtocolError, match=r"transitions\.terminated: dtype <f4 cannot"):
        batch(terminated=np.zeros(4, np.float32))
    with pytest.raises(ProtocolError, match=r"weights\.arrays\['s'\]: dtype <U1"):
        PolicyWeights(1, "sac", {}, {"s": np.array(["a"])}, 0)


def test_array_maps_are_checked_exactly():
    w = wire(batch())
    for bad, match in [({**w["reward"], "data": w["reward"]["data"][:-1]},
                        r"transitions\.reward: 15 data bytes do not match shape \[4\]"),
                       ({**w["reward"], "shape": [-4]}, "non-negative ints"),
                       ({**w["reward"], "shape": [4.0]}, "non-negative ints"),
                       ({**w["reward"], "shape": "4"}, "shape must be a list"),
                       ({**w["reward"], "data": "text"}, "data must be msgpack bin"),
                       ({**w["reward"], "extra": 1}, "expected an array map with keys"),
                       ([1, 2, 3], "expected an array map")]:
        rejected(repack({**w, "reward": bad}), match)
    terminated = {**w["terminated"], "data": b"\x00\x02\x00\x01"}
    rejected(repack({**w, "terminated": terminated}),
             r"transitions\.terminated: bool bytes must be 0 or 1")


def test_scalar_fields_are_typed_and_ranged():
    w = wire(batch())
    rejected(repack({**w, "seq": -1}), r"transitions\.seq: -1 is outside")
    rejected(repack({**w, "seq": 1.0}), r"transitions\.seq: expected an int, got float")
    rejected(repack({**w, "actor_id": True}), r"transitions\.actor_id: expected an int")
    rejected(repack({**w, "policy_version": codec.encode_array(np.full(4, -2))}),
             r"transitions\.policy_version: must be >= -1")
    ep = wire(EpisodeStats(0, 1, 2.5, 10, 1, "timeout", 3, 99, 1.5))
    rejected(repack({**ep, "outcome": "crashed"}), r"episode\.outcome: 'crashed' is not one")
    rejected(repack({**ep, "episode_return": math.nan}), r"episode\.episode_return")
    m = wire(Metrics("learner", {"x": 1}))
    rejected(repack({**m, "values": {"x": math.inf}}), r"metrics\.values\['x'\]")
    rejected(repack({**m, "values": {"x": [1]}}), r"metrics\.values\['x'\]")
    rejected(repack({**m, "component": "a/b"}), r"metrics\.component: 'a/b' must match")
    rq = wire(DepthRequest(0, 1, np.zeros((2, 2, 3), np.uint8)))
    rejected(repack({**rq, "rgb": codec.encode_array(np.zeros((2, 2, 4), np.uint8))}),
             r"depth_request\.rgb: expected shape \(H=2, W=2, 3\)")
    rejected(repack({**rq, "rgb": codec.encode_array(np.zeros((2, 5000, 3), np.uint8))}),
             r"depth_request\.rgb: W = 5000 is outside \[1, 4096\]")
    rp = wire(DepthReply(0, 1, np.ones(3, np.float32)))
    rejected(repack({**rp, "ranges": codec.encode_array(-np.ones(3, np.float32))}),
             r"depth_reply\.ranges: must be >= 0")


def test_meta_must_be_json_like_and_shallow():
    deep: dict = {}
    node = deep
    for _ in range(codec.MAX_DEPTH + 2):
        node["x"] = {}
        node = node["x"]
    w = wire(PolicyWeights(1, "sac", {}, {}, 0))
    rejected(repack({**w, "meta": deep}), r"weights\.meta.*nested deeper than 16")
    rejected(repack({**w, "meta": {"blob": b"\x00"}}), r"weights\.meta\.blob: bytes is not")
    rejected(repack({**w, "meta": [1]}), r"weights\.meta: expected a map")
    rejected(repack({**w, "meta": {"x": math.nan}}), r"weights\.meta\.x")


def test_size_limits_come_before_parsing():
    payload = batch(64, 14, 2).encode()
    with pytest.raises(ProtocolError, match=rf"payload: {len(payload)} bytes exceeds the "
                                            rf"limit of 1000"):
        decode(payload, max_bytes=1000)
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode_transitions(payload, max_bytes=1000)
    # msgpack's own limits: a string longer than MAX_STR_LEN, a too long array
    rejected(msgpack.packb({"v": 1, "type": "x" * (codec.MAX_STR_LEN + 1)}),
             "not a valid msgpack message")
    rejected(msgpack.packb({"v": 1, "type": "metrics",
                            "values": list(range(codec.MAX_ARRAY_LEN + 1))}),
             "not a valid msgpack message")
    rejected(msgpack.packb({"v": 1, "type": "metrics", "values": {
        str(i): i for i in range(codec.MAX_MAP_LEN + 1)}}), "not a valid msgpack message")
    rejected(msgpack.packb({"v": 1, "type": "metrics", "x": msgpack.ExtType(1, b"abc")}),
             "not a valid msgpack message")


def test_oversized_arrays_are_rejected():
    w = wire(batch())
    rows = MAX_ROWS + 1
    huge = {"dtype": "<f4", "shape": [rows], "data": bytes(4 * rows)}
    rejected(repack({**w, "reward": huge}), r"transitions\.reward: expected shape \(N=4\)")
    rejected(repack({**w, "reward": {**huge, "shape": [2**62, 2**62]}}),
             "expected 1 dimension")
    weights = wire(PolicyWeights(1, "sac", {}, {"w": np.ones(1, np.float32)}, 0))
    weights["arrays"]["w"] = {"dtype": "<f4", "shape": [2**31, 2**31, 0], "data": b""}
    rejected(repack(weights), r"weights\.arrays\['w'\]: shape .* is too large")
    weights["arrays"]["w"] = {"dtype": "<f4", "shape": [1] * 40, "data": bytes(4)}
    rejected(repack(weights), "shape must be a list of <= 32 ints")
    with pytest.raises(ProtocolError, match=r"transitions\.obs: obs_dim = 5000 is outside"):
        batch(2, 5000)


def test_error_messages_stay_short_on_hostile_input():
    err = rejected(repack({**wire(batch()), "type": "z" * 60_000}), "payload.type")
    assert len(str(err)) < 300


# -- the transitions fast path: it accepts exactly what the generic path accepts ----------

def generic_transitions(w: dict) -> TransitionBatch | None:
    """The generic decoder (``Message.from_wire`` + ``__post_init__``), None on rejection."""
    try:
        return Message.from_wire.__func__(TransitionBatch, w)
    except ProtocolError:
        return None


FLOAT_COLUMNS = ("obs", "action", "reward", "next_obs", "pose", "ranges_m")


@st.composite
def transitions_wire_mutations(draw) -> dict:
    """The wire map of a valid batch, then none, one or several of the edits a hostile or
    broken sender could make: NaN / Inf / a negative range in any float column, a bad
    bool byte, a policy version < -1, shape entries that are bools, floats, negative,
    zero or huge, a wrong dtype, extra or missing keys, any msgpack value anywhere."""
    w = wire(draw(transition_batches()))
    arrays = [k for k, v in w.items() if isinstance(v, dict)]

    def column(names, itemsize: int) -> dict | None:
        """One of the array maps ``names`` that still holds whole elements, if any."""
        names = [k for k in names if isinstance(w.get(k), dict)
                 and isinstance(w[k].get("data"), bytes) and w[k]["data"]
                 and len(w[k]["data"]) % itemsize == 0]
        return w[draw(st.sampled_from(names))] if names else None

    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["float", "bool", "version", "shape", "dtype", "key",
                                     "scalar", "value", "array_value", "drop", "nil"]))
        name = draw(st.sampled_from(arrays))
        a = w[name] if isinstance(w.get(name), dict) else None
        if kind == "float" and (col := column(FLOAT_COLUMNS, 4)) is not None:
            x = np.frombuffer(col["data"], np.float32).copy()
            x[draw(st.integers(0, x.size - 1))] = draw(st.sampled_from(
                [math.nan, math.inf, -math.inf, -1.0, -0.0, 3.4e38]))
            col["data"] = x.tobytes()
        elif kind == "bool" and (col := column(["terminated", "truncated"], 1)) is not None:
            b = bytearray(col["data"])
            b[draw(st.integers(0, len(b) - 1))] = draw(st.integers(0, 255))
            col["data"] = bytes(b)
        elif kind == "version" and (col := column(["policy_version"], 8)) is not None:
            v = np.frombuffer(col["data"], np.int64).copy()
            v[draw(st.integers(0, v.size - 1))] = draw(st.sampled_from([-2, -1, 0, 2**62]))
            col["data"] = v.tobytes()
        elif (kind == "shape" and a is not None and isinstance(a.get("shape"), list)
              and a["shape"] and all(type(d) is int for d in a["shape"])):
            shape = list(a["shape"])
            i = draw(st.integers(0, len(shape) - 1))
            # only what msgpack can carry: a second edit of the same dimension must not
            # step past 2**64 - 1 (or below -2**63), which no sender could put on the wire
            shape[i] = draw(st.sampled_from([v for v in (True, False, float(shape[i]),
                                                         -shape[i], 0, shape[i] + 1,
                                                         2**64 - 1, "4", None)
                                             if type(v) is not int or -2**63 <= v < 2**64]))
            a["shape"] = draw(st.sampled_from([shape, shape[:1], [*shape, 1]]))
        elif kind == "dtype" and a is not None:
            a["dtype"] = draw(st.sampled_from([*sorted(codec.DTYPES), ">f4", "f4", 4]))
        elif kind == "scalar":
            w[draw(st.sampled_from(["actor_id", "seq", "first_step", "sent_time_ns"]))] = \
                draw(st.sampled_from([-1, 0, 2**63 - 1, 2**63, 2**64 - 1, True, 1.0, None, "1"]))
        elif kind == "key":
            w[draw(st.sampled_from(["poses", "extra", "v2"]))] = draw(msgpack_values)
        elif kind == "value" and w:
            w[draw(st.sampled_from(sorted(w)))] = draw(msgpack_values)
        elif kind == "array_value" and a is not None:
            a[draw(st.sampled_from(["dtype", "shape", "data", "x"]))] = draw(msgpack_values)
        elif kind == "drop" and w:
            w.pop(draw(st.sampled_from(sorted(w))))
        elif kind == "nil" and w:
            w[draw(st.sampled_from(sorted(w)))] = None
    return w


def assert_paths_agree(w: dict) -> bool:
    """Fast and generic path on copies of ``w``: the same verdict and the same message
    (the fast path may only decline, never accept, what the generic path rejects)."""
    expected = generic_transitions(msgpack.unpackb(repack(w)))
    got = transitions_fast(msgpack.unpackb(repack(w)))
    if expected is None:
        assert got is None, f"the fast path accepted what the generic path rejects: {w}"
        return False
    assert got is not None, f"a valid batch missed the fast path: {w}"
    assert_same(got, expected)
    assert all(not getattr(got, f).flags.writeable for f in TransitionBatch.ARRAYS
               if getattr(got, f) is not None)
    return True


@given(transitions_wire_mutations())
@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fast_transitions_path_agrees_with_the_generic_path(w):
    assert_paths_agree(w)


ODD_VALUES = [None, True, False, -2, -1, 0, 1, 3, 2**63 - 1, 2**63, 2**64 - 1, 1.0, -0.0,
              math.nan, math.inf, "x", "<f4", b"\x00", [], [1], [3, 2], {}, {"a": 1}]


def single_edits(w0: dict):
    """Every one-place edit of a transitions wire map: each field replaced by each odd
    value or dropped, the same inside each array map, each shape entry changed, a
    NaN / Inf / negative value at each end of each float column, each bad bool byte."""
    def edited(change):
        w = msgpack.unpackb(repack(w0))
        change(w)
        return w
    for key in sorted(w0):
        yield edited(lambda w, k=key: w.pop(k))
        for value in ODD_VALUES:
            yield edited(lambda w, k=key, v=value: w.__setitem__(k, v))
        if not isinstance(w0[key], dict):
            continue
        for sub in ("dtype", "shape", "data"):
            yield edited(lambda w, k=key, s=sub: w[k].pop(s))
            for value in [*ODD_VALUES, *sorted(codec.DTYPES)]:
                yield edited(lambda w, k=key, s=sub, v=value: w[k].__setitem__(s, v))
        yield edited(lambda w, k=key: w[k].__setitem__("x", 1))
        for i in range(len(w0[key]["shape"])):
            dim = w0[key]["shape"][i]
            for value in (True, 0, -1, 1.0, float(dim), 2**64 - 1, None, "2"):
                yield edited(lambda w, k=key, i=i, v=value: w[k]["shape"].__setitem__(i, v))
            for delta in (-1, 1):
                yield edited(lambda w, k=key, i=i, d=delta: w[k]["shape"].__setitem__(
                    i, w[k]["shape"][i] + d))
        yield edited(lambda w, k=key: w[k]["shape"].append(1))
        if len(w0[key]["shape"]) == 2:  # the same element count, another shape
            a, b = w0[key]["shape"]
            for shape in ([b, a], [a * b, 1], [1, a * b]):
                yield edited(lambda w, k=key, s=shape: w[k].__setitem__("shape", s))
            item = np.dtype(w0[key]["dtype"]).itemsize  # one column more, data to match
            yield edited(lambda w, k=key, a=a, b=b, i=item: w[k].update(
                shape=[a, b + 1], data=bytes(a * (b + 1) * i)))
        yield edited(lambda w, k=key: w[k].__setitem__("data", w[k]["data"][:-1]))
        yield edited(lambda w, k=key: w[k].__setitem__("data", w[k]["data"] + b"\x00"))
        dtype = np.dtype(w0[key]["dtype"])
        bads = {"f": [math.nan, math.inf, -math.inf, -1.0], "b": [2, 255],
                "i": [-2, -(2**63)]}[dtype.kind]
        for pos in (0, -1):
            for bad in bads:
                def poke(w, k=key, p=pos, b=bad, dt=dtype):
                    x = np.frombuffer(w[k]["data"], np.uint8 if dt.kind == "b" else dt).copy()
                    x[p] = b
                    w[k]["data"] = x.tobytes()
                yield edited(poke)
    for key in ("poses", "Obs", ""):
        yield edited(lambda w, k=key: w.__setitem__(k, 1))


def test_every_single_edit_gets_the_same_verdict_on_both_paths():
    good = batch(3, 2, 2, pose=np.zeros((3, 3)), ranges_m=np.ones((3, 4)))
    for base in (wire(good), wire(batch(3, 2, 2))):
        assert assert_paths_agree(base)
        verdicts = [assert_paths_agree(w) for w in single_edits(base)]
        assert len(verdicts) > 500 and 0 < sum(verdicts) < len(verdicts) / 4


@pytest.mark.parametrize("omit", [(), RECORDER_COLUMNS, ("pose",), ("ranges_m",)])
def test_fast_path_rejects_every_bad_column_with_the_generic_error(omit):
    """Each bad value in each column is rejected, with or without the recorder columns
    omitted, naming the field; an omitted column is dropped unread."""
    good = batch(4, 3, 2, pose=np.zeros((4, 3)), ranges_m=np.ones((4, 5)))
    back = decode_transitions(good.encode(), omit=omit)
    for name in RECORDER_COLUMNS:
        assert (getattr(back, name) is None) == (name in omit)
    for field in ("obs", "action", "reward", "next_obs", "pose", "ranges_m"):
        for bad in (math.nan, math.inf, -math.inf):
            w = wire(good)
            x = np.frombuffer(w[field]["data"], np.float32).copy()
            x[len(x) // 2] = bad
            w[field]["data"] = x.tobytes()
            if field in omit:
                assert getattr(decode_transitions(repack(w), omit=omit), field) is None
                continue
            with pytest.raises(ProtocolError, match=rf"transitions\.{field}: contains NaN"):
                decode_transitions(repack(w), omit=omit)
    for field in ("terminated", "truncated"):
        w = wire(good)
        w[field]["data"] = b"\x00\x01\x02\x00"
        with pytest.raises(ProtocolError, match=rf"transitions\.{field}: bool bytes"):
            decode_transitions(repack(w), omit=omit)
    w = wire(good)
    w["ranges_m"]["data"] = (-np.ones(20, np.float32)).tobytes()
    if "ranges_m" not in omit:
        with pytest.raises(ProtocolError, match=r"transitions\.ranges_m: must be >= 0"):
            decode_transitions(repack(w), omit=omit)
    for shape, match in [([True, 3], "non-negative ints"), ([4.0, 3], "non-negative ints"),
                         ([4, 3, 1], "expected 2 dimension"),
                         ([0, 3], "data bytes do not match"), ([2, 6], r"\(N=4, obs_dim=3\)")]:
        w = wire(good)
        w["next_obs"]["shape"] = shape
        with pytest.raises(ProtocolError, match=match):
            decode_transitions(repack(w), omit=omit)
    with pytest.raises(ValueError, match="not optional columns"):
        decode_transitions(good.encode(), omit=("obs",))


def test_size_limits_hold_on_the_fast_path():
    b = batch(MAX_ROWS, 14, 2)
    w = msgpack.unpackb(b.encode())
    assert_same(transitions_fast(w), b)
    obs = np.frombuffer(w["obs"]["data"], np.float32).copy()
    obs[-1] = math.nan
    w["obs"]["data"] = obs.tobytes()
    assert transitions_fast(w) is None
    # One row or one column past a limit (consistent shapes and data otherwise).
    arr = codec.encode_array
    for n, obs_dim, act_dim, n_ranges, match in [
            (MAX_ROWS + 1, 1, 1, 1, r"N = 65537 is outside"),
            (1, MAX_DIM + 1, 1, 1, r"obs_dim = 4097 is outside"),
            (1, 1, MAX_DIM + 1, 1, r"act_dim = 4097 is outside"),
            (1, 1, 1, MAX_DIM + 1, r"n_ranges = 4097 is outside"),
            (1, MAX_DIM, MAX_DIM, MAX_DIM, None)]:
        w = wire(batch(1, 1, 1, pose=np.zeros((1, 3)), ranges_m=np.zeros((1, 1))))
        w.update(obs=arr(np.zeros((n, obs_dim), np.float32)),
                 next_obs=arr(np.zeros((n, obs_dim), np.float32)),
                 action=arr(np.zeros((n, act_dim), np.float32)),
                 reward=arr(np.zeros(n, np.float32)), terminated=arr(np.zeros(n, bool)),
                 truncated=arr(np.zeros(n, bool)), policy_version=arr(np.zeros(n, np.int64)),
                 pose=arr(np.zeros((n, 3), np.float32)),
                 ranges_m=arr(np.zeros((n, n_ranges), np.float32)))
        w = msgpack.unpackb(repack(w))
        assert (transitions_fast(w) is None) == (match is not None)
        if match:
            with pytest.raises(ProtocolError, match=match):
                decode(repack(w))
        else:
            assert len(decode(repack(w))) == 1


# -- TransitionsDecoder: learnt byte layouts, the same verdicts ----------------------------

def same_verdict(decoder: TransitionsDecoder, payload, omit=RECORDER_COLUMNS) -> bool:
    """``decoder.decode`` and ``decode_transitions`` agree: both reject, or both return
    the same batch. True when accepted."""
    try:
        expected = decode_transitions(payload, omit=omit)
    except ProtocolError:
        expected = None
    try:
        got = decoder.decode(payload)
    except ProtocolError:
        got = None
    assert (got is None) == (expected is None), f"verdicts differ on {bytes(payload)!r}"
    if got is not None:
        assert_same(got, expected)
        assert all(not getattr(got, f).flags.writeable for f in TransitionBatch.ARRAYS
                   if getattr(got, f) is not None)
    return got is not None


def layout_accepts(decoder: TransitionsDecoder, payload: bytes) -> bool:
    """Whether one of the decoder's learnt layouts accepts ``payload`` by itself."""
    return any(match_layout(layout, payload) is not None
               for layout in decoder._layouts.get((None, len(payload)), ()))


def stream(n: int = 4, obs_dim: int = 3, act_dim: int = 2, actor_id: int = 2,
           seqs=range(3), **changes):
    """Valid payloads of one actor, in sequence (random values, the same shapes)."""
    rng = np.random.default_rng(actor_id)
    for seq in seqs:
        fields = {"actor_id": actor_id, "seq": seq, "first_step": seq * n % 2**63,
                  "policy_version": rng.integers(NO_POLICY, 10, n),
                  "obs": rng.standard_normal((n, obs_dim)),
                  "action": rng.uniform(-1, 1, (n, act_dim)),
                  "reward": rng.standard_normal(n), "next_obs": rng.standard_normal((n, obs_dim)),
                  "terminated": rng.random(n) < 0.5, "truncated": rng.random(n) < 0.5,
                  **changes}
        yield TransitionBatch(**fields).encode()


def test_decoder_learns_each_actors_layout_and_decodes_like_decode_transitions():
    decoder = TransitionsDecoder()
    seqs = [0, 1, 126, 127, 128, 129, 255, 256, 300, 65535, 65536, 2**32 - 1, 2**32,
            2**63 - 1]
    payloads = [*stream(seqs=seqs), *stream(actor_id=5, seqs=seqs),
                *stream(seqs=range(10, 14), pose=np.zeros((4, 3))),
                *stream(seqs=range(20, 24), pose=np.zeros((4, 3)), ranges_m=np.ones((4, 2))),
                *stream(64, 14, 2, actor_id=9, seqs=range(5))]
    for p in payloads:
        assert same_verdict(decoder, p)
    assert decoder.hits > len(payloads) // 3 and decoder.misses < len(payloads)
    for p in payloads:  # every layout is known now: each valid batch takes it
        assert layout_accepts(decoder, p)
        assert same_verdict(decoder, p)


@pytest.mark.parametrize("seqs", [[200, 201, 202], [5, 6, 7]])  # uint8 / fixint ints
def test_decoder_layouts_accept_no_byte_the_full_path_rejects(seqs):
    """Every byte of a learnt payload replaced by several values: the learnt layout
    accepts only what decode_transitions accepts, and decodes it the same."""
    decoder = TransitionsDecoder()
    learn, *others = stream(3, 2, 2, seqs=seqs, pose=np.zeros((3, 3)))
    assert same_verdict(decoder, learn) and decoder._count == 1
    accepted = 0
    for base in (learn, *others):
        for i in range(len(base)):
            for value in {0x00, 0x01, 0x7F, 0x80, 0xC0, 0xCC, 0xFF, base[i] ^ 0x01,
                          base[i] ^ 0x80}:
                q = base[:i] + bytes([value]) + base[i + 1:]
                if layout_accepts(decoder, q):
                    accepted += 1
                    assert decode_transitions(q, omit=RECORDER_COLUMNS) is not None
                same_verdict(decoder, q)
    assert accepted > 1000  # the data bytes, the varying ints
    for cut in (1, 7, len(learn) // 2):
        assert not layout_accepts(decoder, learn[:-cut])
        assert not layout_accepts(decoder, learn + learn[-cut:])


def test_decoder_checks_the_varying_values():
    decoder = TransitionsDecoder()
    good = TransitionBatch(
        actor_id=1, seq=300, first_step=1200, policy_version=np.array([-1, 0, 5, 2]),
        obs=np.zeros((4, 3)), action=np.zeros((4, 2)), reward=np.zeros(4),
        next_obs=np.zeros((4, 3)), terminated=np.zeros(4, bool), truncated=np.ones(4, bool))
    assert same_verdict(decoder, good.encode())

    def edited(field, index, value, dtype):
        w = msgpack.unpackb(good.encode())
        x = np.frombuffer(w[field]["data"], dtype).copy()
        x[index] = value
        w[field]["data"] = x.tobytes()
        return repack(w)

    cases = [(f, i, bad, np.float32, False) for f in ("obs", "action", "reward", "next_obs")
             for i in (0, -1) for bad in (math.nan, math.inf, -math.inf)]
    cases += [(f, i, b, np.uint8, b <= 1) for f in ("terminated", "truncated")
              for i in (0, -1) for b in (1, 2, 255)]
    cases += [("policy_version", i, v, np.int64, v >= -1) for i in (0, -1)
              for v in (-1, -2, -(2**63), 2**63 - 1)]
    for field, index, value, dtype, ok in cases:
        q = edited(field, index, value, dtype)
        assert len(q) == len(good.encode())
        assert layout_accepts(decoder, q) == ok, (field, index, value)
        assert same_verdict(decoder, q) == ok
    w = msgpack.unpackb(good.encode())
    raw = good.encode()
    at = raw.index(b"\xa3seq\xcd") + 5  # seq = 300 is a uint16: over int64 as a uint64
    too_big = raw[:at - 1] + b"\xcf" + (2**63).to_bytes(8, "big") + raw[at + 2:]
    with pytest.raises(ProtocolError, match=r"transitions\.seq: 9223372036854775808 is"):
        decoder.decode(too_big)
    w["seq"] = 2**63 - 1
    assert same_verdict(decoder, repack(w))  # learns the uint64 layout
    assert not layout_accepts(decoder, too_big) and not same_verdict(decoder, too_big)


def test_decoder_learns_nothing_from_another_encoder_or_kept_columns():
    good = next(stream(seqs=[5]))
    raw = bytearray(good)
    at = raw.index(b"\xa3seq\x05") + 4  # seq = 5 as a (valid, non-canonical) uint8
    odd = bytes(raw[:at] + b"\xcc\x05" + raw[at + 1:])
    decoder = TransitionsDecoder()
    assert decode_transitions(odd).seq == 5 and same_verdict(decoder, odd)
    assert decoder._count == 0
    raw = bytearray(next(stream(seqs=[300])))
    at = raw.index(b"\xa3seq\xcd") + 4  # seq = 300 as an int16: the same length
    assert same_verdict(decoder, bytes(raw[:at] + b"\xd1" + raw[at + 1:]))
    assert decoder._count == 0
    assert same_verdict(decoder, bytearray(good)) and decoder._count == 0  # not bytes
    keep = TransitionsDecoder(omit=("ranges_m",))  # the pose is read: full path only
    for p in stream(seqs=range(3), pose=np.zeros((4, 3))):
        assert same_verdict(keep, p, omit=("ranges_m",))
    assert keep._count == 0 and keep.hits == 0
    nan_pose = TransitionBatch(**{**vars(decode_transitions(good)),
                                  "pose": np.zeros((4, 3))}).to_wire()
    nan_pose["pose"]["data"] = np.full((4, 3), np.nan, np.float32).tobytes()
    with pytest.raises(ProtocolError, match=r"transitions\.pose: contains NaN"):
        keep.decode(repack(nan_pose))
    assert decoder.decode(repack(nan_pose)).pose is None  # omitted: dropped unread
    with pytest.raises(ValueError, match="not optional columns"):
        TransitionsDecoder(omit=("obs",))


def test_decoder_keeps_a_bounded_number_of_layouts_per_stream():
    decoder = TransitionsDecoder(max_layouts=3)
    for actor in range(10):
        for p in stream(actor_id=actor, seqs=range(2)):
            assert same_verdict(decoder, p)
        assert decoder._count <= 3
        assert sum(map(len, decoder._layouts.values())) == decoder._count
    keyed = TransitionsDecoder()
    a, b = next(stream(actor_id=1, seqs=[9])), next(stream(actor_id=2, seqs=[9]))
    assert keyed.decode(a, "k1").seq == keyed.decode(b, "k2").seq == 9
    assert (keyed.decode(a, "k1"), keyed.hits) and keyed.hits == 1
    keyed.decode(b, "k1")  # another stream's layout is not tried: the full path
    assert (keyed.hits, keyed.misses) == (1, 3)


@given(transition_batches(), st.data())
@FUZZ
def test_decoder_agrees_with_decode_transitions_on_mutated_streams(msg, data):
    """Learn from a valid batch, then decode another batch of the same shapes with NaN /
    Inf, bad bools or versions, flipped or cut bytes: the same verdicts."""
    decoder = TransitionsDecoder()
    first = msg.encode()
    assert same_verdict(decoder, first)
    w = wire(msg)
    w["seq"], w["sent_time_ns"] = w["seq"] + 1, data.draw(st.integers(0, 2**64 - 1))
    for _ in range(data.draw(st.integers(0, 2))):
        field = data.draw(st.sampled_from(sorted(k for k, v in w.items()
                                                 if isinstance(v, dict))))
        b = bytearray(w[field]["data"])
        if b:
            i = data.draw(st.integers(0, len(b) - 1))
            b[i] = data.draw(st.sampled_from([0x00, 0x01, 0x02, 0x7F, 0x80, 0xC0, 0xFF]))
            w[field]["data"] = bytes(b)
    second = bytearray(repack(w))
    for _ in range(data.draw(st.integers(0, 2))):
        i = data.draw(st.integers(0, len(second) - 1))
        second[i] ^= data.draw(st.integers(1, 255))
    same_verdict(decoder, bytes(second))
    same_verdict(decoder, bytes(second[:data.draw(st.integers(0, len(second)))]))


# -- the spec and the hot path ------------------------------------------------------------

def test_messages_md_hex_example_decodes_as_described():
    text = (ROOT / "protocol" / "MESSAGES.md").read_text()
    block = re.search(r"```hex\n(.*?)```", text, re.DOTALL).group(1)
    msg = decode(bytes.fromhex("".join(block.split())))
    assert isinstance(msg, Metrics)
    assert (msg.component, msg.values, msg.time_ns) == ("actor-3", {"episodes": 2},
                                                         1_700_000_000_000_000_000)
    for typ in MESSAGE_TYPES:
        assert f"`{typ}`" in text, f"MESSAGES.md does not describe {typ}"


def test_decoding_a_batch_of_64_is_cheap():
    """The learner must ingest >= 100,000 transitions/s; decode + validate alone runs at
    about 2 M/s here, so this guard (200,000/s) has a 10x margin for a loaded CI."""
    payload = batch(64, 14, 2).encode()
    decode_transitions(payload)
    n, t0 = 500, time.process_time()
    for _ in range(n):
        decode_transitions(payload)
    rate = n * 64 / max(time.process_time() - t0, 1e-9)
    assert rate > 200_000, f"decode+validate only {rate:,.0f} transitions/s"
