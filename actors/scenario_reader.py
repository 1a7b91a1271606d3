"""Scenario files: the TOML reader of a navigation world.

A scenario is a TOML file (format: ``actors/worlds/README.md``); :func:`load_scenario` reads a
built-in name (``env1``, ``env2``, ``eval1``, ``eval2``, ``eval2-long``) or a path, checks
every field and the placement of start, destinations and goal region, and fails with a
:class:`~actors.scenario.ScenarioError` that names the file and the field. Angles in the
file are degrees; the :class:`~actors.scenario.Scenario` it returns holds radians.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from actors.route_planner import cell_of, free_grid, reachable
from actors.scenario import (
    DESTINATION_CLEARANCE_M,
    PATH_CLEARANCE_M,
    START_CLEARANCE_M,
    Box,
    Color,
    Cylinder,
    GoalRegion,
    Pose2D,
    Route,
    Scenario,
    ScenarioError,
    box_corners,
)
from actors.textures import TEXTURE_NAMES

WORLDS_DIR = Path(__file__).resolve().parent / "worlds"
BUILTIN_WORLDS = ("env1", "env2", "eval1", "eval2", "eval2-long")

_MISSING = object()


class _Reader:
    """Typed access to one TOML table; every error names the file and the field path."""

    def __init__(self, source: str, table: Any, where: str):
        self.source, self.where = source, where
        if not isinstance(table, dict):
            self.fail(where, f"expected a table, got {type(table).__name__}")
        self.table: dict[str, Any] = table
        self.used: set[str] = set()

    def fail(self, field: str, problem: str) -> NoReturn:
        raise ScenarioError(f"{self.source}: {field}: {problem}")

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is _MISSING:
                self.fail(self.path(key), "missing required field")
            return default
        return self.table[key]

    def number(self, key: str, default: Any = _MISSING, *, positive: bool = False) -> float:
        v = self.raw(key, default)
        if v is None:
            return v
        return self._number(v, self.path(key), positive)

    def _number(self, v: Any, where: str, positive: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(where, f"expected a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(v):
            self.fail(where, f"must be finite, got {v!r}")
        if positive and v <= 0:
            self.fail(where, f"must be positive, got {v!r}")
        return float(v)

    def numbers(self, key: str, n: int, default: Any = _MISSING, *,
                positive: bool = False) -> tuple[float, ...]:
        v = self.raw(key, default)
        if v is default and default is not _MISSING:
            return v
        where = self.path(key)
        if not isinstance(v, list) or len(v) != n:
            self.fail(where, f"expected a list of {n} numbers, got {v!r}")
        return tuple(self._number(x, f"{where}[{i}]", positive) for i, x in enumerate(v))

    def string(self, key: str, default: Any = _MISSING) -> str:
        v = self.raw(key, default)
        if v is not None and not isinstance(v, str):
            self.fail(self.path(key), f"expected a string, got {type(v).__name__} {v!r}")
        return v

    def color(self, key: str, default: Any = _MISSING) -> Color:
        v = self.raw(key, default)
        if v is default and default is not _MISSING:
            return v
        where = self.path(key)
        if not isinstance(v, list) or len(v) not in (3, 4):
            self.fail(where, f"expected [r, g, b] or [r, g, b, a] in 0..1, got {v!r}")
        rgba = [self._number(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if not all(0.0 <= x <= 1.0 for x in rgba):
            self.fail(where, f"colour components must be in 0..1, got {v!r}")
        return tuple(rgba + [1.0] * (4 - len(rgba)))  # type: ignore[return-value]

    def texture(self, key: str) -> str | None:
        name = self.string(key, None)
        if name is not None and name not in TEXTURE_NAMES:
            self.fail(self.path(key), f"unknown texture {name!r}; known: {list(TEXTURE_NAMES)}")
        return name

    def tables(self, key: str) -> list[_Reader]:
        v = self.raw(key, [])
        if not isinstance(v, list):
            self.fail(self.path(key), "expected an array of tables ([[...]])")
        return [_Reader(self.source, t, f"{self.path(key)}[{i}]") for i, t in enumerate(v)]

    def sub(self, key: str, optional: bool = False) -> _Reader | None:
        v = self.raw(key, None if optional else _MISSING)
        return None if v is None else _Reader(self.source, v, self.path(key))

    def done(self) -> None:
        """Reject keys that were never read (typos, fields of another version)."""
        extra = sorted(set(self.table) - self.used)
        if extra:
            self.fail(self.path(extra[0]), f"unknown field; known fields here: {sorted(self.used)}")


def resolve_world(world: str | Path) -> Path:
    """Path of a built-in world name or an existing scenario file."""
    if isinstance(world, str) and world in BUILTIN_WORLDS:
        return WORLDS_DIR / f"{world}.toml"
    p = Path(world)
    if p.is_file():
        return p
    raise ScenarioError(f"{world}: no such scenario file and not a built-in world "
                        f"(built-ins: {', '.join(BUILTIN_WORLDS)})")


def load_scenario(world: str | Path) -> Scenario:
    """Read and validate a scenario: a built-in name or a path to a TOML file."""
    path = resolve_world(world)
    source = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{source}: not UTF-8 text (byte {exc.start}): not a scenario "
                            f"file") from None
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read the scenario file: {exc.strerror}"
                            ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return parse_scenario(data, source, default_name=path.stem)


def parse_scenario(data: dict[str, Any], source: str, default_name: str = "world") -> Scenario:
    """Validate a parsed TOML mapping; ``source`` names it in errors."""
    top = _Reader(source, data, "")
    name = top.string("name", default_name)
    description = top.string("description", "")
    arena = _Arena.read(top.sub("arena"))
    walls = [arena.wall(r) for r in top.tables("walls")]
    boxes = [arena.box(r) for r in top.tables("boxes")]
    cylinders = [arena.cylinder(r) for r in top.tables("cylinders")]
    st = top.sub("start")
    start = Pose2D(st.number("x"), st.number("y"), math.radians(st.number("yaw_deg", 0.0)))
    st.done()
    region_r, route_r = top.sub("goal_region", optional=True), top.sub("route", optional=True)
    if (region_r is None) == (route_r is None):
        top.fail("goal_region / route", "a world needs exactly one of [goal_region] "
                 "(training) or [route] (evaluation)")
    goal_region = arena.goal_region(region_r) if region_r is not None else None
    route = _read_route(route_r) if route_r is not None else None
    top.done()
    scn = Scenario(name=name, description=description, source=source, arena_size=arena.size,
                   floor_color=arena.floor_color, floor_texture=arena.floor_texture,
                   boxes=tuple(arena.perimeter() + walls + boxes), n_perimeter=4,
                   n_walls=len(walls), cylinders=tuple(cylinders), start=start,
                   goal_region=goal_region, route=route)
    _check_placement(scn, top)
    return scn


@dataclass
class _Arena:
    """The [arena] table, and the readers of everything that must fit inside it."""

    size: tuple[float, float]
    wall_height: float
    wall_thickness: float
    wall_color: Color
    wall_texture: str | None
    floor_color: Color
    floor_texture: str | None

    @classmethod
    def read(cls, r: _Reader) -> _Arena:
        arena = cls(r.numbers("size_m", 2, positive=True),
                    r.number("wall_height_m", 0.5, positive=True),
                    r.number("wall_thickness_m", 0.1, positive=True),
                    r.color("wall_color", (0.85, 0.85, 0.82, 1.0)), r.texture("wall_texture"),
                    r.color("floor_color", (0.6, 0.6, 0.6, 1.0)), r.texture("floor_texture"))
        r.done()
        return arena

    def perimeter(self) -> list[Box]:
        """Four walls just outside the interior, so that the free floor is exactly size."""
        (sx, sy), t, h = self.size, self.wall_thickness, self.wall_height
        look = (self.wall_color, self.wall_texture)
        return [Box((0.0, sy / 2 + t / 2), (sx + 2 * t, t, h), 0.0, *look),
                Box((0.0, -sy / 2 - t / 2), (sx + 2 * t, t, h), 0.0, *look),
                Box((sx / 2 + t / 2, 0.0), (t, sy, h), 0.0, *look),
                Box((-sx / 2 - t / 2, 0.0), (t, sy, h), 0.0, *look)]

    def check_inside(self, r: _Reader, points: list[tuple[float, float]]) -> None:
        hx, hy = self.size[0] / 2, self.size[1] / 2
        for px, py in points:
            if abs(px) > hx + 1e-6 or abs(py) > hy + 1e-6:
                r.fail(r.where, f"({px:g}, {py:g}) lies outside the {self.size[0]:g} x "
                       f"{self.size[1]:g} m arena (x in [{-hx:g}, {hx:g}], y in [{-hy:g}, {hy:g}])")

    def wall(self, r: _Reader) -> Box:
        a, b = r.numbers("from", 2), r.numbers("to", 2)
        if math.dist(a, b) <= 0:
            r.fail(r.path("to"), "a wall needs two different end points")
        box = Box(((a[0] + b[0]) / 2, (a[1] + b[1]) / 2),
                  (math.dist(a, b), r.number("thickness_m", self.wall_thickness, positive=True),
                   r.number("height_m", self.wall_height, positive=True)),
                  math.atan2(b[1] - a[1], b[0] - a[0]), r.color("color", self.wall_color),
                  r.texture("texture"))
        r.done()
        self.check_inside(r, [a, b])
        return box

    def box(self, r: _Reader) -> Box:
        box = Box(r.numbers("center", 2), r.numbers("size_m", 3, positive=True),
                  math.radians(r.number("yaw_deg", 0.0)), r.color("color", (0.55, 0.4, 0.25, 1.0)),
                  r.texture("texture"))
        r.done()
        self.check_inside(r, box_corners(box))
        return box

    def cylinder(self, r: _Reader) -> Cylinder:
        cyl = Cylinder(r.numbers("center", 2), r.number("radius_m", positive=True),
                       r.number("height_m", positive=True), r.color("color", (0.3, 0.45, 0.7, 1.0)),
                       r.texture("texture"))
        r.done()
        (cx, cy), rad = cyl.center, cyl.radius
        self.check_inside(r, [(cx - rad, cy - rad), (cx + rad, cy + rad)])
        return cyl

    def goal_region(self, r: _Reader) -> GoalRegion:
        region = GoalRegion(r.numbers("x", 2), r.numbers("y", 2),
                            r.number("clearance_m", DESTINATION_CLEARANCE_M, positive=True),
                            r.number("min_distance_m", 1.0))
        r.done()
        for axis in ("x", "y"):
            lo, hi = getattr(region, axis)
            if lo >= hi:
                r.fail(r.path(axis), f"expected [min, max] with min < max, got [{lo}, {hi}]")
        self.check_inside(r, [(region.x[0], region.y[0]), (region.x[1], region.y[1])])
        return region


def _read_route(r: _Reader) -> Route:
    raw = r.raw("destinations")
    if not isinstance(raw, list) or not raw:
        r.fail(r.path("destinations"), "expected a non-empty list of [x, y] pairs")
    dests = tuple(_pair(r, v, f"{r.path('destinations')}[{i}]") for i, v in enumerate(raw))
    route = Route(dests, r.number("time_limit_s", None, positive=True))
    r.done()
    return route


def _pair(r: _Reader, v: Any, where: str) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        r.fail(where, f"expected [x, y], got {v!r}")
    return r._number(v[0], f"{where}[0]"), r._number(v[1], f"{where}[1]")


def _check_placement(scn: Scenario, top: _Reader) -> None:
    """Start, destinations and goal region must be free, and each destination reachable."""
    hx, hy = scn.half_extent
    s = (scn.start.x, scn.start.y)
    if abs(s[0]) > hx or abs(s[1]) > hy:
        top.fail("start", f"({s[0]:g}, {s[1]:g}) lies outside the arena")
    if (c := float(scn.clearance(np.array([s]))[0])) < START_CLEARANCE_M:
        top.fail("start", f"({s[0]:g}, {s[1]:g}) is {'inside' if c < 0 else f'{c:.2f} m from'} "
                 f"an obstacle; the robot needs {START_CLEARANCE_M} m")
    if scn.route is not None:
        free, xs, ys = free_grid(scn, PATH_CLEARANCE_M)
        region = reachable(free, cell_of(xs, ys, s))
        for i, d in enumerate(scn.route.destinations):
            where = f"route.destinations[{i}]"
            if abs(d[0]) > hx or abs(d[1]) > hy:
                top.fail(where, f"({d[0]:g}, {d[1]:g}) lies outside the arena")
            c = float(scn.clearance(np.array([d]))[0])
            if c < DESTINATION_CLEARANCE_M:
                top.fail(where, f"({d[0]:g}, {d[1]:g}) is "
                         f"{'inside' if c < 0 else f'only {c:.2f} m from'} an obstacle; "
                         f"destinations need {DESTINATION_CLEARANCE_M} m clearance")
            if not region[cell_of(xs, ys, d)]:
                top.fail(where, f"({d[0]:g}, {d[1]:g}) cannot be reached from the start "
                         f"through gaps with {PATH_CLEARANCE_M} m clearance")
    if scn.goal_region is not None:
        g = scn.goal_region
        gx, gy = np.meshgrid(np.linspace(*g.x, 41), np.linspace(*g.y, 41))
        if (scn.clearance(np.stack([gx.ravel(), gy.ravel()], 1)) < g.clearance).all():
            top.fail("goal_region", f"no point of the region has {g.clearance} m clearance "
                     "to the obstacles")
