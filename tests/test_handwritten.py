"""The hand-written backend (learner.handwritten): its backward passes against autograd,
its losses and full updates against an independent autograd + torch.optim reference."""

import math

import pytest
import torch
import torch.nn.functional as F
from learner_reference import hand_batch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from learner.handwritten import EnsembleCritic, FusedAdam, SquashedGaussianActor
from learner.handwritten import HandwrittenSAC as SAC
from protocol.config import SACSection

OBS, ACT, B = 5, 2, 8

ACT_FN = {"relu": F.relu, "elu": F.elu, "tanh": torch.tanh}


def ref_mlp(layers, x, activation, final_activation):
    """``layers``: [(W (in, out), b (out,)), ...]; activation after every layer but the
    last unless ``final_activation``."""
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1 or final_activation:
            x = ACT_FN[activation](x)
    return x


def mlp_leaves(net, member=0, requires_grad=True):
    """Member ``member`` of a learner.handwritten.StackedMLP as fresh leaf tensors."""
    return [(w[member].detach().clone().requires_grad_(requires_grad),
             b[member, 0].detach().clone().requires_grad_(requires_grad))
            for w, b in zip(net.weights, net.biases)]


def make_critic_constant(agent, values):
    """Zero the critic's weights and set member k's output bias to values[k], so
    Q_k(s, a) = values[k] everywhere (targets too): losses become hand-computable."""
    agent.critic.flat.zero_()
    agent.critic.biases[-1][:, 0, 0] = torch.tensor(values)
    agent.critic_target.copy_from(agent.critic)


def make_batch(seed: int = 0, n: int = B) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            "reward": torch.randn(n, generator=g) * 3,
            "next_obs": torch.randn(n, OBS, generator=g),
            "terminated": torch.tensor([True, False] * (n // 2))}


# -- an independent reference: plain tensors, autograd, torch.distributions -------------

class RefSAC:
    """SAC written the textbook way (Haarnoja et al.; SB3's loss forms)."""

    def __init__(self, agent: SAC, cfg: SACSection):
        self.cfg, self.act = cfg, cfg.activation
        self.trunk = mlp_leaves(agent.actor.trunk, 0)
        self.head = (agent.actor.head.weight.detach().clone().requires_grad_(),
                     agent.actor.head.bias.detach().clone().requires_grad_())
        self.q = [mlp_leaves(agent.critic, k) for k in range(2)]
        self.q_target = [mlp_leaves(agent.critic_target, k, requires_grad=False)
                         for k in range(2)]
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


# -- the hand-written backward passes ---------------------------------------------------

@pytest.mark.parametrize("activation", ["relu", "elu", "tanh"])
def test_critic_backward_matches_autograd(activation):
    torch.manual_seed(0)
    critic = EnsembleCritic(OBS, ACT, [7, 6], activation, n=2)
    x = torch.randn(B, OBS + ACT)
    upstream = torch.randn(2, B)
    q, acts = critic.forward_train(x)
    dx = critic.backward(acts, upstream[..., None], weight_grads=True, input_grad=True)

    xr = x.clone().requires_grad_()
    total = 0.0
    for k in range(2):
        layers = mlp_leaves(critic, k)
        qk = ref_mlp(layers, xr, activation, False)[:, 0]
        assert torch.allclose(qk, q[k, :, 0], atol=1e-6)
        total = total + (qk * upstream[k]).sum()
        grads = torch.autograd.grad((qk * upstream[k]).sum(), [t for wb in layers for t in wb],
                                    retain_graph=True)
        for i, (gw, gb) in enumerate(zip(grads[::2], grads[1::2])):
            assert torch.allclose(critic.weight_grads[i][k], gw, atol=1e-6)
            assert torch.allclose(critic.bias_grads[i][k, 0], gb, atol=1e-6)
    (dx_ref,) = torch.autograd.grad(total, xr)
    assert torch.allclose(dx, dx_ref, atol=1e-6)


def test_min_q_input_gradient_touches_only_the_minimum_member():
    torch.manual_seed(1)
    critic = EnsembleCritic(OBS, ACT, [9, 9], "relu", n=2)
    x = torch.randn(B, OBS + ACT, requires_grad=True)
    q, acts = critic.forward_train(x.detach())
    min_q, argmin = q[..., 0].min(0)
    dx = critic.input_grad_selected(acts, torch.full((B, 1), 1.0), argmin)
    ref = torch.stack([ref_mlp(mlp_leaves(critic, k), x, "relu", False)[:, 0] for k in range(2)])
    (dx_ref,) = torch.autograd.grad(ref.min(0).values.sum(), x)
    assert torch.allclose(dx, dx_ref, atol=1e-6)
    assert torch.equal(critic.flat_grad, torch.zeros_like(critic.flat_grad))  # untouched


def test_actor_trunk_backward_matches_autograd():
    torch.manual_seed(2)
    actor = SquashedGaussianActor(OBS, ACT, [8, 8], "elu")
    obs = torch.randn(B, OBS)
    feats, acts = actor.features(obs)
    mean, log_std = actor.gaussian(feats)
    (mean.sum() + (2 * log_std).sum()).backward()
    actor.trunk_backward(feats, acts)
    layers = mlp_leaves(actor.trunk, 0)
    w, b = actor.head.weight.detach(), actor.head.bias.detach()
    out = ref_mlp(layers, obs, "elu", True) @ w.t() + b
    loss = out[:, :ACT].sum() + (2 * out[:, ACT:].clamp(-20, 2)).sum()
    grads = torch.autograd.grad(loss, [t for wb in layers for t in wb])
    mine = [g for pair in zip(actor.trunk.weight_grads, actor.trunk.bias_grads) for g in pair]
    for g_mine, g_ref in zip(mine, grads):
        assert torch.allclose(g_mine[0].reshape(g_ref.shape), g_ref, atol=1e-5)


def test_fused_adam_is_torch_adam():
    torch.manual_seed(5)
    p1 = [torch.randn(4, 3), torch.randn(3)]
    p2 = [t.clone().requires_grad_() for t in p1]
    mine = FusedAdam(p1, lr=1e-2)
    ref = torch.optim.Adam(p2, lr=1e-2)
    for _ in range(5):
        grads = [torch.randn_like(t) for t in p1]
        for t, g in zip(p1, grads):
            t.grad = g.clone()
        for t, g in zip(p2, grads):
            t.grad = g.clone()
        mine.step()
        ref.step()
    for a, b in zip(p1, p2):
        assert torch.allclose(a, b, atol=1e-7)


# -- losses, updates, targets, alpha ----------------------------------------------------

def test_critic_loss_by_hand():
    """Zero critic weights and output biases 1 and 3 make Q_1 = 1, Q_2 = 3 everywhere;
    with alpha ~ 0, gamma 0.5, r = (1, 2), terminated = (no, yes):
    y = r + 0.5 (1 - d) min(1, 3) = (1.5, 2);
    L_Q = 0.5 [((1-1.5)^2 + (1-2)^2) / 2 + ((3-1.5)^2 + (3-2)^2) / 2] = 1.125;
    dQ/da = 0, so L_pi = alpha mean log pi - 1 = -1."""
    agent = SAC(OBS, ACT, small_cfg(gamma=0.5, autotune_alpha=False, alpha=1e-12,
                                    lr_critic=0.0, lr_actor=0.0))
    make_critic_constant(agent, [1.0, 3.0])
    agent.update(hand_batch(OBS, ACT))
    m = agent.metrics()
    assert m["critic_loss"] == pytest.approx(1.125, abs=1e-6)
    assert m["q_mean"] == pytest.approx(2.0)
    assert m["actor_loss"] == pytest.approx(-1.0, abs=1e-6)


def test_losses_on_a_tiny_batch_match_the_reference():
    """lr = 0 keeps every network fixed, so each reported loss is the loss of the
    initial networks, computed independently by RefSAC with the same noise draws."""
    cfg = small_cfg(lr_actor=0.0, lr_critic=0.0, lr_alpha=0.0)
    torch.manual_seed(6)
    agent = SAC(OBS, ACT, cfg)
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


def test_updates_match_the_reference_step_for_step():
    cfg = small_cfg()
    torch.manual_seed(8)
    agent = SAC(OBS, ACT, cfg)
    ref = RefSAC(agent, cfg)
    for step in range(4):
        batch = make_batch(10 + step)
        torch.manual_seed(100 + step)
        agent.update(batch)
        torch.manual_seed(100 + step)
        ref.update(batch)
    for k in range(2):
        for (w, b), (rw, rb) in zip(zip(agent.critic.weights, agent.critic.biases), ref.q[k]):
            assert torch.allclose(w[k], rw, atol=2e-5) and torch.allclose(b[k, 0], rb, atol=2e-5)
        for (w, b), (rw, rb) in zip(zip(agent.critic_target.weights, agent.critic_target.biases),
                                    ref.q_target[k]):
            assert torch.allclose(w[k], rw, atol=2e-5) and torch.allclose(b[k, 0], rb, atol=2e-5)
    for (w, b), (rw, rb) in zip(zip(agent.actor.trunk.weights, agent.actor.trunk.biases),
                                ref.trunk):
        assert torch.allclose(w[0], rw, atol=2e-5) and torch.allclose(b[0, 0], rb, atol=2e-5)
    assert torch.allclose(agent.actor.head.weight, ref.head[0], atol=2e-5)
    assert agent.alpha == pytest.approx(ref.log_alpha.exp().item(), rel=1e-5)
    assert agent.updates == 4
