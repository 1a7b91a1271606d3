"""The learner: SAC / DDPG, replay buffer, checkpoints (and, later, the Zenoh process).

The core is usable alone: build an agent with :func:`learner.make_agent`, feed it
minibatches from :class:`learner.replay.ReplayBuffer`, export its actor with
``agent.export_policy()``. ``learner.train_local`` runs env + learner in one process.
"""
