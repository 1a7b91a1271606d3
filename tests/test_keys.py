"""Key expressions: built from the run name in one place, validated, parsed back, and
consistent with Zenoh's own key-expression rules."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from protocol.codec import NAME_PATTERN
from protocol.keys import KINDS, Keys, check_name
from protocol.messages import ProtocolError

names = st.from_regex(NAME_PATTERN, fullmatch=True)


def test_every_key_of_a_run():
    k = Keys("exp1")
    assert k.prefix == "zenav/exp1"
    assert k.transitions(3) == "zenav/exp1/transitions/3"
    assert k.transitions_all == "zenav/exp1/transitions/*"
    assert k.weights == "zenav/exp1/weights"
    assert k.weights_latest == "zenav/exp1/weights/latest"
    assert k.depth_infer == "zenav/exp1/depth/infer"
    assert k.episodes(0) == "zenav/exp1/episodes/0"
    assert k.episodes_all == "zenav/exp1/episodes/*"
    assert k.receipts == "zenav/exp1/receipts"
    assert k.metrics("learner") == "zenav/exp1/metrics/learner"
    assert k.metrics_all == "zenav/exp1/metrics/*"
    assert k.alive("actor", 7) == "zenav/exp1/alive/actor/7"
    assert k.alive("learner", "main") == "zenav/exp1/alive/learner/main"
    assert k.alive_all() == "zenav/exp1/alive/**"
    assert k.alive_all("actor") == "zenav/exp1/alive/actor/*"
    assert k.root_all == "zenav/exp1/**"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a?b", "a#b", "with space",
                                 ".hidden", "-x", "x" * 129, "é"])
def test_bad_run_names_are_refused_clearly(bad):
    with pytest.raises(ValueError, match="run name .* is not a valid name"):
        Keys(bad)


def test_bad_ids_and_components_are_refused():
    k = Keys("r")
    for bad in (-1, True, 1.5, "3", 2**63):
        with pytest.raises(ValueError, match="actor id must be a non-negative int"):
            k.transitions(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="metrics component 'a/b'"):
        k.metrics("a/b")
    with pytest.raises(ValueError, match="role '\\*'"):
        k.alive("*", 1)
    with pytest.raises(ValueError, match="liveliness id"):
        k.alive("actor", "x y")
    assert check_name("role", "depth") == "depth"


def test_parse_inverts_every_builder():
    k = Keys("run-2.b")
    cases = {k.transitions(12): ("transitions", 12), k.weights: ("weights", None),
             k.transitions(2**63 - 1): ("transitions", 2**63 - 1),
             k.weights_latest: ("weights_latest", None),
             k.depth_infer: ("depth_infer", None), k.episodes(0): ("episodes", 0),
             k.receipts: ("receipts", None), k.camera(3): ("camera", 3),
             k.metrics("depth"): ("metrics", "depth"),
             k.alive("actor", 4): ("alive", ("actor", 4)),
             k.alive("learner", "main"): ("alive", ("learner", "main"))}
    for key, expected in cases.items():
        assert k.parse(key) == expected
        assert k.parse(zenoh.KeyExpr(key)) == expected  # Zenoh's KeyExpr works as well
    assert {kind for kind, _ in cases.values()} == set(KINDS)


@pytest.mark.parametrize("key", [
    "zenav/other/weights", "zenav/run-2.b", "zenav/run-2.b/", "zenav/run-2.b/nothing",
    "zenav/run-2.b/transitions/x", "zenav/run-2.b/transitions/007",
    "zenav/run-2.b/transitions/-1", "zenav/run-2.b/transitions/1/2",
    "zenav/run-2.b/alive/actor", "zenav/run-2.b/metrics/*", "zenav/run-2.b/weights/old",
    "zenav/run-2.b/receipts/0",
    "zenav/run-2.b/transitions/" + "9" * 30, f"zenav/run-2.b/transitions/{2**63}"])
def test_parse_refuses_foreign_keys(key):
    with pytest.raises(ProtocolError, match="key "):
        Keys("run-2.b").parse(key)


@given(names, st.integers(0, 2**63 - 1), names, names)
def test_built_keys_are_canonical_zenoh_keys_and_round_trip(run, actor_id, role, component):
    k = Keys(run)
    for key in (k.transitions(actor_id), k.episodes(actor_id), k.metrics(component),
                k.alive(role, component), k.weights, k.weights_latest, k.depth_infer,
                k.receipts):
        assert str(zenoh.KeyExpr(key)) == key  # valid and already canonical
        assert zenoh.KeyExpr(k.root_all).includes(key)
        k.parse(key)
    assert zenoh.KeyExpr(k.transitions_all).includes(k.transitions(actor_id))
    assert zenoh.KeyExpr(k.alive_all(role)).includes(k.alive(role, actor_id))
    assert zenoh.KeyExpr(k.alive_all()).includes(k.alive(role, component))
    assert not zenoh.KeyExpr(k.transitions_all).includes(k.episodes(actor_id))
    assert k.parse(k.transitions(actor_id)) == ("transitions", actor_id)
