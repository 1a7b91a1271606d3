"""Random world layouts, generated as scenario data and validated like scenario files.

Two generators:

- :func:`random_scenario`: clutter anywhere (interior walls, boxes, cylinders of many
  sizes and heights, random looks). Used for the depth network's training frames
  (``actors.dataset``), where variety of geometry and appearance is what matters.
- :func:`room_layout`: office-like rooms for navigation training (``randomisation.random_layouts``):
  partitions with doors, furniture and pillars, a random start and goals anywhere the
  robot can reach. The evaluation offices (``eval1``, ``eval2``) are never generated or
  used for training; these layouts teach the detours through doors and around desks that
  a policy trained on Env-2's four small obstacles never sees.

:class:`Reachable` answers "can the robot drive from the start to this point?" on a
clearance grid, so that goals behind a closed room are not drawn.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from actors.robot import BODY_HALF_WIDTH_M
from actors.route_planner import cell_of, free_grid, leg_blocked, path_length_field, reachable
from actors.scenario import DESTINATION_CLEARANCE_M, PATH_CLEARANCE_M, START_CLEARANCE_M, Scenario
from actors.scenario_reader import parse_scenario
from actors.textures import TEXTURE_NAMES

# Room layouts: doors at least this wide (m; the Burger is 0.178 m wide, eval doors are
# 0.8-0.9 m) and furniture kept this far from a doorway's centre so doors stay usable.
DOOR_WIDTH_M = (0.75, 1.1)
DOOR_KEEP_CLEAR_M = 0.6
ROOM_START_CLEARANCE_M = 0.4
ROBOT_CLEARANCE_M = 0.15  # grid clearance the robot needs to pass (reachability)


def _colour(rng: np.random.Generator) -> list[float]:
    return [round(float(v), 3) for v in rng.uniform(0.15, 1.0, 3)]


def _texture(rng: np.random.Generator) -> dict[str, str]:
    return {"texture": str(rng.choice(TEXTURE_NAMES))} if rng.random() < 0.7 else {}


def _arena(rng: np.random.Generator, sx: float, sy: float, wall_h: float) -> dict[str, Any]:
    return {"size_m": [sx, sy], "wall_height_m": wall_h, "wall_color": _colour(rng),
            "floor_color": _colour(rng),
            **{f"{k}_texture": str(rng.choice(TEXTURE_NAMES)) for k in ("wall", "floor")}}


def random_scenario(rng: np.random.Generator, name: str = "random") -> Scenario:
    """A random cluttered layout (depth-network training frames).

    A walled arena of 4-10 m per side (walls 0.4-1.5 m tall), 0-3 interior walls, 2-12
    boxes (0.15-1.5 m wide, 0.3-1.5 m tall, any yaw) and 0-6 cylinders (radius
    0.08-0.5 m); every obstacle keeps 0.5 m from the start. Colours and textures are
    random too (and are randomised again per frame by the renderer).
    """
    sx, sy = (float(v) for v in rng.uniform(4.0, 10.0, 2))
    hx, hy = sx / 2, sy / 2
    wall_h = float(rng.uniform(0.4, 1.5))
    start = (float(rng.uniform(-hx + 0.5, hx - 0.5)), float(rng.uniform(-hy + 0.5, hy - 0.5)))

    def clear_of_start(x: float, y: float, radius: float) -> bool:
        return math.dist((x, y), start) - radius >= 0.5

    walls, boxes, cylinders = [], [], []
    for _ in range(int(rng.integers(0, 4))):
        length, ang = rng.uniform(1.0, 4.0), rng.choice([0.0, math.pi / 2, rng.uniform(0, math.pi)])
        cx, cy = rng.uniform(-hx + 0.5, hx - 0.5), rng.uniform(-hy + 0.5, hy - 0.5)
        a = np.clip([cx - length / 2 * math.cos(ang), cy - length / 2 * math.sin(ang)], [-hx, -hy], [hx, hy])
        b = np.clip([cx + length / 2 * math.cos(ang), cy + length / 2 * math.sin(ang)], [-hx, -hy], [hx, hy])
        t = np.linspace(0, 1, 20)[:, None]
        if np.linalg.norm(b - a) > 0.3 and all(clear_of_start(*p, 0.05) for p in (1 - t) * a + t * b):
            walls.append({"from": a.tolist(), "to": b.tolist(), "color": _colour(rng), **_texture(rng)})
    for _ in range(int(rng.integers(2, 13))):
        w, d = rng.uniform(0.15, 1.5, 2)
        r = math.hypot(w, d) / 2
        cx, cy = rng.uniform(-hx + r, hx - r), rng.uniform(-hy + r, hy - r)
        if clear_of_start(cx, cy, r):
            boxes.append({"center": [float(cx), float(cy)],
                          "size_m": [float(w), float(d), float(rng.uniform(0.3, 1.5))],
                          "yaw_deg": float(rng.uniform(0, 180)), "color": _colour(rng),
                          **_texture(rng)})
    for _ in range(int(rng.integers(0, 7))):
        r = float(rng.uniform(0.08, 0.5))
        cx, cy = rng.uniform(-hx + r, hx - r), rng.uniform(-hy + r, hy - r)
        if clear_of_start(cx, cy, r):
            cylinders.append({"center": [float(cx), float(cy)], "radius_m": r,
                              "height_m": float(rng.uniform(0.3, 1.5)), "color": _colour(rng),
                              **_texture(rng)})
    data: dict[str, Any] = {
        "name": name, "description": "random training layout (depth dataset)",
        "arena": _arena(rng, sx, sy, wall_h),
        "start": {"x": start[0], "y": start[1], "yaw_deg": float(rng.uniform(-180, 180))},
        "goal_region": {"x": [-hx, hx], "y": [-hy, hy], "clearance_m": START_CLEARANCE_M,
                        "min_distance_m": 0.0},
        "walls": walls, "boxes": boxes, "cylinders": cylinders,
    }
    return parse_scenario(data, f"<{name}>", default_name=name)


def _partition(rng: np.random.Generator, fixed: float, lo: float, hi: float,
               vertical: bool) -> tuple[list[dict[str, Any]], list[tuple[float, float]]]:
    """Wall segments of a partition at x = fixed (vertical) or y = fixed from lo to hi
    along the other axis, with 1-2 doors; returns (walls, door centres)."""
    span = hi - lo
    n_doors = 1 if span < 4.0 or rng.random() < 0.5 else 2
    edges = np.linspace(lo, hi, n_doors + 1)
    cuts, doors = [lo], []
    for k in range(n_doors):
        w = float(rng.uniform(*DOOR_WIDTH_M))
        c = float(rng.uniform(edges[k] + 0.2 + w / 2, edges[k + 1] - 0.2 - w / 2))
        cuts += [c - w / 2, c + w / 2]
        doors.append((fixed, c) if vertical else (c, fixed))
    cuts.append(hi)
    walls = []
    for a, b in zip(cuts[::2], cuts[1::2]):
        if b - a > 0.05:
            p, q = ((fixed, a), (fixed, b)) if vertical else ((a, fixed), (b, fixed))
            walls.append({"from": list(p), "to": list(q)})
    return walls, doors


def room_layout(rng: np.random.Generator, name: str = "rooms") -> Scenario:
    """A random office-like layout for navigation training (see :func:`_room_data`)."""
    return parse_scenario(_room_data(rng, name), f"<{name}>", default_name=name)


# Office routes: leg lengths as in eval1 (1.6-2.7 m) and eval2 (2.3-4.6 m), and detours
# of at most this many times the straight line (the offices' legs: 1.10-1.34).
OFFICE_LEG_M = (1.5, 4.5)
OFFICE_DETOUR_MAX = 1.4


def room_route(rng: np.random.Generator, destinations: int = 6, name: str = "rooms-route",
               offices: bool = False) -> Scenario:
    """A random office-like layout with a route of ``destinations`` points to drive in
    order, like the evaluation offices: a validation world drawn from the training
    distribution (new layouts, never the evaluation offices). Each destination lies
    where the robot can drive, DESTINATION_CLEARANCE_M clear, at least 1.5 m from the
    previous point; the time limit is 60 s per destination.

    ``offices=True`` draws routes built like eval1 and eval2 instead: always three
    rooms (both partitions of :func:`_room_data`), 3-8 pieces of furniture, and every
    leg OFFICE_LEG_M long with its straight line blocked by a wall or furniture
    (:func:`actors.route_planner.leg_blocked`), so that each destination needs a detour, but
    one of at most OFFICE_DETOUR_MAX times the straight line (no trips round the house).
    """
    kind = "office" if offices else "office-like"
    for _ in range(100):
        data = _room_data(rng, name, offices=offices)
        layout = parse_scenario(data, f"<{name}>", default_name=name)
        reach = Reachable(layout, (layout.start.x, layout.start.y), PATH_CLEARANCE_M)
        cells = np.argwhere(reach.mask)
        pts = np.column_stack([reach.xs[cells[:, 1]], reach.ys[cells[:, 0]]])
        pts = pts[layout.clearance(pts) >= DESTINATION_CLEARANCE_M]
        route, here = [], (layout.start.x, layout.start.y)
        for _ in range(destinations):
            d = np.hypot(pts[:, 0] - here[0], pts[:, 1] - here[1])
            far = pts[_office_legs(layout, here, pts, d)] if offices else pts[d >= 1.5]
            nxt = _next_destination(rng, layout, here, far, blocked_only=offices)
            if nxt is None:
                break
            route.append(list(here := nxt))
        if len(route) == destinations:
            del data["goal_region"]
            data["route"] = {"destinations": route, "time_limit_s": 60.0 * destinations}
            data["description"] = f"random {kind} validation route"
            return parse_scenario(data, f"<{name}>", default_name=name)
    raise RuntimeError(f"no {kind} layout with a route of {destinations} destinations "
                       f"in 100 tries")


def _office_legs(layout: Scenario, here: tuple[float, float], pts: np.ndarray,
                 dist: np.ndarray) -> np.ndarray:
    """Bool (N,): which points (N, 2), at straight distances ``dist`` (N,) from
    ``here``, make an office leg: OFFICE_LEG_M long and a detour of at most
    OFFICE_DETOUR_MAX times the straight line."""
    lengths, xs, ys = path_length_field(layout, here)
    cols = np.abs(pts[:, :1] - xs[None]).argmin(1)
    rows = np.abs(pts[:, 1:] - ys[None]).argmin(1)
    return ((dist >= OFFICE_LEG_M[0]) & (dist <= OFFICE_LEG_M[1])
            & (lengths[rows, cols] <= OFFICE_DETOUR_MAX * dist))


def _next_destination(rng: np.random.Generator, layout: Scenario, here: tuple[float, float],
                      candidates: np.ndarray, blocked_only: bool
                      ) -> tuple[float, float] | None:
    """A random candidate point; with ``blocked_only``, one whose straight line from
    ``here`` is blocked (up to 200 candidates tried). None when there is none."""
    if not len(candidates):
        return None
    if not blocked_only:  # one draw, as the rooms routes always took
        return tuple(float(v) for v in candidates[rng.integers(len(candidates))])
    for i in rng.permutation(len(candidates))[:200]:
        p = (float(candidates[i, 0]), float(candidates[i, 1]))
        if leg_blocked(layout, here, p, BODY_HALF_WIDTH_M):
            return p
    return None


def _room_data(rng: np.random.Generator, name: str, offices: bool = False) -> dict[str, Any]:
    """Scenario data of a random office-like layout.

    Arena 5-9 m per side. With probability 0.8 a partition crosses it (vertical or
    horizontal, 1-2 doors of 0.75-1.1 m), and with probability 0.5 a second one splits
    one side into two rooms (T-shape, as in the evaluation offices). Then 2-7 pieces of
    furniture (boxes 0.3-1.4 x 0.3-0.8 m, 0.4-1.2 m tall, axis-aligned or any yaw) and
    0-4 pillars / bins (radius 0.1-0.35 m), all kept DOOR_KEEP_CLEAR_M from doorways.
    The start is a random free point (ROOM_START_CLEARANCE_M clear) with a random yaw.
    ``offices``: the arena is 6-10 x 5-8 m (eval1 is 7 x 6, eval2 10 x 8), both
    partitions are always there (the larger side is split) and furniture is 3-8 pieces.
    """
    sx, sy = (float(v) for v in (rng.uniform((6.0, 5.0), (10.0, 8.0)) if offices
                                 else rng.uniform(5.0, 9.0, 2)))
    hx, hy = sx / 2, sy / 2
    walls: list[dict[str, Any]] = []
    doors: list[tuple[float, float]] = []
    if offices or rng.random() < 0.8:
        vertical = bool(rng.random() < 0.5)
        h_main, h_other = (hx, hy) if vertical else (hy, hx)
        at = float(rng.uniform(-h_main + 1.5, h_main - 1.5))
        w, d = _partition(rng, at, -h_other, h_other, vertical)
        walls += w
        doors += d
        if offices or rng.random() < 0.5:  # split one side: a partition from `at` to its wall
            side = 1.0 if rng.random() < 0.5 else -1.0
            if offices:  # the larger side (the draw above still made: same rooms streams)
                side = 1.0 if at < 0 else -1.0
            lo, hi = sorted((at, side * h_main))
            if hi - lo >= 2.0:
                at2 = float(rng.uniform(-h_other + 1.5, h_other - 1.5))
                w, d = _partition(rng, at2, lo, hi, not vertical)
                walls += w
                doors += d
    for wall in walls:
        wall.update({"color": _colour(rng), **_texture(rng)})
    # The start: a random point clear of the walls; furniture then keeps clear of it.
    while True:
        start = (float(rng.uniform(-hx + 0.5, hx - 0.5)), float(rng.uniform(-hy + 0.5, hy - 0.5)))
        # + 0.1 m: walls are up to 0.2 m thick around their centre line
        if all(_segment_distance(start, w["from"], w["to"]) >= ROOM_START_CLEARANCE_M + 0.1
               for w in walls):
            break

    def placeable(x: float, y: float, r: float) -> bool:
        return (all(math.dist((x, y), dc) - r >= DOOR_KEEP_CLEAR_M for dc in doors)
                and math.dist((x, y), start) - r >= ROOM_START_CLEARANCE_M)

    boxes, cylinders = [], []
    for _ in range(int(rng.integers(3, 9) if offices else rng.integers(2, 8))):
        w, d = float(rng.uniform(0.3, 1.4)), float(rng.uniform(0.3, 0.8))
        r = math.hypot(w, d) / 2
        cx, cy = float(rng.uniform(-hx + r, hx - r)), float(rng.uniform(-hy + r, hy - r))
        if placeable(cx, cy, r):
            yaw = float(rng.choice([0.0, 90.0])) if rng.random() < 0.7 else float(rng.uniform(0, 180))
            boxes.append({"center": [cx, cy], "size_m": [w, d, float(rng.uniform(0.4, 1.2))],
                          "yaw_deg": yaw, "color": _colour(rng), **_texture(rng)})
    for _ in range(int(rng.integers(0, 5))):
        r = float(rng.uniform(0.1, 0.35))
        cx, cy = float(rng.uniform(-hx + r, hx - r)), float(rng.uniform(-hy + r, hy - r))
        if placeable(cx, cy, r):
            cylinders.append({"center": [cx, cy], "radius_m": r,
                              "height_m": float(rng.uniform(0.4, 1.2)), "color": _colour(rng),
                              **_texture(rng)})
    data: dict[str, Any] = {
        "name": name, "description": "random office-like training layout",
        "arena": _arena(rng, sx, sy, float(rng.uniform(0.5, 1.2))),
        "start": {"x": start[0], "y": start[1], "yaw_deg": float(rng.uniform(-180, 180))},
        "goal_region": {"x": [-hx, hx], "y": [-hy, hy], "clearance_m": 0.3,
                        "min_distance_m": 1.0},
        "walls": walls, "boxes": boxes, "cylinders": cylinders,
    }
    return data


def _segment_distance(p: tuple[float, float], a: list[float], b: list[float]) -> float:
    """Distance (m) from point p to the segment a-b."""
    pa, ba = np.subtract(p, a), np.subtract(b, a)
    t = float(np.clip(pa @ ba / max(float(ba @ ba), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(pa - t * ba))


class Reachable:
    """Points the robot can drive to from ``origin`` in ``scn``: grid cells (0.1 m) with
    ``clearance`` (m, default ROBOT_CLEARANCE_M), 4-connected to the origin's cell."""

    RES_M = 0.1

    def __init__(self, scn: Scenario, origin: tuple[float, float],
                 clearance: float = ROBOT_CLEARANCE_M):
        free, self.xs, self.ys = free_grid(scn, clearance, res=self.RES_M)
        self.mask = reachable(free, cell_of(self.xs, self.ys, origin))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Bool (N,): whether each point (N, 2) lies in a reachable cell."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        cols = np.clip(np.rint((pts[:, 0] - self.xs[0]) / self.RES_M).astype(int), 0, len(self.xs) - 1)
        rows = np.clip(np.rint((pts[:, 1] - self.ys[0]) / self.RES_M).astype(int), 0, len(self.ys) - 1)
        return self.mask[rows, cols]
