"""ExportedPolicy: numpy acting equals the torch actor, files and wire arrays round-trip,
malformed policies and observations are rejected, batch-1 acting is fast."""

import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from learner.ddpg import DDPG
from learner.sac import SAC
from protocol.config import DDPGSection, SACSection
from protocol.policy import ExportedPolicy, PolicyError, weight_shapes

OBS, ACT = 14, 2


@pytest.fixture(params=["relu", "elu", "tanh"])
def sac(request):
    torch.manual_seed(0)
    agent = SAC(OBS, ACT, SACSection(hidden=[32, 24], activation=request.param))
    batch = {"obs": torch.randn(16, OBS), "action": torch.rand(16, ACT) * 2 - 1,
             "reward": torch.randn(16), "next_obs": torch.randn(16, OBS),
             "terminated": torch.zeros(16)}
    for _ in range(3):  # move the weights off their initialisation
        agent.update(batch)
    return agent


def test_sac_numpy_policy_matches_the_torch_actor(sac):
    policy = sac.export_policy(config_hash="cafe", version=None)
    assert policy.version == sac.updates == 3 and policy.config_hash == "cafe"
    obs = np.random.default_rng(1).normal(size=(32, OBS)).astype(np.float32)
    want = sac.act(obs, deterministic=True)
    assert np.allclose(policy.act(obs), want, atol=1e-5)
    assert np.allclose(policy.act(obs[0]), want[0], atol=1e-5)
    # stochastic: tanh(mean + std * eps) with the policy's own noise draws
    eps = np.random.default_rng(7).standard_normal((32, ACT), dtype=np.float32)
    with torch.no_grad():
        mean, log_std = sac.actor.gaussian(torch.from_numpy(obs))
    expected = np.tanh(mean.numpy() + np.exp(log_std.numpy()) * eps)
    got = policy.act(obs, deterministic=False, rng=np.random.default_rng(7))
    assert np.allclose(got, expected, atol=1e-5)


def test_ddpg_numpy_policy_matches_and_carries_noise():
    torch.manual_seed(1)
    agent = DDPG(OBS, ACT, DDPGSection(hidden=[16, 16, 16], noise="gaussian", noise_std=0.3))
    policy = agent.export_policy()
    obs = np.random.default_rng(2).normal(size=(8, OBS)).astype(np.float32)
    assert np.allclose(policy.act(obs), agent.act(obs, deterministic=True), atol=1e-5)
    noisy = policy.act(np.repeat(obs[:1], 2000, 0), deterministic=False,
                       rng=np.random.default_rng(3))
    assert np.abs(noisy).max() <= 1.0
    clean = policy.act(obs[0])
    inside = np.abs(clean) < 0.5  # far from the clip, the noise std is visible
    assert np.allclose(noisy.std(0)[inside], 0.3, rtol=0.1)


def test_save_load_and_wire_arrays_round_trip(sac, tmp_path):
    policy = sac.export_policy(config_hash="0123456789abcdef")
    path = tmp_path / "policy.npz"
    policy.save(path)
    loaded = ExportedPolicy.load(path)
    assert loaded.meta() == policy.meta()
    obs = np.random.default_rng(4).normal(size=(5, OBS)).astype(np.float32)
    assert np.array_equal(loaded.act(obs), policy.act(obs))
    arrays, meta = policy.to_arrays()
    assert all(a.dtype == np.float32 for a in arrays.values())
    assert set(arrays) == set(weight_shapes("sac", OBS, ACT, [32, 24]))
    again = ExportedPolicy.from_arrays(arrays, meta)
    assert np.array_equal(again.act(obs), policy.act(obs))


def test_malformed_policies_are_rejected(sac, tmp_path):
    arrays, meta = sac.export_policy().to_arrays()
    with pytest.raises(PolicyError, match=r"mu.weight: expected float32 \(2, 24\)"):
        ExportedPolicy.from_arrays({**arrays, "mu.weight": np.zeros((3, 24), np.float32)}, meta)
    with pytest.raises(PolicyError, match="hidden.0.bias: expected float32"):
        ExportedPolicy.from_arrays({**arrays, "hidden.0.bias": arrays["hidden.0.bias"]
                                    .astype(np.float64)}, meta)
    nan = arrays["hidden.1.weight"].copy()
    nan[0, 0] = np.nan
    with pytest.raises(PolicyError, match="hidden.1.weight has non-finite"):
        ExportedPolicy.from_arrays({**arrays, "hidden.1.weight": nan}, meta)
    missing = dict(arrays)
    del missing["log_std.bias"]
    with pytest.raises(PolicyError, match="expected names"):
        ExportedPolicy.from_arrays(missing, meta)
    with pytest.raises(PolicyError, match="format"):
        ExportedPolicy.from_arrays(arrays, {**meta, "format": "other/1"})
    with pytest.raises(PolicyError, match="noise kind"):
        ExportedPolicy.from_arrays(arrays, {**meta, "noise": {"kind": "pink"}})
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(PolicyError, match="not a readable policy"):
        ExportedPolicy.load(junk)


def test_bad_observations_are_rejected(sac):
    policy = sac.export_policy()
    with pytest.raises(PolicyError, match=r"obs: expected shape \(14,\) or \(B, 14\), got \(13,\)"):
        policy.act(np.zeros(13, np.float32))
    with pytest.raises(PolicyError, match="non-finite"):
        policy.act(np.full(OBS, np.nan, np.float32))


def test_batch1_numpy_act_is_well_under_a_millisecond():
    policy = SAC(OBS, ACT, SACSection(hidden=[256, 256])).export_policy()
    obs = np.zeros(OBS, np.float32)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(300):
        t0 = time.perf_counter()
        policy.act(obs, deterministic=False, rng=rng)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 1e-3  # about 20 us measured; 1 ms is the contract


def test_protocol_policy_does_not_import_torch():
    code = "import sys, protocol.policy; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
