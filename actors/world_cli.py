"""``zenav world show WORLD --out FILE.png [--camera] [--gui]``: look at a world.

``WORLD`` ``rooms`` draws random office-like training layouts (``randomisation.random_layouts``,
``actors/layouts.py``): ``--seed S`` picks them, ``--grid N`` draws N x N of them.

Draws the top-down map (walls, obstacles, start pose, numbered destinations or the goal
region) and, with ``--camera``, the robot's camera frame at the start beside its
ground-truth depth, like Fig. 2 of the paper (which shows the predicted disparity).
``--gui`` also opens PyBullet's own window (needs a display) until Enter is pressed.
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap

import numpy as np

from actors.layouts import room_layout
from actors.scenario import ScenarioError, box_corners
from actors.scenario_reader import load_scenario
from actors.sim import GuiUnavailableError, NavWorld
from deploy.runtime.cli_args import add_config_arguments
from deploy.runtime.config import load_config
from protocol.camera import beam_angles, beam_columns


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    show = sub.add_parser("show", help="draw a world to a PNG file")
    show.add_argument("world", help="built-in world (env1, env2, eval1, eval2), scenario file, "
                      "or 'rooms' (random training layouts)")
    show.add_argument("--seed", type=int, default=0, help="rooms: seed of the layouts")
    show.add_argument("--grid", type=int, default=1, metavar="N",
                      help="rooms: draw N x N layouts")
    show.add_argument("--out", required=True, metavar="FILE.png", help="image to write")
    show.add_argument("--camera", action="store_true",
                      help="add the start pose's camera frame and its ground-truth depth")
    show.add_argument("--gui", action="store_true",
                      help="also open the PyBullet GUI (needs a display); Enter closes it")
    add_config_arguments(show)


Beams = tuple[float, float, float, np.ndarray, np.ndarray]  # x, y, yaw, angles, ranges


def draw_map(ax, scn, beams: Beams | None = None) -> None:
    """Top-down map of a scenario on a matplotlib axis (metres, x right, y up). With
    ``beams`` = (x, y, yaw, angles, ranges) it also draws those rays from (x, y)."""
    from matplotlib.patches import Circle, Polygon, Rectangle  # lazy: only when plotting


    hx, hy = scn.half_extent
    ax.add_patch(Rectangle((-hx, -hy), 2 * hx, 2 * hy, color=scn.floor_color[:3], alpha=0.35,
                           zorder=0))
    for i, b in enumerate(scn.boxes):
        corners = np.array(box_corners(b))[[0, 1, 3, 2]]
        edge = "black" if i < scn.n_perimeter + scn.n_walls else "0.25"
        ax.add_patch(Polygon(corners, closed=True, facecolor=b.color[:3], edgecolor=edge,
                             lw=0.6, zorder=2))
    for cyl in scn.cylinders:
        ax.add_patch(Circle(cyl.center, cyl.radius, facecolor=cyl.color[:3], edgecolor="0.25",
                            lw=0.6, zorder=2))
    if scn.goal_region is not None:
        g = scn.goal_region
        ax.add_patch(Rectangle((g.x[0], g.y[0]), g.x[1] - g.x[0], g.y[1] - g.y[0], fill=False,
                               ls="--", ec="tab:red", lw=1.2, zorder=3,
                               label=f"goal region (clearance {g.clearance:g} m)"))
    s = scn.start
    if scn.route is not None:
        pts = np.array([(s.x, s.y), *scn.route.destinations])
        ax.plot(pts[:, 0], pts[:, 1], ls=":", color="tab:red", lw=1.0, zorder=3,
                label=f"straight legs, {scn.route_length_m:.2f} m")
        for i, (x, y) in enumerate(scn.route.destinations, start=1):
            ax.add_patch(Circle((x, y), 0.2, color="tab:red", zorder=4))
            ax.text(x, y, str(i), color="white", ha="center", va="center", fontsize=8,
                    fontweight="bold", zorder=5)
    if beams is not None:
        bx, by, byaw, angles, ranges = beams
        for a, r in zip(angles, ranges):
            ax.plot([bx, bx + r * math.cos(byaw + a)], [by, by + r * math.sin(byaw + a)],
                    color="tab:orange", lw=0.7, zorder=3)
    ax.add_patch(Circle((s.x, s.y), 0.11, color="tab:green", zorder=4, label="start"))
    ax.arrow(s.x, s.y, 0.35 * math.cos(s.yaw), 0.35 * math.sin(s.yaw), width=0.03,
             color="tab:green", zorder=4)
    t = 0.15
    ax.set_xlim(-hx - t, hx + t)
    ax.set_ylim(-hy - t, hy + t)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    title = f"{scn.name}: {scn.description}" if scn.description else scn.name
    ax.set_title(textwrap.fill(title, 60), fontsize=9)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)


ROOMS = "rooms"


def show(world: str, out: str, camera: bool = False, gui: bool = False,
         config: str | None = None, overrides: list[str] | None = None, seed: int = 0,
         grid: int = 1) -> None:
    """Write the picture of ``world`` to ``out`` (PNG)."""
    import matplotlib  # lazy: only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: only when plotting


    cfg = load_config(config, overrides or [])
    if world == ROOMS:
        _show_rooms(out, seed, grid, camera, gui)
        return
    scn = load_scenario(world)
    view = None
    if camera or gui:
        with NavWorld(scn, cfg, gui=gui) as sim:
            if camera:
                view = _start_view(sim)
            if gui:
                input("PyBullet GUI open; press Enter to close it and write the picture... ")
    if view is None:
        fig, ax = plt.subplots(figsize=(6, 6))
        draw_map(ax, scn)
    else:
        fig = _camera_figure(scn, cfg, *view)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _show_rooms(out: str, seed: int, grid: int, camera: bool, gui: bool) -> None:
    import matplotlib.pyplot as plt  # lazy: only when plotting


    if camera or gui:
        raise ScenarioError("rooms: --camera / --gui need a fixed world; save a layout or "
                            "look at one built-in world instead")
    if not 1 <= grid <= 6:
        raise ScenarioError(f"rooms: --grid must be 1..6, got {grid}")
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(grid, grid, figsize=(5 * grid, 5 * grid), squeeze=False)
    for ax in axes.ravel():
        draw_map(ax, room_layout(rng))
    fig.tight_layout()
    fig.savefig(out, dpi=100 if grid > 1 else 120)
    plt.close(fig)


def _start_view(sim) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Camera frame, true depth and the camera's pseudo-laser beams at the start pose."""
    s, cfg = sim.scenario.start, sim.cfg
    rgb, depth = sim.render_camera(s.x, s.y, s.yaw)
    eye = sim.camera_eye(s.x, s.y, s.yaw)
    angles = beam_angles(cfg.env.n_beams, cfg.camera.width, cfg.camera.hfov_deg)
    return rgb, depth, (eye[0], eye[1], s.yaw, angles, sim.camera_beam_ranges(s.x, s.y, s.yaw))


def _camera_figure(scn, cfg, rgb: np.ndarray, depth: np.ndarray, beams: tuple):
    """Map with the camera's beams | camera frame | ground-truth depth (Fig. 2 layout)."""
    import matplotlib.pyplot as plt  # lazy: only when plotting


    fig = plt.figure(figsize=(12, 5.2))
    draw_map(fig.add_subplot(1, 3, 1), scn, beams)
    ax_rgb, ax_d = fig.add_subplot(1, 3, 2), fig.add_subplot(1, 3, 3)
    ax_rgb.imshow(rgb)
    ax_rgb.set_title(f"camera at the start ({rgb.shape[1]} x {rgb.shape[0]} px, "
                     f"{cfg.camera.hfov_deg:g} deg)", fontsize=9)
    im = ax_d.imshow(np.clip(depth, 0.0, 2 * cfg.laser.range_max_m), cmap="magma_r")
    ax_d.set_title("ground-truth z-depth (m); cyan: pseudo-laser samples", fontsize=9)
    fig.colorbar(im, ax=ax_d, fraction=0.036, pad=0.03)
    row = rgb.shape[0] // 2
    for ax in (ax_rgb, ax_d):
        ax.plot(beam_columns(cfg.env.n_beams, rgb.shape[1]), [row] * cfg.env.n_beams, "c|", ms=9,
                mew=1.5)
        ax.axhline(row, color="cyan", lw=0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    return fig


def run(args: argparse.Namespace) -> int:
    try:
        show(args.world, args.out, camera=args.camera, gui=args.gui, config=args.config,
             overrides=args.overrides, seed=args.seed, grid=args.grid)
    except (ScenarioError, GuiUnavailableError) as exc:
        print(f"zenav world: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0
