"""ExportedPolicy: numpy acting equals the torch actor, files and wire arrays round-trip
with the spec, zenav-policy/1 files load without one, malformed policies, specs and
observations are rejected, batch-1 acting is fast."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from learner.ddpg import DDPG
from learner.sac import SAC
from deploy.runtime.config import DDPGSection, RunConfig, SACSection
from deploy.runtime.policy_spec import spec_from_config
from protocol.policy import (FORMAT_V1, ActionSpec, CameraSpec, ExportedPolicy, LaserSpec,
                             ObservationSpec, PolicyError, weight_shapes)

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


def camera_run() -> RunConfig:
    cfg = RunConfig()
    cfg.env.obs, cfg.camera.memory_s, cfg.laser.rays_per_beam = "camera", 8.0, 5
    cfg.robot.v_max = 0.3
    return cfg


def test_save_load_and_wire_arrays_round_trip(sac, tmp_path):
    policy = sac.export_for(camera_run(), config_hash="0123456789abcdef")
    assert policy.lineage == "SAC on env2, camera observations"
    path = tmp_path / "policy.npz"
    policy.save(path)
    loaded = ExportedPolicy.load(path)
    assert loaded.meta() == policy.meta()
    assert loaded.observation.camera.memory_s == 8.0
    assert loaded.observation.laser.rays_per_beam == 5
    assert loaded.action == ActionSpec(v_min=0.0, v_max=0.3, w_max=2.0, control_dt_s=0.1)
    assert json.loads(json.dumps(policy.meta())) == policy.meta()  # JSON as it is stored
    obs = np.random.default_rng(4).normal(size=(5, OBS)).astype(np.float32)
    assert np.array_equal(loaded.act(obs), policy.act(obs))
    arrays, meta = policy.to_arrays()
    assert all(a.dtype == np.float32 for a in arrays.values())
    assert set(arrays) == set(weight_shapes("sac", OBS, ACT, [32, 24]))
    again = ExportedPolicy.from_arrays(arrays, meta)
    assert np.array_equal(again.act(obs), policy.act(obs))


def test_a_policy_without_a_spec_acts_but_is_neither_saved_nor_sent(sac, tmp_path):
    bare = sac.export_policy()
    assert bare.observation is None and bare.act(np.zeros(OBS, np.float32)).shape == (ACT,)
    for write in (bare.meta, bare.to_arrays, lambda: bare.save(tmp_path / "p.npz")):
        with pytest.raises(PolicyError, match="with_spec"):
            write()


def test_a_zenav_policy_1_file_loads_without_its_spec(sac, tmp_path):
    """The first format (weights and network only) still loads; the driver supplies
    the spec (zenav eval: the run's config.toml, or zenav upgrade-policy)."""
    policy = sac.export_for(RunConfig())
    arrays, meta = policy.to_arrays()
    old = {k: v for k, v in meta.items() if k not in ("observation", "action", "lineage")}
    path = tmp_path / "old.npz"
    with open(path, "wb") as f:
        np.savez(f, **arrays, __meta__=np.frombuffer(
            json.dumps({**old, "format": FORMAT_V1}).encode(), np.uint8))
    loaded = ExportedPolicy.load(path)
    assert loaded.observation is None and loaded.action is None and loaded.lineage == ""
    obs = np.random.default_rng(5).normal(size=(3, OBS)).astype(np.float32)
    assert np.array_equal(loaded.act(obs), policy.act(obs))
    again = loaded.with_spec(*spec_from_config(RunConfig()), lineage="SAC, upgraded")
    assert again.meta() == {**meta, "lineage": "SAC, upgraded"}


def test_malformed_specs_are_rejected(sac):
    arrays, meta = sac.export_for(camera_run()).to_arrays()
    observation, action = meta["observation"], meta["action"]

    def load(**changes):
        return ExportedPolicy.from_arrays(arrays, {**meta, **changes})

    laser = observation["laser"]
    for bad, message in [
        ({**observation, "source": "sonar"}, "observation.source 'sonar' is not one of"),
        ({**observation, "n_beams": 12}, "12 beams make 16 observations"),
        ({**observation, "n_beams": 10.0}, "observation.n_beams: expected int, got float"),
        ({**observation, "camera": None}, "a camera policy needs one"),
        ({**observation, "laser": {**laser, "rays_per_beam": True}},
         "laser.rays_per_beam: expected int, got bool"),
        ({**observation, "laser": {**laser, "range_min_m": 4.0}}, "range_min_m < range_max_m"),
        ({**observation, "laser": {**laser, "fov_deg": float("nan")}}, "must be finite"),
        ({**observation, "laser": {k: v for k, v in laser.items() if k != "fov_deg"}},
         "expected the fields"),
        ({**observation, "camera": {**observation["camera"], "hfov_deg": 190.0}},
         "hfov_deg 190.0 is not in"),
        ({k: v for k, v in observation.items() if k != "camera"}, "observation: expected"),
    ]:
        with pytest.raises(PolicyError, match=message):
            load(observation=bad)
    with pytest.raises(PolicyError, match="v_min 0.5 exceeds v_max 0.3"):
        load(action={**action, "v_min": 0.5})
    with pytest.raises(PolicyError, match="action: expected the fields"):
        load(action={**action, "top_speed": 1.0})
    with pytest.raises(PolicyError, match="lineage"):
        load(lineage=" ")
    with pytest.raises(PolicyError, match="missing or has a bad field: KeyError\\('action'"):
        ExportedPolicy.from_arrays(arrays, {k: v for k, v in meta.items() if k != "action"})
    laser_spec = LaserSpec(fov_deg=180, rays_per_beam=1, range_min_m=0, range_max_m=3.5)
    assert laser_spec.fov_deg == 180.0 and type(laser_spec.fov_deg) is float  # ints read as floats
    with pytest.raises(PolicyError, match="a laser policy has none"):
        ObservationSpec("laser", 10, laser_spec, CameraSpec(128, 96, 80.0, 1, 0.0))


def test_malformed_policies_are_rejected(sac, tmp_path):
    arrays, meta = sac.export_for(RunConfig()).to_arrays()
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
    with pytest.raises(PolicyError, match="format 'other/1', expected 'zenav-policy/2'"):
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


def test_a_spec_is_the_configuration_keys_of_the_same_names():
    from deploy.runtime.policy_spec import (SPEC_KEYS, apply_policy_spec, spec_mismatch,
                                            spec_settings)

    trained = camera_run()
    trained.env.n_beams, trained.camera.width, trained.robot.control_dt_s = 12, 160, 0.2
    observation, action = spec_from_config(trained)
    settings = spec_settings(observation, action)
    assert set(settings) == SPEC_KEYS  # a camera policy sets every spec key
    for key, value in settings.items():
        section, name = key.split(".")
        assert getattr(getattr(trained, section), name) == value
    policy = SAC(16, ACT, SACSection(hidden=[8])).export_for(trained)
    cfg = RunConfig()
    assert spec_mismatch(policy, cfg) == [
        "env.obs: policy 'camera', config 'laser'", "env.n_beams: policy 12, config 10",
        "laser.rays_per_beam: policy 5, config 1", "camera.width: policy 160, config 128",
        "camera.memory_s: policy 8.0, config 0.0", "robot.v_max: policy 0.3, config 0.22",
        "robot.control_dt_s: policy 0.2, config 0.1"]
    changed = apply_policy_spec(cfg, policy)
    assert spec_from_config(cfg) == (observation, action) and spec_mismatch(policy, cfg) == []
    assert len(changed) == 7
    laser = SAC(OBS, ACT, SACSection(hidden=[8])).export_for(RunConfig())
    assert "camera.width" not in spec_settings(laser.observation, laser.action)


def test_an_actor_takes_only_weights_of_its_own_spec(router):
    """Weights of another sensor that happen to have the same sizes (5 rays per beam
    against the actor's 1) are rejected, not silently acted on."""
    from actors.process import Actor
    from deploy.runtime.session import open_session
    from protocol.messages import PolicyWeights

    cfg = RunConfig()
    cfg.zenoh.mode, cfg.zenoh.connect = "client", [router]
    session = open_session(cfg, "actor")
    actor = Actor(cfg, 0, session)
    try:
        agent = SAC(OBS, ACT, SACSection(hidden=[8]))
        other = RunConfig()
        other.laser.rays_per_beam = 5
        actor._accept(PolicyWeights.from_exported(agent.export_for(other, version=1), 1).encode())
        assert actor.stats.weights_rejected == 1 and actor._incoming is None
        actor._accept(PolicyWeights.from_exported(agent.export_for(cfg, version=2), 2).encode())
        assert actor.stats.weights_received == 1 and actor._incoming.version == 2
        assert actor._incoming.observation == spec_from_config(cfg)[0]  # it travelled
    finally:
        actor.close()
        session.close()
