"""Replay buffer: wrap-around, validation that leaves the buffer unchanged, sampling,
state round trip."""

import numpy as np
import pytest
import torch

from learner.replay import ReplayBuffer, ReplayError

OBS, ACT = 4, 2


def batch(n: int, start: int = 0) -> dict[str, np.ndarray]:
    """Transition i carries the value start + i everywhere, so contents are traceable."""
    v = np.arange(start, start + n, dtype=np.float32)
    return {"obs": np.repeat(v[:, None], OBS, 1), "action": np.tanh(np.repeat(v[:, None], ACT, 1)),
            "reward": v.copy(), "next_obs": np.repeat(v[:, None] + 0.5, OBS, 1),
            "terminated": (np.arange(start, start + n) % 3 == 0)}


def stored_rewards(buf: ReplayBuffer) -> np.ndarray:
    return buf.state_dict()["rows"][:, buf._cols["reward"]][:, 0]


def test_add_and_wrap_around():
    buf = ReplayBuffer(5, OBS, ACT)
    assert buf.add_batch(**batch(3), actor_id=7, policy_version=1) == 3
    assert (buf.size, buf.total_added) == (3, 3)
    buf.add_batch(**batch(4, start=3), actor_id=np.array([1, 2, 3, 4]), policy_version=2)
    assert (buf.size, buf.total_added, buf._pos) == (5, 7, 2)
    # slots 0, 1 were overwritten by transitions 5, 6; slots 2..4 still hold 2, 3, 4
    assert stored_rewards(buf).tolist() == [5, 6, 2, 3, 4]
    st = buf.state_dict()
    assert st["actor_id"].tolist() == [3, 4, 7, 1, 2]
    assert st["policy_version"].tolist() == [2, 2, 1, 2, 2]
    term = st["rows"][:, buf._cols["terminated"]][:, 0]
    assert term.tolist() == [0, 1, 0, 1, 0]  # transitions 6 and 3 are multiples of 3


def test_a_batch_larger_than_capacity_keeps_the_newest():
    buf = ReplayBuffer(4, OBS, ACT)
    buf.add_batch(**batch(2), actor_id=0, policy_version=0)
    buf.add_batch(**batch(10, start=100), actor_id=0, policy_version=0)
    assert sorted(stored_rewards(buf).tolist()) == [106, 107, 108, 109]
    assert (buf.size, buf.total_added) == (4, 12)


@pytest.mark.parametrize("field,value,fragment", [
    ("obs", np.zeros((3, OBS), np.float64), "obs: expected float32"),
    ("obs", np.zeros((3, OBS + 1), np.float32), "obs: expected float32 shape (3, 4)"),
    ("action", np.full((3, ACT), 1.5, np.float32), "action: values must lie in [-1, 1]"),
    ("reward", np.array([0, np.nan, 0], np.float32), "reward: non-finite value in transition 1"),
    ("next_obs", np.array([[0, 0, np.inf, 0]] * 3, np.float32), "next_obs: non-finite"),
    ("terminated", np.zeros(3, np.float32), "terminated: expected bool"),
    ("terminated", [False] * 3, "terminated: expected a numpy array"),
    ("reward", np.zeros((3, 1), np.float32), "reward: expected float32 shape (N,)"),
])
def test_bad_batches_are_rejected_and_leave_the_buffer_unchanged(field, value, fragment):
    buf = ReplayBuffer(5, OBS, ACT)
    buf.add_batch(**batch(4), actor_id=0, policy_version=0)
    before = buf.state_dict()
    bad = {**batch(3, start=50), field: value}
    with pytest.raises(ReplayError) as exc:
        buf.add_batch(**bad, actor_id=0, policy_version=0)
    assert fragment in str(exc.value)
    after = buf.state_dict()
    assert all(np.array_equal(before[k], after[k]) for k in ("rows", "actor_id", "policy_version"))
    assert (after["size"], after["pos"], after["total_added"]) == (4, 4, 4)


@pytest.mark.parametrize("ids,fragment", [(np.zeros(2, np.int64), "shape (3,)"),
                                           (np.zeros(3, np.float32), "integer array"),
                                           (True, "got bool")])
def test_bad_ids_are_rejected(ids, fragment):
    buf = ReplayBuffer(5, OBS, ACT)
    with pytest.raises(ReplayError, match="actor_id") as exc:
        buf.add_batch(**batch(3), actor_id=ids, policy_version=0)
    assert fragment in str(exc.value) and buf.size == 0


def test_sample_is_uniform_and_consistent_with_sample_torch():
    buf = ReplayBuffer(100, OBS, ACT)
    buf.add_batch(**batch(10), actor_id=3, policy_version=9)
    s = buf.sample(4000, np.random.default_rng(0))
    assert s["obs"].shape == (4000, OBS) and s["action"].shape == (4000, ACT)
    assert s["terminated"].dtype == np.bool_ and s["actor_id"].dtype == np.int64
    assert np.array_equal(s["terminated"], s["reward"].astype(int) % 3 == 0)
    assert np.array_equal(s["next_obs"][:, 0], s["reward"] + 0.5)  # rows stay intact
    counts = np.bincount(s["reward"].astype(int), minlength=10)
    assert counts.min() > 300 and counts.max() < 500  # 400 expected each
    t = buf.sample_torch(64, "cpu", rng=np.random.default_rng(1))
    n = buf.sample(64, np.random.default_rng(1))
    for key in ("obs", "action", "reward", "next_obs"):
        assert t[key].dtype == torch.float32 and np.array_equal(t[key].numpy(), n[key])
    assert np.array_equal(t["terminated"].numpy(), n["terminated"].astype(np.float32))


def test_empty_buffer_cannot_be_sampled():
    with pytest.raises(ReplayError, match="empty"):
        ReplayBuffer(3, OBS, ACT).sample(2)


def test_state_round_trip_same_capacity_gives_identical_samples():
    a = ReplayBuffer(6, OBS, ACT, seed=5)
    a.add_batch(**batch(9), actor_id=1, policy_version=2)
    a.sample_torch(3)  # advance the generator: its state must travel too
    b = ReplayBuffer(6, OBS, ACT, seed=99)
    b.load_state_dict(a.state_dict())
    assert (b.size, b.total_added, b._pos) == (a.size, a.total_added, a._pos)
    for _ in range(3):
        assert torch.equal(a.sample_torch(5)["obs"], b.sample_torch(5)["obs"])


def test_state_into_a_smaller_buffer_keeps_the_newest():
    a = ReplayBuffer(6, OBS, ACT)
    a.add_batch(**batch(8), actor_id=1, policy_version=2)  # holds 2..7, oldest at pos 2
    b = ReplayBuffer(4, OBS, ACT)
    b.load_state_dict(a.state_dict())
    assert stored_rewards(b).tolist() == [4, 5, 6, 7]
    b.add_batch(**batch(1, start=8), actor_id=1, policy_version=2)
    assert stored_rewards(b).tolist() == [8, 5, 6, 7]  # the oldest (4) went first
    with pytest.raises(ReplayError, match="obs_dim"):
        ReplayBuffer(4, OBS + 1, ACT).load_state_dict(a.state_dict())


def test_checked_batches_are_still_sized_and_range_checked():
    """checked=True (decoded batches) skips the dtype / finiteness checks the codec made,
    not the checks against this buffer: a bad batch leaves it unchanged."""
    buf = ReplayBuffer(5, OBS, ACT)
    assert buf.add_batch(**batch(4), actor_id=2, policy_version=np.arange(4),
                         checked=True) == 4
    before = buf.state_dict()
    for bad, ids, fragment in [({"action": np.full((3, ACT), 1.5, np.float32)}, 2,
                                "action: values must lie in [-1, 1]"),
                               ({"action": np.zeros((3, ACT + 1), np.float32)}, 2,
                                "expected 4 / 2 columns"),
                               ({}, 2**63, "actor_id: 9223372036854775808 does not fit"),
                               ({}, True, "actor_id: expected an int")]:
        with pytest.raises(ReplayError) as exc:
            buf.add_batch(**{**batch(3, start=50), **bad}, actor_id=ids, policy_version=0,
                          checked=True)
        assert fragment in str(exc.value)
        after = buf.state_dict()
        assert all(np.array_equal(before[k], after[k])
                   for k in ("rows", "actor_id", "policy_version"))
    buf.add_batch(**batch(3, start=4), actor_id=9, policy_version=np.arange(3) + 10,
                  checked=True)  # wraps: slots 4, 0, 1
    st = buf.state_dict()
    assert stored_rewards(buf).tolist() == [5, 6, 2, 3, 4]
    assert st["actor_id"].tolist() == [9, 9, 2, 2, 9]
    assert st["policy_version"].tolist() == [11, 12, 2, 3, 10]


def test_ingest_policy_lag_is_exact_over_many_batches():
    """Policy lag = mean of (updates at ingest - version) over rows that acted with
    weights (version >= 0), whichever way the per-batch figures are folded."""
    from learner.ingest import LAG_FOLD_BATCHES, Ingest
    from protocol.keys import Keys
    from protocol.messages import NO_POLICY, TransitionBatch

    keys, rng, n = Keys("lagtest"), np.random.default_rng(3), 8
    ingest = Ingest(keys, ReplayBuffer(1000, 14, 2))
    assert ingest.take_policy_lag() == 0.0
    lag_sum, lag_rows = 0, 0
    for seq in range(2 * LAG_FOLD_BATCHES + 7):
        versions = rng.integers(NO_POLICY, 40, n) if seq % 5 else np.full(n, NO_POLICY)
        updates = 40 + 3 * seq
        msg = TransitionBatch(
            actor_id=0, seq=seq, first_step=seq * n, policy_version=versions,
            obs=np.zeros((n, 14), np.float32), action=np.zeros((n, 2), np.float32),
            reward=np.zeros(n, np.float32), next_obs=np.zeros((n, 14), np.float32),
            terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))
        assert ingest.ingest(keys.transitions(0), msg.encode(), updates) == n
        acted = versions[versions != NO_POLICY]
        lag_sum, lag_rows = lag_sum + int((updates - acted).sum()), lag_rows + acted.size
        if seq in (3, LAG_FOLD_BATCHES + 1):  # a metrics period ends mid-way
            assert ingest.take_policy_lag() == pytest.approx(lag_sum / lag_rows)
            lag_sum, lag_rows = 0, 0
    assert ingest.take_policy_lag() == pytest.approx(lag_sum / lag_rows)
    assert ingest.take_policy_lag() == 0.0
