"""Checkpoints: bit-identical resumption, weights-only loading, spec mismatch errors,
atomic writes, latest / prune."""

import random

import numpy as np
import pytest
import torch

import learner.checkpoint as ck
from learner import make_agent
from learner.checkpoint import (CheckpointError, checkpoint_path, latest_checkpoint,
                                load_checkpoint, prune_checkpoints, save_checkpoint)
from learner.replay import ReplayBuffer
from deploy.runtime.config import load_config

OBS, ACT = 6, 2


def setup(algo: str, seed: int = 0, obs_dim: int = OBS, hidden: str = "[16, 16]"):
    cfg = load_config(None, [f"learner.algo={algo}", f"sac.hidden={hidden}",
                             f"ddpg.hidden={hidden}"])
    torch.manual_seed(seed)
    agent = make_agent(cfg, obs_dim, ACT)
    buf = ReplayBuffer(64, obs_dim, ACT, seed=seed)
    rng = np.random.default_rng(seed)
    n = 40
    buf.add_batch(obs=rng.normal(size=(n, obs_dim)).astype(np.float32),
                  action=rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                  reward=rng.normal(size=n).astype(np.float32),
                  next_obs=rng.normal(size=(n, obs_dim)).astype(np.float32),
                  terminated=rng.random(n) < 0.2, actor_id=0, policy_version=0)
    return cfg, agent, buf


def train(agent, buf, steps):
    out = []
    for _ in range(steps):
        agent.update(buf.sample_torch(16))
        out.append(agent.metrics())
    return out


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_round_trip_gives_bit_identical_next_updates(algo, tmp_path):
    cfg, agent, buf = setup(algo)
    train(agent, buf, 3)
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {"env_steps": 123}, cfg)
    random.random(), np.random.random()  # global generators are restored too
    want_metrics = train(agent, buf, 3)
    want_params = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    want_act = agent.act(np.ones(OBS, np.float32), deterministic=False)
    py_after, np_after = random.random(), np.random.random()

    _, fresh, fresh_buf = setup(algo, seed=99)
    info = load_checkpoint(path, fresh, fresh_buf)
    assert info["counters"] == {"env_steps": 123} and info["replay_restored"]
    assert info["config_hash"] == cfg.hash() and info["config"]["learner"]["algo"] == algo
    assert fresh.updates == 3
    random.random(), np.random.random()
    assert train(fresh, fresh_buf, 3) == want_metrics
    for k, v in fresh.actor.state_dict().items():
        assert torch.equal(v, want_params[k]), k
    assert np.array_equal(fresh.act(np.ones(OBS, np.float32), deterministic=False), want_act)
    assert (random.random(), np.random.random()) == (py_after, np_after)


def test_file_loads_with_weights_only_and_without_replay(tmp_path):
    cfg, agent, buf = setup("sac")
    path = save_checkpoint(tmp_path / "c.pt", agent, None, {}, cfg)
    raw = torch.load(path, weights_only=True)
    assert raw["replay"] is None and raw["spec"]["obs_dim"] == OBS
    empty = ReplayBuffer(64, OBS, ACT)
    info = load_checkpoint(path, make_agent(cfg, OBS, ACT), empty)
    assert not info["replay_restored"] and empty.size == 0


def test_spec_mismatch_is_a_clear_error(tmp_path):
    cfg, agent, buf = setup("sac")
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {}, cfg)
    _, other, _ = setup("sac", obs_dim=OBS + 4)
    with pytest.raises(CheckpointError, match=r"observation / action spec mismatch: the "
                       r"checkpoint has obs_dim=6, act_dim=2; this learner has obs_dim=10"):
        load_checkpoint(path, other)
    _, wider, _ = setup("sac", hidden="[32, 32]")
    with pytest.raises(CheckpointError,
                       match=r"hidden: checkpoint \[16, 16\] vs learner \[32, 32\]"):
        load_checkpoint(path, wider)
    _, ddpg, _ = setup("ddpg")
    with pytest.raises(CheckpointError, match="algo: checkpoint 'sac' vs learner 'ddpg'"):
        load_checkpoint(path, ddpg)


def test_missing_and_torn_files(tmp_path):
    cfg, agent, buf = setup("sac")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt", agent)
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {}, cfg)
    torn = tmp_path / "torn.pt"
    torn.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(torn, agent)


def test_a_failed_write_leaves_the_old_checkpoint(tmp_path, monkeypatch):
    cfg, agent, buf = setup("sac")
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {"n": 1}, cfg)
    good = path.read_bytes()

    def crash(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")
    monkeypatch.setattr(ck.torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, agent, buf, {"n": 2}, cfg)
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temp file left


def test_latest_and_prune(tmp_path):
    cfg, agent, buf = setup("ddpg")
    assert latest_checkpoint(tmp_path) is None
    for updates in (5, 300, 40):
        save_checkpoint(checkpoint_path(tmp_path, updates), agent, None, {}, cfg)
    (tmp_path / "checkpoints" / ".ckpt-0000009999.pt.tmp-1").write_bytes(b"")  # ignored
    assert latest_checkpoint(tmp_path) == checkpoint_path(tmp_path, 300)
    deleted = prune_checkpoints(tmp_path, keep=2)
    assert deleted == [checkpoint_path(tmp_path, 5)]
    assert latest_checkpoint(tmp_path) == checkpoint_path(tmp_path, 300)


def test_counters_must_be_numbers(tmp_path):
    cfg, agent, buf = setup("sac")
    with pytest.raises(CheckpointError, match="counters"):
        save_checkpoint(tmp_path / "c.pt", agent, buf, {"x": "text"}, cfg)
