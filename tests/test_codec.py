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
    NO_LIMIT,
    NO_POLICY,
    OBS_LIMIT,
    POSE_LIMIT,
    REWARD_LIMIT,
    BoundsError,
    DepthReply,
    DepthRequest,
    EpisodeStats,
    Message,
    Metrics,
    PolicyWeights,
    ProtocolError,
    Receipts,
    TransitionBatch,
    decode,
    decode_depth_reply,
    decode_depth_request,
    decode_episode,
    decode_metrics,
    decode_receipts,
    decode_transitions,
    decode_weights,
)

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
        obs=draw(f32((n, obs_dim), -OBS_LIMIT, OBS_LIMIT)),
        action=draw(f32((n, act_dim), -1, 1)),
        reward=draw(f32(n, -REWARD_LIMIT, REWARD_LIMIT)),
        next_obs=draw(f32((n, obs_dim), -OBS_LIMIT, OBS_LIMIT)),
        terminated=draw(hnp.arrays(bool, n)), truncated=draw(hnp.arrays(bool, n)),
        sent_time_ns=draw(st.integers(0, 2**63 - 1)),
        pose=draw(st.none() | f32((n, 3), -POSE_LIMIT, POSE_LIMIT)),
        ranges_m=draw(st.none() | f32((n, draw(st.integers(1, 16))), 0, 100)),
        stream=draw(st.integers(0, 2**62)))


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

@st.composite
def receipts(draw) -> Receipts:
    ids = sorted(draw(st.sets(st.integers(0, 2**40), max_size=6)))
    limited = draw(st.booleans())
    credit = [draw(st.integers(0, 10**6)) if limited else 0 for _ in ids]
    next_step = [draw(st.integers(0, 2**62)) for _ in ids]
    return Receipts(
        incarnation=draw(st.integers(0, 2**62)), updates=draw(st.integers(0, 10**9)),
        owed_updates=draw(st.integers(0, 10**6)),
        headroom=draw(st.integers(0, 10**6)) if limited else NO_LIMIT,
        credit_cap=draw(st.integers(1, 10**6)) if limited else 0,
        actors_alive=draw(st.integers(0, 100)), actor_id=np.array(ids, np.int64),
        next_step=np.array(next_step, np.int64), credit=np.array(credit, np.int64),
        durable_step=np.array([draw(st.integers(0, s)) for s in next_step], np.int64),
        stream=np.array([draw(st.integers(0, 2**62)) for _ in ids], np.int64))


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


any_message = st.one_of(transition_batches(), policy_weights(), episode_stats, receipts(),
                        metrics, depth_requests, depth_replies())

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
             (Receipts(7, 100, 3, 250, 125, 2, np.array([0, 4]), np.array([64, 0]),
                       np.array([125, 125]), np.array([64, 0]), np.array([5, 0])),
              decode_receipts),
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
    rejected(repack({**w, "v": 1}), r"transitions\.v: protocol version 1, this decoder "
                                     r"speaks 3")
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


def test_receipts_rows_and_their_rules():
    r = Receipts(7, 100, 3, 250, 50, 2, np.array([4, 9]), np.array([100, 0]),
                 np.array([7, 50]), np.array([64, 0]), np.array([12, 0]))
    assert r.of(4) == (100, 7) and r.of(9) == (0, 50) and r.of(5) == (0, 0)
    assert r.row(4) == (100, 7, 64, 12) and r.row(5) is None
    assert decode_receipts(r.encode()).row(4) == (100, 7, 64, 12)
    w = wire(r)
    for field, value, match in [
            ("durable_step", np.array([101, 0]), r"receipts\.durable_step: must be <= next"),
            ("stream", np.array([-1, 0]), r"receipts\.stream: must be >= 0"),
            ("actor_id", np.array([9, 4]), r"receipts\.actor_id: must be strictly increasing"),
            ("actor_id", np.array([4, 4]), r"receipts\.actor_id: must be strictly increasing"),
            ("credit", np.array([1, -1]), r"receipts\.credit: must be >= 0"),
            ("next_step", np.array([1, 2, 3]), r"receipts\.next_step: expected shape \(n=2\)"),
            ("headroom", -2, r"receipts\.headroom: -2 is outside"),
            ("credit_cap", 0, r"receipts\.credit_cap: must be >= 1 under a limit"),
            ("headroom", NO_LIMIT, r"receipts\.credit_cap: credit without a limit")]:
        bad = codec.encode_array(value.astype(np.int64)) if isinstance(value, np.ndarray) \
            else value
        rejected(repack({**w, field: bad}), match)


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


# -- transitions: mutated batches are rejected, or valid by the rules of MESSAGES.md ------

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


def assert_valid_batch(b: TransitionBatch) -> None:
    """The rules of MESSAGES.md for an accepted batch, checked without the codec."""
    n = b.reward.shape[0] if b.reward.ndim == 1 else -1
    assert 1 <= n <= MAX_ROWS
    for name in ("actor_id", "seq", "first_step", "sent_time_ns"):
        assert type(getattr(b, name)) is int and 0 <= getattr(b, name) < 2**63, name
    obs_dim, act_dim = b.obs.shape[1], b.action.shape[1]
    assert 1 <= obs_dim <= MAX_DIM and 1 <= act_dim <= MAX_DIM
    shapes = {"obs": (n, obs_dim), "next_obs": (n, obs_dim), "action": (n, act_dim),
              "reward": (n,), "terminated": (n,), "truncated": (n,),
              "policy_version": (n,), "pose": (n, 3)}
    for name, (dtype, _) in TransitionBatch.ARRAYS.items():
        a = getattr(b, name)
        if a is None:
            assert name in TransitionBatch.OPTIONAL
            continue
        assert a.dtype.str == dtype and a.shape == shapes.get(name, a.shape), name
        if a.dtype.kind == "f":
            assert np.isfinite(a).all(), name
        if a.dtype.kind == "b":
            assert set(a.view(np.uint8).tolist()) <= {0, 1}, name
    assert b.policy_version.min() >= NO_POLICY
    for name, (lo, hi) in TransitionBatch.BOUNDS.items():
        a = getattr(b, name)
        assert a is None or (lo <= a).all() and (a <= hi).all(), name
    if b.ranges_m is not None:
        assert b.ranges_m.shape[0] == n and 1 <= b.ranges_m.shape[1] <= MAX_DIM
        assert (b.ranges_m >= 0).all()


@given(transitions_wire_mutations())
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_mutated_transitions_are_rejected_or_valid(w):
    """NaN / Inf / negative ranges, bad bools, versions < -1, odd shapes, dtypes, keys
    and values: rejected with ProtocolError, or accepted as a batch that keeps every rule."""
    msg = decode_or_reject(repack(w))
    if msg is not None:
        assert isinstance(msg, TransitionBatch)
        assert_valid_batch(msg)


def test_every_bad_column_is_rejected_naming_the_field():
    good = batch(4, 3, 2, pose=np.zeros((4, 3)), ranges_m=np.ones((4, 5)))
    assert_valid_batch(decode_transitions(good.encode()))
    for field in FLOAT_COLUMNS:
        for bad in (math.nan, math.inf, -math.inf):
            w = wire(good)
            x = np.frombuffer(w[field]["data"], np.float32).copy()
            x[len(x) // 2] = bad
            w[field]["data"] = x.tobytes()
            rejected(repack(w), rf"transitions\.{field}: contains NaN")
    for field in ("terminated", "truncated"):
        w = wire(good)
        w[field]["data"] = b"\x00\x01\x02\x00"
        rejected(repack(w), rf"transitions\.{field}: bool bytes")
    for field, value in [("ranges_m", -1.0), ("ranges_m", 1001.0), ("obs", 3e38),
                         ("next_obs", -101.0), ("reward", 3e38), ("reward", -1.5e4),
                         ("pose", 1e5)]:
        w = wire(good)
        x = np.frombuffer(w[field]["data"], np.float32).copy()
        x[len(x) // 2] = value
        w[field]["data"] = x.tobytes()
        err = rejected(repack(w), rf"transitions\.{field}: values must lie in \[")
        assert isinstance(err, BoundsError), field
    for shape, match in [([True, 3], "non-negative ints"), ([4.0, 3], "non-negative ints"),
                         ([4, 3, 1], "expected 2 dimension"),
                         ([0, 3], "data bytes do not match"), ([2, 6], r"\(N=4, obs_dim=3\)")]:
        w = wire(good)
        w["next_obs"]["shape"] = shape
        rejected(repack(w), match)


def test_size_limits_of_transitions():
    """The largest batch decodes; one row or one column past a limit is rejected."""
    big = batch(MAX_ROWS, 14, 2)
    assert_same(decode_transitions(big.encode()), big)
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
        if match:
            rejected(repack(w), match)
        else:
            assert_valid_batch(decode_transitions(repack(w)))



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
    """The learner must ingest >= 200,000 transitions/s (``bench/transport.py``); decode +
    validate alone runs at about 1 M/s here, so this guard has a 5x margin for a loaded
    CI."""
    payload = batch(64, 14, 2).encode()
    decode_transitions(payload)
    n, t0 = 500, time.process_time()
    for _ in range(n):
        decode_transitions(payload)
    rate = n * 64 / max(time.process_time() - t0, 1e-9)
    assert rate > 200_000, f"decode+validate only {rate:,.0f} transitions/s"
