"""``zenav world show WORLD --out FILE.png [--camera] [--gui]``: look at a world.

Draws the top-down map (walls, obstacles, start pose, numbered destinations or the goal
region) and, with ``--camera``, the robot's camera frame at the start beside its
ground-truth depth, like Fig. 2 of the paper (which shows the predicted disparity).
``--gui`` also opens PyBullet's own window (needs a display) until Enter is pressed.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from protocol.config import load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from deploy.cli import add_config_arguments

    sub = parser.add_subparsers(dest="action", required=True)
    show = sub.add_parser("show", help="draw a world to a PNG file")
    show.add_argument("world", help="built-in world (env1, env2, eval1, eval2) or scenario file")
    show.add_argument("--out", required=True, metavar="FILE.png", help="image to write")
    show.add_argument("--camera", action="store_true",
                      help="add the start pose's camera frame and its ground-truth depth")
    show.add_argument("--gui", action="store_true",
                      help="also open the PyBullet GUI (needs a display); Enter closes it")
    add_config_arguments(show)


def draw_map(ax, scn, beams: tuple[float, float, float, np.ndarray, np.ndarray] | None = None) -> None:
    """Top-down map of a scenario on a matplotlib axis (metres, x right, y up). With
    ``beams`` = (x, y, yaw, angles, ranges) it also draws those rays from (x, y)."""
    from matplotlib.patches import Circle, Polygon, Rectangle

    from actors.scenario import _box_corners

    hx, hy = scn.half_extent
    ax.add_patch(Rectangle((-hx, -hy), 2 * hx, 2 * hy, color=scn.floor_color[:3], alpha=0.35,
                           zorder=0))
    for i, b in enumerate(scn.boxes):
        corners = np.array(_box_corners(b))[[0, 1, 3, 2]]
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
    ax.set_title(f"{scn.name}: {scn.description}" if scn.description else scn.name, fontsize=9)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)


def show(world: str, out: str, camera: bool = False, gui: bool = False,
         config: str | None = None, overrides: list[str] | None = None) -> None:
    """Write the picture of ``world`` to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from actors.scenario import load_scenario
    from actors.sim import NavWorld

    cfg = load_config(config, overrides or [])
    scn = load_scenario(world)
    if not (camera or gui):
        fig, ax = plt.subplots(figsize=(6, 6))
        draw_map(ax, scn)
    else:
        with NavWorld(scn, cfg.env, gui=gui) as sim:
            s = scn.start
            rgb, depth = sim.render_camera(s.x, s.y, s.yaw)
            from protocol.camera import beam_angles
            angles = beam_angles(cfg.env.n_beams, cfg.env.camera_width, cfg.env.camera_hfov_deg)
            eye = sim.camera_eye(s.x, s.y, s.yaw)
            beams = (eye[0], eye[1], s.yaw, angles, sim.camera_beam_ranges(s.x, s.y, s.yaw))
            if gui:
                input("PyBullet GUI open; press Enter to close it and write the picture... ")
        if not camera:
            fig, ax = plt.subplots(figsize=(6, 6))
            draw_map(ax, scn)
        else:
            fig = plt.figure(figsize=(12, 5.2))
            ax = fig.add_subplot(1, 3, 1)
            draw_map(ax, scn, beams)
            ax_rgb, ax_d = fig.add_subplot(1, 3, 2), fig.add_subplot(1, 3, 3)
            ax_rgb.imshow(rgb)
            ax_rgb.set_title(f"camera at the start ({rgb.shape[1]} x {rgb.shape[0]}, "
                             f"{cfg.env.camera_hfov_deg:g} deg)", fontsize=9)
            shown = np.clip(depth, 0.0, cfg.env.range_max_m * 2)
            im = ax_d.imshow(shown, cmap="magma_r")
            ax_d.set_title("ground-truth z-depth (m)", fontsize=9)
            fig.colorbar(im, ax=ax_d, fraction=0.036, pad=0.03)
            from protocol.camera import beam_columns
            row = rgb.shape[0] // 2
            for a in (ax_rgb, ax_d):
                a.axhline(row, color="cyan", lw=0.6)
                a.plot(beam_columns(cfg.env.n_beams, rgb.shape[1]), [row] * cfg.env.n_beams,
                       "c|", ms=8)
                a.set_xticks([])
                a.set_yticks([])
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from actors.scenario import ScenarioError
    from actors.sim import GuiUnavailableError

    try:
        show(args.world, args.out, camera=args.camera, gui=args.gui, config=args.config,
             overrides=args.overrides)
    except (ScenarioError, GuiUnavailableError) as exc:
        print(f"zenav world: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0
