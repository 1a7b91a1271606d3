"""Checkpoints: bit-identical resumption with each backend, resumption across backends,
weights-only loading, spec and layout mismatch errors, atomic writes, latest / prune."""

import random

import numpy as np
import pytest
import torch

import learner.checkpoint as ck
from learner import make_agent
from learner.checkpoint import (
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)
from learner.replay import ReplayBuffer
from deploy.runtime.config import load_config

OBS, ACT = 6, 2


def setup(algo: str, seed: int = 0, obs_dim: int = OBS, hidden: str = "[16, 16]",
          backend: str = "autograd", more: tuple[str, ...] = ()):
    cfg = load_config(None, [f"learner.algo={algo}", f"sac.hidden={hidden}",
                             f"ddpg.hidden={hidden}", f"learner.backend={backend}", *more])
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


@pytest.mark.parametrize("backend", ["autograd", "compiled"])
@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_round_trip_gives_bit_identical_next_updates(algo, backend, tmp_path):
    cfg, agent, buf = setup(algo, backend=backend)
    train(agent, buf, 3)
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {"env_steps": 123}, cfg)
    random.random(), np.random.random()  # global generators are restored too
    want_metrics = train(agent, buf, 3)
    want_params = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    want_act = agent.act(np.ones(OBS, np.float32), deterministic=False)
    py_after, np_after = random.random(), np.random.random()

    _, fresh, fresh_buf = setup(algo, seed=99, backend=backend)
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


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
@pytest.mark.parametrize("first,second", [("autograd", "compiled"), ("compiled", "autograd")])
def test_a_checkpoint_resumes_in_the_other_backend(algo, first, second, tmp_path):
    """Same modules and Adam state: the run goes on as it would have in the first
    backend (to float tolerance: the two compute the same update in different orders)."""
    cfg, agent, buf = setup(algo, backend=first)
    train(agent, buf, 3)  # the Adam state exists (compiled: created by the graph's first step)
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {}, cfg)
    want = train(agent, buf, 3)
    _, other, other_buf = setup(algo, seed=5, backend=second)
    load_checkpoint(path, other, other_buf)
    assert other.backend == second and other.updates == 3
    got = train(other, other_buf, 3)
    for a, b in zip(want, got):
        for key in a:
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), key
    for p_a, p_b in zip(agent.actor.parameters(), other.actor.parameters()):
        assert torch.allclose(p_a, p_b, atol=1e-5)


def test_a_resumed_run_takes_its_learning_rates_from_its_config(tmp_path):
    cfg, agent, buf = setup("sac")
    train(agent, buf, 2)
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {}, cfg)
    _, slower, _ = setup("sac", backend="compiled", more=("sac.lr_actor=3e-5",))
    load_checkpoint(path, slower)
    assert slower.actor_opt.param_groups[0]["lr"] == 3e-5
    assert slower.critic_opt.param_groups[0]["lr"] == cfg.sac.lr_critic


def test_a_checkpoint_of_the_hand_written_layout_is_a_clear_error(tmp_path):
    """Checkpoints written before learner.backend existed hold flat stacked parameters
    and no layout in their spec."""
    cfg, agent, buf = setup("sac")
    path = save_checkpoint(tmp_path / "c.pt", agent, buf, {}, cfg)
    state = torch.load(path, weights_only=True)
    for key in ("layout", "backend"):
        del state["spec"][key]
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"parameter layout mismatch: the checkpoint "
                       r"holds flat stacked parameters and FusedAdam moments \(learner.backend"
                       r" = handwritten\); this learner \(learner.backend = autograd\) holds "
                       r"nn.Linear parameters"):
        load_checkpoint(path, agent)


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
