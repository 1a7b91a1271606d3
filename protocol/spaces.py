"""Sizes of the MDP's observation and action vectors.

The state ``s_t = [o_t, p_t, a_{t-1}]``: ``n_beams`` ranges, the goal in polar
coordinates (distance, angle) and the previous action (v, w). The env (actors)
produces it and the learner sizes its networks from it; both read the numbers here so
they agree without importing each other.
"""

from __future__ import annotations

ACT_DIM = 2
"""Actions: normalised linear and angular velocity in [-1, 1]."""

GOAL_DIM = 2
"""Goal in polar coordinates: distance (m) and angle (rad, counter-clockwise)."""


def obs_dim(n_beams: int) -> int:
    """Observation length: ``n_beams`` ranges ``+ GOAL_DIM + ACT_DIM``."""
    return n_beams + GOAL_DIM + ACT_DIM


def obs_bounds(n_beams: int) -> tuple[list[float], list[float]]:
    """``(low, high)`` of each observation entry as the env normalises them: ranges /
    ``range_max_m`` and goal distance / 10 m in [0, 1], goal angle / pi and the previous
    action in [-1, 1]."""
    return [0.0] * (n_beams + 1) + [-1.0] * 3, [1.0] * obs_dim(n_beams)
