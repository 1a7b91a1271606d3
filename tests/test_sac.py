"""SAC, both backends: losses and full updates against an independent autograd +
torch.optim reference, the compiled update against the autograd one step for step,
Polyak, alpha, squashed log-prob, backend selection."""

import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
import torch._dynamo
import torch.nn.functional as F
from learner_reference import hand_batch, make_critic_constant, mlp_leaves, ref_mlp
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from learner import make_agent
from learner.compiled import CompiledSAC
from learner.networks import SquashedGaussianActor
from learner.sac import SAC
from deploy.runtime.config import ConfigError, SACSection, load_config

OBS, ACT, B = 5, 2, 8
BACKENDS = {"autograd": SAC, "compiled": CompiledSAC}


def make_batch(seed: int = 0, n: int = B) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            "reward": torch.randn(n, generator=g) * 3,
            "next_obs": torch.randn(n, OBS, generator=g),
            "terminated": torch.tensor([True, False] * (n // 2))}


@pytest.fixture(params=list(BACKENDS))
def backend(request) -> type[SAC]:
    return BACKENDS[request.param]


# -- an independent reference: plain tensors, autograd, torch.distributions -------------

class RefSAC:
    """SAC written the textbook way (Haarnoja et al.; SB3's loss forms)."""

    def __init__(self, agent: SAC, cfg: SACSection):
        self.cfg, self.act = cfg, cfg.activation
        self.trunk = mlp_leaves(agent.actor.trunk)
        self.head = (agent.actor.head.weight.detach().clone().requires_grad_(),
                     agent.actor.head.bias.detach().clone().requires_grad_())
        self.q = [mlp_leaves(q) for q in agent.critic.qs]
        self.q_target = [mlp_leaves(q, requires_grad=False) for q in agent.critic_target.qs]
        self.log_alpha = torch.tensor(math.log(cfg.alpha), requires_grad=True)
        flat = lambda layers: [t for wb in layers for t in wb]  # noqa: E731
        self.actor_params = flat(self.trunk) + list(self.head)
        self.critic_params = flat(self.q[0]) + flat(self.q[1])
        self.opt_actor = torch.optim.Adam(self.actor_params, lr=cfg.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic_params, lr=cfg.lr_critic)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)

    def policy(self, obs):
        h = ref_mlp(self.trunk, obs, self.act, True)
        out = h @ self.head[0].t() + self.head[1]
        mean, log_std = out[:, :ACT], out[:, ACT:].clamp(-20, 2)
        u = mean + log_std.exp() * torch.randn_like(mean)  # same draws as the agent
        t = TanhTransform(cache_size=1)
        a = t(u)
        dist = TransformedDistribution(Normal(mean, log_std.exp()), [t])
        return a, dist.log_prob(a).sum(-1)

    def qs(self, nets, obs, act):
        x = torch.cat([obs, act], -1)
        return torch.stack([ref_mlp(n, x, self.act, False)[:, 0] for n in nets])

    def critic_loss(self, batch, alpha):
        with torch.no_grad():
            a2, lp2 = self.policy(batch["next_obs"])
            qt = self.qs(self.q_target, batch["next_obs"], a2).min(0).values
            y = batch["reward"] + self.cfg.gamma * (1 - batch["terminated"].float()) * (
                qt - alpha * lp2)
        q = self.qs(self.q, batch["obs"], batch["action"])
        return 0.5 * sum(F.mse_loss(qk, y) for qk in q), q

    def update(self, batch):
        alpha = self.log_alpha.detach().exp()
        loss_q, q = self.critic_loss(batch, alpha)
        self.opt_critic.zero_grad()
        loss_q.backward()
        self.opt_critic.step()
        a, lp = self.policy(batch["obs"])
        loss_pi = (alpha * lp - self.qs(self.q, batch["obs"], a).min(0).values).mean()
        self.opt_actor.zero_grad()
        loss_pi.backward()
        self.opt_actor.step()
        loss_alpha = -(self.log_alpha * (lp.detach() + self.cfg.target_entropy)).mean()
        self.opt_alpha.zero_grad()
        loss_alpha.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            for tgt, src in zip(self.q_target, self.q):
                for (tw, tb), (sw, sb) in zip(tgt, src):
                    tw.mul_(1 - self.cfg.tau).add_(self.cfg.tau * sw)
                    tb.mul_(1 - self.cfg.tau).add_(self.cfg.tau * sb)
        return {"critic_loss": loss_q.item(), "actor_loss": loss_pi.item(),
                "alpha_loss": loss_alpha.item(), "q_mean": q.mean().item(),
                "entropy": -lp.mean().item()}


def small_cfg(**kw) -> SACSection:
    base = dict(hidden=[16, 16], lr_actor=3e-3, lr_critic=3e-3, lr_alpha=3e-3, tau=0.1)
    return SACSection(**{**base, **kw})


def assert_close_params(got, want, atol):
    for (name, g), w in zip(got, want):
        assert torch.allclose(g, w, atol=atol), name


# -- the networks -----------------------------------------------------------------------

def test_squashed_log_prob_matches_torch_distributions():
    torch.manual_seed(3)
    actor = SquashedGaussianActor(OBS, ACT, [8], "relu")
    obs = torch.randn(64, OBS) * 3
    torch.manual_seed(4)
    with torch.no_grad():
        action, logp = actor(obs)
        mean, log_std = actor.gaussian(obs)
    torch.manual_seed(4)
    u = mean + log_std.exp() * torch.randn_like(mean)
    t = TanhTransform(cache_size=1)  # caches u, so saturated actions stay exact
    y = t(u)
    assert torch.allclose(y, action)
    ref = TransformedDistribution(Normal(mean, log_std.exp()), [t]).log_prob(y).sum(-1)
    assert torch.allclose(logp, ref, atol=1e-4)
    assert action.abs().max() <= 1.0  # float32 tanh saturates to exactly 1 for |u| > ~9


# -- losses, updates, targets, alpha (each backend) -------------------------------------

def test_critic_loss_by_hand(backend):
    """Zero critic weights and output biases 1 and 3 make Q_1 = 1, Q_2 = 3 everywhere;
    with alpha ~ 0, gamma 0.5, r = (1, 2), terminated = (no, yes):
    y = r + 0.5 (1 - d) min(1, 3) = (1.5, 2);
    L_Q = 0.5 [((1-1.5)^2 + (1-2)^2) / 2 + ((3-1.5)^2 + (3-2)^2) / 2] = 1.125;
    dQ/da = 0, so L_pi = alpha mean log pi - 1 = -1."""
    agent = backend(OBS, ACT, small_cfg(gamma=0.5, autotune_alpha=False, alpha=1e-12,
                                        lr_critic=0.0, lr_actor=0.0))
    make_critic_constant(agent, [1.0, 3.0])
    agent.update(hand_batch(OBS, ACT))
    m = agent.metrics()
    assert m["critic_loss"] == pytest.approx(1.125, abs=1e-6)
    assert m["q_mean"] == pytest.approx(2.0)
    assert m["actor_loss"] == pytest.approx(-1.0, abs=1e-6)


def test_losses_on_a_tiny_batch_match_the_reference(backend):
    """lr = 0 keeps every network fixed, so each reported loss is the loss of the
    initial networks, computed independently by RefSAC with the same noise draws."""
    cfg = small_cfg(lr_actor=0.0, lr_critic=0.0, lr_alpha=0.0)
    torch.manual_seed(6)
    agent = backend(OBS, ACT, cfg)
    ref = RefSAC(agent, cfg)
    batch = make_batch(1)
    torch.manual_seed(7)
    agent.update(batch)
    got = agent.metrics()
    torch.manual_seed(7)
    want = ref.update(batch)
    for key in ("critic_loss", "actor_loss", "alpha_loss", "q_mean", "entropy"):
        assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-5), key
    assert got["alpha"] == pytest.approx(0.2)
    assert got["alpha_loss"] == pytest.approx(-math.log(0.2) * (-got["entropy"] - 2.0),
                                              rel=1e-5)


def test_updates_match_the_reference_step_for_step(backend):
    cfg = small_cfg()
    torch.manual_seed(8)
    agent = backend(OBS, ACT, cfg)
    ref = RefSAC(agent, cfg)
    for step in range(4):
        batch = make_batch(10 + step)
        torch.manual_seed(100 + step)
        agent.update(batch)
        torch.manual_seed(100 + step)
        ref.update(batch)
    for k in range(2):
        for net, want in ((agent.critic, ref.q[k]), (agent.critic_target, ref.q_target[k])):
            for (w, b), (rw, rb) in zip(mlp_leaves(net.qs[k]), want):
                assert torch.allclose(w, rw, atol=2e-5) and torch.allclose(b, rb, atol=2e-5)
    for (w, b), (rw, rb) in zip(mlp_leaves(agent.actor.trunk), ref.trunk):
        assert torch.allclose(w, rw, atol=2e-5) and torch.allclose(b, rb, atol=2e-5)
    assert torch.allclose(agent.actor.head.weight, ref.head[0], atol=2e-5)
    assert agent.alpha == pytest.approx(ref.log_alpha.exp().item(), rel=1e-5)
    assert agent.updates == 4


@pytest.mark.parametrize("autotune,activation", [(True, "relu"), (False, "elu")])
def test_compiled_and_autograd_agree_step_for_step(autotune, activation):
    """From the same initial networks and random draws, every parameter, target, Adam
    moment and metric of the compiled update matches the autograd one."""
    cfg = small_cfg(autotune_alpha=autotune, activation=activation)
    agents = []
    for cls in (SAC, CompiledSAC):
        torch.manual_seed(11)
        agent = cls(OBS, ACT, cfg)
        metrics = []
        for step in range(5):
            agent.update(make_batch(20 + step))
            metrics.append(agent.metrics())
        agents.append((agent, metrics, torch.get_rng_state()))
    (eager, m_eager, rng_eager), (comp, m_comp, rng_comp) = agents
    assert torch.equal(rng_eager, rng_comp)  # the same draws, in the same number
    for a, b in zip(m_eager, m_comp):
        assert a.keys() == b.keys()
        for key in a:
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-5), key
    for name in ("actor", "critic", "critic_target"):
        assert_close_params(getattr(comp, name).named_parameters(),
                            [p for p in getattr(eager, name).parameters()], atol=1e-5)
    for name, opt in eager._optims.items():
        for p_e, p_c in zip(opt.param_groups[0]["params"],
                            comp._optims[name].param_groups[0]["params"]):
            s_e, s_c = opt.state[p_e], comp._optims[name].state[p_c]
            assert s_c["step"].item() == s_e["step"].item() == 5
            for key in ("exp_avg", "exp_avg_sq"):
                assert torch.allclose(s_c[key], s_e[key], rtol=1e-4, atol=1e-8), (name, key)
    assert comp.alpha == pytest.approx(eager.alpha, rel=1e-6)
    assert comp.updates == eager.updates == 5


def test_target_critic_is_polyak_averaged(backend):
    agent = backend(OBS, ACT, small_cfg(tau=0.25))
    before = [p.clone() for p in agent.critic_target.parameters()]
    assert all(torch.equal(t, p) for t, p in zip(before, agent.critic.parameters()))
    agent.update(make_batch(2))
    for old, new, online in zip(before, agent.critic_target.parameters(),
                                agent.critic.parameters()):
        assert not torch.equal(online, old)
        assert torch.allclose(new, 0.75 * old + 0.25 * online, atol=1e-7)


@pytest.mark.parametrize("target_entropy,direction", [(-50.0, -1), (50.0, +1)])
def test_alpha_moves_toward_the_target_entropy(backend, target_entropy, direction):
    """Entropy above the target lowers alpha; below it raises alpha."""
    torch.manual_seed(9)
    agent = backend(OBS, ACT, small_cfg(target_entropy=target_entropy, lr_alpha=1e-2))
    start = agent.alpha
    for i in range(5):
        agent.update(make_batch(i))
    assert (agent.alpha - start) * direction > 0


def test_fixed_alpha_stays_fixed(backend):
    agent = backend(OBS, ACT, small_cfg(autotune_alpha=False, alpha=0.05))
    for i in range(3):
        agent.update(make_batch(i))
    m = agent.metrics()
    assert agent.alpha == pytest.approx(0.05) and m["alpha"] == pytest.approx(0.05)
    assert m["alpha_loss"] == 0.0


def test_metrics_are_means_since_the_last_call_and_update_does_not_sync(backend):
    agent = backend(OBS, ACT, small_cfg())
    assert agent.metrics() == {}
    steps = [agent.update(make_batch(i)) for i in range(3)]
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for s in steps for v in s.values())
    m = agent.metrics()
    assert set(m) == {*SAC.metric_names, "updates_skipped"} and m["updates_skipped"] == 0
    assert m["critic_loss"] == pytest.approx(np.mean([s["critic_loss"].item() for s in steps]),
                                             rel=1e-5)
    assert agent.metrics() == {}


# -- the compiled backend ---------------------------------------------------------------

def test_the_compiled_update_is_one_graph_and_reused_by_a_new_agent():
    torch._dynamo.reset()
    counters = torch._dynamo.utils.counters
    counters.clear()
    first = CompiledSAC(OBS, ACT, small_cfg())
    first.update(make_batch(0))
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"]
    assert first.compile_s > 0
    # another agent of the same shapes, other hyperparameters: the same graph
    CompiledSAC(OBS, ACT, small_cfg(gamma=0.5, tau=0.3, lr_actor=0.0)).update(make_batch(1))
    assert counters["stats"]["unique_graphs"] == 1


def test_without_a_cxx_compiler_it_warns_and_falls_back_to_autograd(tmp_path):
    """A process whose C++ compiler is missing (and whose inductor cache is empty)."""
    script = (
        "import torch, warnings\n"
        "from learner.compiled import CompiledSAC\n"
        "from deploy.runtime.config import SACSection\n"
        "agent = CompiledSAC(5, 2, SACSection(hidden=[8, 8]))\n"
        "batch = dict(obs=torch.randn(4, 5), action=torch.zeros(4, 2), reward=torch.ones(4),\n"
        "             next_obs=torch.randn(4, 5), terminated=torch.zeros(4, dtype=torch.bool))\n"
        "agent.update(batch)\n"
        "with warnings.catch_warnings():\n"
        "    warnings.simplefilter('error')\n"
        "    agent.update(batch)  # no second attempt, no second warning\n"
        "print('updates', agent.updates, sorted(agent.metrics()))\n"
        "print('adam steps', {int(s['step']) for o in agent._optims.values()\n"
        "                     for s in o.state.values()})\n")
    env = {**os.environ, "CXX": str(tmp_path / "no-such-g++"),
           "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    assert "torch.compile failed (InvalidCxxCompiler" in out.stderr
    assert "using the autograd update" in out.stderr
    assert f"updates 2 {sorted([*SAC.metric_names, 'updates_skipped'])}" in out.stdout
    assert "adam steps {2}" in out.stdout


# -- selection, acting, device ----------------------------------------------------------

@pytest.mark.parametrize("algo,backend,cls", [
    ("sac", "autograd", "SAC"), ("sac", "compiled", "CompiledSAC"),
    ("ddpg", "autograd", "DDPG"), ("ddpg", "compiled", "CompiledDDPG")])
def test_learner_backend_selects_the_update(algo, backend, cls):
    cfg = load_config(None, [f"learner.algo={algo}", f"learner.backend={backend}"])
    agent = make_agent(cfg, OBS, ACT)
    assert type(agent).__name__ == cls and agent.backend == backend and agent.algo == algo
    assert agent.spec()["backend"] == backend


def test_the_default_backend_is_compiled_and_others_are_rejected():
    assert load_config(None, []).learner.backend == "compiled"
    for other in ("jax", "handwritten"):  # the hand-written backward pass is gone
        with pytest.raises(ConfigError, match="learner.backend"):
            load_config(None, [f"learner.backend={other}"])


def test_act_shapes_ranges_and_bad_obs():
    agent = SAC(OBS, ACT, small_cfg())
    one = agent.act(np.zeros(OBS, np.float32), deterministic=True)
    many = agent.act(np.random.default_rng(0).normal(size=(6, OBS)).astype(np.float32), False)
    assert one.shape == (ACT,) and many.shape == (6, ACT)
    assert np.abs(many).max() <= 1.0
    with pytest.raises(ValueError, match=r"obs: expected shape \(5,\)"):
        agent.act(np.zeros(OBS + 1, np.float32), True)


def test_cuda_request_falls_back_to_cpu_with_a_warning():
    if torch.cuda.is_available():
        pytest.skip("CUDA present: the fallback path does not apply")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        agent = SAC(OBS, ACT, small_cfg(), device="cuda")
    assert agent.device.type == "cpu"
    assert any("CUDA is not available" in str(w.message) for w in caught)
