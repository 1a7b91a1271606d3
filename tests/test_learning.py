"""SAC learns to reach goals in env1 with laser observations (single process, no Zenoh).

8,000 env steps (1,000 random, then ~7,000 updates) with a 64x64 network and learning
rates 3e-4 (the paper's 1e-4 and 256x256 learn too, just slower than CI allows). Then
the deterministic policy and a uniform random policy each drive 2,000 steps (200 s of
simulated time) from the same seed. Measured on seeds 0, 1, 2: the trained policy
reaches 11 / 9 / 11 goals with no collision (success rate 0.82-0.85; each of its
attempts that failed was a time-out at the 1,000-step episode limit); the random policy
reaches 0 goals and collides 2-3 times. About 30-40 s on a shared 2-core machine.
"""

from deploy.train_local import train_local
from deploy.runtime.config import load_config


def test_sac_reaches_goals_in_env1():
    cfg = load_config(None, ["run.seed=0", "sac.hidden=[64, 64]", "sac.lr_actor=3e-4",
                             "sac.lr_critic=3e-4", "sac.lr_alpha=3e-4",
                             "actors.random_steps=1000", "learner.warmup_steps=1000"])
    result = train_local(cfg, steps=8000, world="env1", obs="laser", curve_every=2000,
                         eval_steps=2000)
    trained, random = result["eval"]["trained"], result["eval"]["random"]
    print("trained", trained, "random", random)
    assert random["goals_reached"] <= 1
    assert trained["goals_reached"] >= max(5, random["goals_reached"] + 5)
    assert trained["success_rate"] >= 0.5
    # the curve shows it: the last window reaches more goals than the random first one
    curve = result["curve"]
    assert curve[-1]["goals_reached"] > curve[0]["goals_reached"]
    assert result["updates"] == 8000 - 1000 + 1
