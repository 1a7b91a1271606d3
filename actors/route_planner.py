"""Paths through a :class:`~actors.scenario.Scenario` on an occupancy grid.

:func:`free_grid` rasterises the floor into cells that keep a clearance from every obstacle,
:func:`reachable` floods it from one cell, :func:`shortest_path_m` / :func:`path_length_field`
/ :func:`shortest_route_m` run Dijkstra over it (the reference lengths evaluation reads a
policy's distance against), and :func:`leg_blocked` says whether a straight leg needs a
detour. Lengths are metres; grid cells are (row, col) = (y index, x index).
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from actors.scenario import Scenario, clearance

# Resolution of the occupancy grid used for reachability checks.
GRID_RESOLUTION_M = 0.05


def segment_clearance(scn: Scenario, a: tuple[float, float], b: tuple[float, float],
                      step_m: float = 0.02) -> float:
    """Smallest clearance along the straight segment a -> b (m)."""
    n = max(2, int(math.dist(a, b) / step_m) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return float(clearance(scn, (1 - t) * np.array(a) + t * np.array(b)).min())


def leg_blocked(scn: Scenario, a: tuple[float, float], b: tuple[float, float],
                half_width_m: float, side_m: float = 0.25) -> bool:
    """Whether driving straight from a to b bumps into something (clearance below
    ``half_width_m``, the robot's half width), even on the parallel lines up to
    ``side_m`` to either side: the evaluation offices' legs all need a detour."""
    ab = np.subtract(b, a)
    normal = np.array([-ab[1], ab[0]]) / max(float(np.linalg.norm(ab)), 1e-12)
    return all(segment_clearance(scn, tuple(np.add(a, o * normal)), tuple(np.add(b, o * normal)))
               < half_width_m for o in np.linspace(-side_m, side_m, 11))


def free_grid(scn: Scenario, min_clearance: float,
              res: float = GRID_RESOLUTION_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occupancy of the arena: ``free[i, j]`` is True where the cell centre
    (``xs[j]``, ``ys[i]``) has at least ``min_clearance`` to every obstacle."""
    hx, hy = scn.half_extent
    xs = np.arange(-hx + res / 2, hx, res)
    ys = np.arange(-hy + res / 2, hy, res)
    gx, gy = np.meshgrid(xs, ys)
    free = clearance(scn, np.stack([gx.ravel(), gy.ravel()], 1)).reshape(gx.shape)
    return free >= min_clearance, xs, ys


def reachable(free: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """Cells of ``free`` 4-connected to ``seed`` (row, col): a flood fill by repeated
    dilation, vectorised so that it stays fast on large grids."""
    out = np.zeros_like(free)
    if not free[seed]:
        return out
    out[seed] = True
    while True:
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= out[:, :-1]
        grown[:, :-1] |= out[:, 1:]
        grown &= free
        if np.array_equal(grown, out):
            return out
        out = grown


def shortest_path_m(scn: Scenario, a: tuple[float, float], b: tuple[float, float],
                    clearance_m: float = 0.12, res: float = 0.05) -> float:
    """Length (m) of the shortest path from a to b that keeps ``clearance_m`` from every
    obstacle (Dijkstra over the 8-connected :func:`free_grid`); ``inf`` if there is
    none. The reference a policy's distance is read against, not a strict lower bound:
    the 8-connected grid makes paths up to 8 % longer than the free-space shortest
    path, and a policy's leg ends ``env.goal_tolerance_m`` short of b."""
    free, xs, ys = free_grid(scn, clearance_m, res=res)
    goal = cell_of(xs, ys, b)
    return _dijkstra(free, cell_of(xs, ys, a), res, goal).get(goal, math.inf)


def path_length_field(scn: Scenario, a: tuple[float, float], clearance_m: float = 0.12,
                      res: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`shortest_path_m` from a to every grid cell at once: ``(lengths, xs, ys)``,
    ``lengths[i, j]`` the path length (m) to cell (``xs[j]``, ``ys[i]``), inf where
    unreachable."""
    free, xs, ys = free_grid(scn, clearance_m, res=res)
    lengths = np.full(free.shape, math.inf)
    for cell, d in _dijkstra(free, cell_of(xs, ys, a), res).items():
        lengths[cell] = d
    return lengths, xs, ys


def _dijkstra(free: np.ndarray, start: tuple[int, int], res: float,
              goal: tuple[int, int] | None = None) -> dict[tuple[int, int], float]:
    """Path lengths (m) over the 8-connected free cells from ``start``: every reachable
    cell's, or up to ``goal`` (which is then in the result if reachable)."""
    h, w = free.shape
    moves = [(dr, dc, math.hypot(dr, dc) * res)
             for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    best, queue, done = {start: 0.0}, [(0.0, start)], {}
    while queue:
        d, (r, c) = heapq.heappop(queue)
        if (r, c) in done:
            continue
        done[(r, c)] = d
        if (r, c) == goal:
            break
        for dr, dc, step in moves:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w and free[nr, nc]):
                continue
            if d + step < best.get((nr, nc), math.inf):
                best[(nr, nc)] = d + step
                heapq.heappush(queue, (d + step, (nr, nc)))
    return done


def shortest_route_m(scn: Scenario, clearance_m: float = 0.12) -> list[float]:
    """:func:`shortest_path_m` of every leg of an evaluation route, start first (m)."""
    if scn.route is None:
        raise ValueError(f"{scn.name} is a training world: it has no route")
    pts = [(scn.start.x, scn.start.y), *map(tuple, scn.route.destinations)]
    return [shortest_path_m(scn, a, b, clearance_m) for a, b in zip(pts[:-1], pts[1:])]


def cell_of(xs: np.ndarray, ys: np.ndarray, p: tuple[float, float]) -> tuple[int, int]:
    """(row, col) of the grid cell nearest to point p."""
    return int(np.abs(ys - p[1]).argmin()), int(np.abs(xs - p[0]).argmin())
