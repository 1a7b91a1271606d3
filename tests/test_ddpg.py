"""DDPG, both backends: losses and updates against an independent autograd reference,
the compiled update against the autograd one, targets, noise."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from learner_reference import hand_batch, make_critic_constant, mlp_leaves, ref_mlp

from learner.compiled import CompiledDDPG
from learner.ddpg import DDPG
from deploy.runtime.config import DDPGSection
from protocol.policy import ActionNoise

OBS, ACT, B = 5, 2, 8
BACKENDS = {"autograd": DDPG, "compiled": CompiledDDPG}


@pytest.fixture(params=list(BACKENDS))
def backend(request) -> type[DDPG]:
    return BACKENDS[request.param]


def make_batch(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(B, OBS, generator=g),
            "action": torch.rand(B, ACT, generator=g) * 2 - 1,
            "reward": torch.randn(B, generator=g),
            "next_obs": torch.randn(B, OBS, generator=g),
            "terminated": torch.tensor([False, True] * (B // 2))}


class RefDDPG:
    """DDPG the textbook way: MSE critic, -Q actor, autograd + torch.optim.Adam."""

    def __init__(self, agent: DDPG, cfg: DDPGSection):
        self.cfg, self.act = cfg, cfg.activation
        self.trunk = mlp_leaves(agent.actor.trunk)
        self.head = [agent.actor.head.weight.detach().clone().requires_grad_(),
                     agent.actor.head.bias.detach().clone().requires_grad_()]
        self.trunk_t = mlp_leaves(agent.actor_target.trunk, requires_grad=False)
        self.head_t = [t.detach().clone() for t in self.head]
        self.q = mlp_leaves(agent.critic.qs[0])
        self.q_t = mlp_leaves(agent.critic_target.qs[0], requires_grad=False)
        self.opt_a = torch.optim.Adam([t for wb in self.trunk for t in wb] + self.head,
                                      lr=cfg.lr_actor)
        self.opt_q = torch.optim.Adam([t for wb in self.q for t in wb], lr=cfg.lr_critic)

    def mu(self, trunk, head, obs):
        return torch.tanh(ref_mlp(trunk, obs, self.act, True) @ head[0].t() + head[1])

    def Q(self, layers, obs, a):
        return ref_mlp(layers, torch.cat([obs, a], -1), self.act, False)[:, 0]

    def update(self, b):
        with torch.no_grad():
            y = b["reward"] + self.cfg.gamma * (1 - b["terminated"].float()) * self.Q(
                self.q_t, b["next_obs"], self.mu(self.trunk_t, self.head_t, b["next_obs"]))
        q = self.Q(self.q, b["obs"], b["action"])
        loss_q = F.mse_loss(q, y)
        self.opt_q.zero_grad()
        loss_q.backward()
        self.opt_q.step()
        loss_mu = -self.Q(self.q, b["obs"], self.mu(self.trunk, self.head, b["obs"])).mean()
        self.opt_a.zero_grad()
        loss_mu.backward()
        self.opt_a.step()
        tau = self.cfg.tau
        with torch.no_grad():
            pairs = [(t, s) for tl, sl in ((self.q_t, self.q), (self.trunk_t, self.trunk))
                     for twb, swb in zip(tl, sl) for t, s in zip(twb, swb)]
            for t, s in pairs + list(zip(self.head_t, self.head)):
                t.mul_(1 - tau).add_(tau * s)
        return {"critic_loss": loss_q.item(), "actor_loss": loss_mu.item(),
                "q_mean": q.mean().item()}


def cfg(**kw) -> DDPGSection:
    return DDPGSection(**{**dict(hidden=[12, 12], lr_actor=3e-3, lr_critic=3e-3, tau=0.1), **kw})


def test_critic_loss_by_hand(backend):
    """Zero critic weights and output bias 1 make Q = 1 everywhere; gamma 0.5,
    r = (1, 2), terminated = (no, yes): y = (1.5, 2),
    L_Q = ((1 - 1.5)^2 + (1 - 2)^2) / 2 = 0.625 and L_mu = -mean Q = -1."""
    agent = backend(OBS, ACT, cfg(gamma=0.5, lr_actor=0.0, lr_critic=0.0))
    make_critic_constant(agent, [1.0])
    agent.update(hand_batch(OBS, ACT))
    m = agent.metrics()
    assert m["critic_loss"] == pytest.approx(0.625)
    assert (m["actor_loss"], m["q_mean"]) == (pytest.approx(-1.0), pytest.approx(1.0))


def test_losses_on_a_tiny_batch_match_the_reference(backend):
    c = cfg(lr_actor=0.0, lr_critic=0.0)
    torch.manual_seed(0)
    agent = backend(OBS, ACT, c)
    ref = RefDDPG(agent, c)
    batch = make_batch(1)
    agent.update(batch)
    got, want = agent.metrics(), ref.update(batch)
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-6), key


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_updates_match_the_reference_step_for_step(backend, activation):
    c = cfg(activation=activation)
    torch.manual_seed(1)
    agent = backend(OBS, ACT, c)
    ref = RefDDPG(agent, c)
    for step in range(4):
        batch = make_batch(10 + step)
        agent.update(batch)
        ref.update(batch)
    pairs = list(zip(mlp_leaves(agent.critic.qs[0]), ref.q))
    pairs += list(zip(mlp_leaves(agent.critic_target.qs[0]), ref.q_t))
    pairs += list(zip(mlp_leaves(agent.actor.trunk), ref.trunk))
    pairs += list(zip(mlp_leaves(agent.actor_target.trunk), ref.trunk_t))
    for (w, b), (rw, rb) in pairs:
        assert torch.allclose(w, rw, atol=2e-5) and torch.allclose(b, rb, atol=2e-5)
    assert torch.allclose(agent.actor_target.head.weight, ref.head_t[0], atol=2e-5)


def test_both_targets_are_polyak_averaged(backend):
    agent = backend(OBS, ACT, cfg(tau=0.5))
    pairs = [(agent.critic_target, agent.critic), (agent.actor_target, agent.actor)]
    before = [[p.clone() for p in target.parameters()] for target, _ in pairs]
    agent.update(make_batch(2))
    for (target, online), old in zip(pairs, before):
        for t, o, p in zip(target.parameters(), old, online.parameters()):
            assert not torch.equal(p, o)
            assert torch.allclose(t, 0.5 * o + 0.5 * p, atol=1e-7)


def test_compiled_and_autograd_agree_step_for_step():
    runs = []
    for cls in (DDPG, CompiledDDPG):
        torch.manual_seed(4)
        agent = cls(OBS, ACT, cfg())
        metrics = [(agent.update(make_batch(30 + i)), agent.metrics())[1] for i in range(5)]
        runs.append((agent, metrics))
    (eager, m_eager), (comp, m_comp) = runs
    for a, b in zip(m_eager, m_comp):
        for key in a:
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), key
    for name in ("actor", "actor_target", "critic", "critic_target"):
        for p_e, p_c in zip(getattr(eager, name).parameters(), getattr(comp, name).parameters()):
            assert torch.allclose(p_c, p_e, atol=1e-5), name
    for name, opt in eager._optims.items():
        for p_e, p_c in zip(opt.param_groups[0]["params"],
                            comp._optims[name].param_groups[0]["params"]):
            for key in ("step", "exp_avg", "exp_avg_sq"):
                assert torch.allclose(comp._optims[name].state[p_c][key],
                                      opt.state[p_e][key], rtol=1e-4, atol=1e-8), (name, key)


def test_act_noise_and_export():
    torch.manual_seed(3)
    agent = DDPG(OBS, ACT, cfg(noise="ou", noise_std=0.3, ou_theta=0.2))
    obs = np.zeros(OBS, np.float32)
    clean = agent.act(obs, deterministic=True)
    noisy = np.stack([agent.act(obs, deterministic=False) for _ in range(50)])
    assert np.abs(noisy).max() <= 1.0 and not np.allclose(noisy, clean)
    policy = agent.export_policy(config_hash="abc")
    assert policy.noise == {"kind": "ou", "std": 0.3, "theta": 0.2}
    assert np.allclose(policy.act(obs, deterministic=True), clean, atol=1e-6)


def test_ou_noise_is_autocorrelated_and_gaussian_noise_is_not():
    rng = np.random.default_rng(0)
    zero = np.zeros((1, 1), np.float32)
    ou = ActionNoise({"kind": "ou", "std": 0.05, "theta": 0.15})
    gauss = ActionNoise({"kind": "gaussian", "std": 0.05})
    x_ou = np.array([ou(zero, rng)[0, 0] for _ in range(4000)])
    x_g = np.array([gauss(zero, rng)[0, 0] for _ in range(4000)])

    def lag1(x):
        return np.corrcoef(x[:-1], x[1:])[0, 1]
    assert lag1(x_ou) > 0.8  # theoretical 1 - theta = 0.85
    assert abs(lag1(x_g)) < 0.1
    assert np.std(x_g) == pytest.approx(0.05, rel=0.1)
    ou.reset()
    assert ou.state is None
