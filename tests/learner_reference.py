"""Plain-autograd reference MLPs for checking learner's hand-written networks
(shared by test_sac.py and test_ddpg.py)."""

import torch
import torch.nn.functional as F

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
    """Member ``member`` of a learner.networks.StackedMLP as fresh leaf tensors."""
    return [(w[member].detach().clone().requires_grad_(requires_grad),
             b[member, 0].detach().clone().requires_grad_(requires_grad))
            for w, b in zip(net.weights, net.biases)]


def make_critic_constant(agent, values):
    """Zero the critic's weights and set member k's output bias to values[k], so
    Q_k(s, a) = values[k] everywhere (targets too): losses become hand-computable."""
    agent.critic.flat.zero_()
    agent.critic.biases[-1][:, 0, 0] = torch.tensor(values)
    agent.critic_target.copy_from(agent.critic)


def hand_batch(obs_dim, act_dim):
    """Two transitions: rewards 1 and 2, the second terminal."""
    return {"obs": torch.randn(2, obs_dim), "action": torch.zeros(2, act_dim),
            "reward": torch.tensor([1.0, 2.0]), "next_obs": torch.randn(2, obs_dim),
            "terminated": torch.tensor([False, True])}
