"""Command modules of the roles' own ``zenav`` sub-commands (router, learner, actors,
up): each has ``add_arguments(parser)`` and ``run(args) -> int``."""
