"""The update guard (learner.agent): an update with a non-finite loss changes nothing,
is counted and reaches no metric; the next update proceeds and the backends still agree."""

import copy

import numpy as np
import pytest
import torch

from learner.compiled import CompiledDDPG, CompiledSAC
from learner.ddpg import DDPG
from learner.sac import SAC
from deploy.runtime.config import DDPGSection, SACSection

OBS, ACT, B = 5, 2, 8
PAIRS = {"sac": (SAC, CompiledSAC, SACSection(hidden=[16, 16], lr_actor=3e-3, tau=0.1)),
         "ddpg": (DDPG, CompiledDDPG, DDPGSection(hidden=[16, 16], lr_actor=3e-3, tau=0.1))}


def make_batch(seed: int, poison: float | None = None) -> dict[str, torch.Tensor]:
    """A random minibatch; ``poison`` (inf / nan) replaces one reward, bypassing ingest."""
    g = torch.Generator().manual_seed(seed)
    batch = {"obs": torch.randn(B, OBS, generator=g),
             "action": torch.rand(B, ACT, generator=g) * 2 - 1,
             "reward": torch.randn(B, generator=g),
             "next_obs": torch.randn(B, OBS, generator=g),
             "terminated": torch.tensor([True, False] * (B // 2))}
    if poison is not None:
        batch["reward"][3] = poison
    return batch


def tensors(state: object) -> list[torch.Tensor]:
    """Every tensor of a state dict (networks, targets, Adam moments and steps, log alpha)."""
    if isinstance(state, dict):
        return [t for v in state.values() for t in tensors(v)]
    if isinstance(state, (list, tuple)):
        return [t for v in state for t in tensors(v)]
    return [state] if isinstance(state, torch.Tensor) else []


@pytest.mark.parametrize("algo", PAIRS)
@pytest.mark.parametrize("poison", [float("inf"), float("nan")])
def test_a_non_finite_update_changes_nothing_and_the_backends_still_agree(algo, poison):
    eager_cls, compiled_cls, cfg = PAIRS[algo]
    torch.manual_seed(0)
    eager = eager_cls(OBS, ACT, cfg)
    compiled = compiled_cls(OBS, ACT, cfg)
    compiled.load_state_dict(eager.state_dict())
    for agent in (eager, compiled):
        torch.manual_seed(1)
        agent.update(make_batch(1))
        before = copy.deepcopy(tensors(agent.state_dict()))
        out = agent.update(make_batch(2, poison))
        after = tensors(agent.state_dict())
        assert len(before) == len(after) > 8
        assert all(torch.equal(b, a) for b, a in zip(before, after)), type(agent).__name__
        assert all(torch.isfinite(v) for v in out.values())  # zeros, not inf / nan
        assert agent.skipped_updates == 1 and agent.updates == 2
        m = agent.metrics()
        assert m["updates_skipped"] == 1 and all(np.isfinite(v) for v in m.values())
        # every update since the last metrics() skipped: only the count, no losses
        agent.update(make_batch(3, poison))
        assert agent.metrics() == {"updates_skipped": 2}
        torch.manual_seed(4)
        agent.update(make_batch(4))
        assert agent.metrics()["updates_skipped"] == 2
        policy = agent.export_policy()
        assert all(np.isfinite(w).all() for w in policy.weights.values())
    for (name, e), c in zip(eager.state_dict()["nets"].items(),
                            compiled.state_dict()["nets"].values()):
        for k in e:
            assert torch.allclose(e[k], c[k], atol=1e-5), (name, k)
    for o in ("critic", "actor"):  # two applied steps each, in both backends
        steps = {float(s["step"]) for a in (eager, compiled)
                 for s in a.state_dict()["optims"][o]["state"].values()}
        assert steps == {2.0}, o


def test_the_skip_count_survives_a_checkpoint_round_trip():
    eager_cls, _, cfg = PAIRS["sac"]
    agent = eager_cls(OBS, ACT, cfg)
    agent.update(make_batch(0, float("inf")))
    fresh = eager_cls(OBS, ACT, cfg)
    fresh.load_state_dict(agent.state_dict())
    assert fresh.skipped_updates == 1 and fresh.metrics() == {}
