"""Plain-tensor reference MLPs for checking the learner's networks and updates
(shared by test_sac.py and test_ddpg.py)."""

import torch
import torch.nn.functional as F

from learner.networks import linears

ACT_FN = {"relu": F.relu, "elu": F.elu, "tanh": torch.tanh}


def ref_mlp(layers, x, activation, final_activation):
    """``layers``: [(W (out, in), b (out,)), ...]; activation after every layer but the
    last unless ``final_activation``."""
    for i, (w, b) in enumerate(layers):
        x = x @ w.t() + b
        if i < len(layers) - 1 or final_activation:
            x = ACT_FN[activation](x)
    return x


def mlp_leaves(net, requires_grad=True):
    """The ``nn.Linear`` layers of an ``nn.Sequential`` as fresh leaf tensors."""
    return [(m.weight.detach().clone().requires_grad_(requires_grad),
             m.bias.detach().clone().requires_grad_(requires_grad)) for m in linears(net)]


def make_critic_constant(agent, values):
    """Zero the critic's weights and set member k's output bias to values[k], so
    Q_k(s, a) = values[k] everywhere (targets too): losses become hand-computable."""
    with torch.no_grad():
        for q, value in zip(agent.critic.qs, values):
            for p in q.parameters():
                p.zero_()
            linears(q)[-1].bias.fill_(value)
        agent.critic_target.load_state_dict(agent.critic.state_dict())


def hand_batch(obs_dim, act_dim):
    """Two transitions: rewards 1 and 2, the second terminal."""
    return {"obs": torch.randn(2, obs_dim), "action": torch.zeros(2, act_dim),
            "reward": torch.tensor([1.0, 2.0]), "next_obs": torch.randn(2, obs_dim),
            "terminated": torch.tensor([False, True])}
