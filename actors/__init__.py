"""zenav actors: the PyBullet navigation world, the Gymnasium environment, the actor
process and evaluation.

Importing this package registers the Gymnasium id ``zenav/Nav-v0`` (entry point
``actors.env:NavEnv``; kwargs ``world``, ``obs`` and ``[env]`` config keys). It stays light:
PyBullet and torch are imported only when an environment is made.
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "zenav/Nav-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="actors.env:NavEnv")
