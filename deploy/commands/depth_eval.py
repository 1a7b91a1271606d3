"""``zenav depth-eval --json FILE [--plot FILE.png]``: the depth network on unseen worlds.

Renders ``--frames`` frames from random collision-free poses in the evaluation worlds
(eval1, eval2: never rendered for training), in the worlds' own look unless
``--randomise``, and reports

- the pseudo-laser against the true laser ranges on the same rays, both clipped to the
  laser's [range_min_m, range_max_m] as the observation is: ``mae_m``, ``abs_rel``,
  ``frac_within_10pct``, ``n_frames`` (also per world, and ``laser_true_below_max``:
  the same on the rays whose true range is inside the laser's range, i.e. without the
  easy "both read the maximum" rays);
- monodepth2's image metrics on every pixel with a surface in (min_depth, max_depth):
  ``image.abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1`` (delta < 1.25) ...;
- ``meets_targets``: ``mae_m`` <= 0.15 m, pseudo-laser and image ``abs_rel`` <= 0.10.

``--plot`` draws example frames: camera frame, predicted disparity (1 / m), true depth,
and the pseudo-laser against the laser on a top-down map.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from actors.dataset import render_depth_dataset
from actors.scenario_reader import load_scenario
from actors.world_cli import draw_map
from deploy.cli import add_config_arguments
from deploy.runtime.config import load_config
from depth_service.losses import range_metrics
from depth_service.model import predict_depth
from depth_service.monodepth2_io import load_configured_model, load_depth_weights
from depth_service.pseudo_laser import PseudoLaser
from depth_service.train import evaluate_depth
from protocol.camera import beam_angles

TARGETS = {"mae_m": 0.15, "abs_rel": 0.10, "image_abs_rel": 0.10}
EVAL_SEED_OFFSET = 2_000_003  # eval poses never coincide with depth-train's seeds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--weights", metavar="FILE_OR_FOLDER",
                        help="zenav checkpoint or monodepth2 folder (default: depth.weights, "
                             "else the shipped checkpoint)")
    parser.add_argument("--frames", type=int, default=400, help="frames over the eval worlds")
    parser.add_argument("--worlds", nargs="+", default=["eval1", "eval2"],
                        help="worlds to evaluate in (default: eval1 eval2)")
    parser.add_argument("--json", required=True, metavar="FILE", help="metrics to write")
    parser.add_argument("--plot", metavar="FILE.png", help="picture of example frames")
    parser.add_argument("--band", type=int, help="rows sampled around the middle row "
                                                 "(default: depth.row_band)")
    parser.add_argument("--randomise", action="store_true",
                        help="randomised colours / textures / lighting instead of the "
                             "worlds' own look")
    parser.add_argument("--seed", type=int, help="poses (run.seed)")
    parser.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    cfg = load_config(args.config, args.overrides)
    if args.threads:
        torch.set_num_threads(args.threads)
    seed = (cfg.run.seed if args.seed is None else args.seed) + EVAL_SEED_OFFSET
    band = args.band or cfg.depth.row_band
    model = load_depth_weights(args.weights) if args.weights else load_configured_model(cfg.depth)
    data = render_depth_dataset(args.worlds, args.frames, cfg, seed, randomise=args.randomise,
                                progress=not args.no_progress)
    e = cfg

    def evaluate(idx: np.ndarray) -> dict[str, Any]:
        return evaluate_depth(model, data["rgb"][idx], data["depth"][idx], e.camera.hfov_deg,
                              e.env.n_beams, e.laser.range_min_m, e.laser.range_max_m, band=band,
                              columns_per_beam=e.camera.columns_per_beam,
                              true_ranges=data["laser"][idx])

    everything = evaluate(np.arange(len(data["rgb"])))
    per_world = {str(name): evaluate(np.flatnonzero(data["world"] == k))
                 for k, name in enumerate(data["world_names"])}
    pred_ranges = _pseudo_laser(model, data["rgb"], cfg, band)
    inside = data["laser"] < e.laser.range_max_m
    laser = everything["laser"]
    result: dict[str, Any] = {
        "mae_m": laser["mae_m"], "abs_rel": laser["abs_rel"],
        "frac_within_10pct": laser["frac_within_10pct"], "n_frames": everything["n_frames"],
        "n_ranges": laser["n_ranges"], "image": everything["image"],
        "laser_true_below_max": range_metrics(pred_ranges[inside], data["laser"][inside]),
        "per_world": {name: {"n_frames": r["n_frames"], **r["laser"], "image": r["image"]}
                      for name, r in per_world.items()},
        "targets": TARGETS,
        "meets_targets": {"mae_m": laser["mae_m"] <= TARGETS["mae_m"],
                          "abs_rel": laser["abs_rel"] <= TARGETS["abs_rel"],
                          "image_abs_rel": everything["image"]["abs_rel"]
                          <= TARGETS["image_abs_rel"]},
        "weights": args.weights or cfg.depth.weights or "shipped (depth_service/weights/small.pt)",
        "model": model.describe(), "worlds": list(args.worlds), "band": band,
        "randomise": args.randomise, "seed": seed,
        "command": shlex.join(["zenav", "depth-eval", *sys.argv[2:]])
        if sys.argv[1:2] == ["depth-eval"] else shlex.join(sys.argv),
    }
    if args.plot:
        plot_examples(args.plot, model, data, pred_ranges, cfg)
        result["plot"] = args.plot
    result["wall_s"] = round(time.perf_counter() - started, 1)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    print(f"depth-eval: {result['n_frames']} frames of {', '.join(args.worlds)}: pseudo-laser "
          f"mae {result['mae_m']:.3f} m, abs rel {result['abs_rel']:.3f}, within 10% "
          f"{result['frac_within_10pct']:.2f}; image abs rel {result['image']['abs_rel']:.3f}, "
          f"a1 {result['image']['a1']:.3f} -> {args.json}", file=sys.stderr)
    return 0


def _pseudo_laser(model, rgb: np.ndarray, cfg, band: int, chunk: int = 32) -> np.ndarray:
    """Ranges (N, n) through the service's own path (:class:`PseudoLaser`)."""
    e = cfg
    laser = PseudoLaser(model, e.camera.hfov_deg, e.env.n_beams, e.laser.range_min_m, e.laser.range_max_m,
                        band=band, columns_per_beam=e.camera.columns_per_beam)
    return np.concatenate([laser(rgb[i:i + chunk]) for i in range(0, len(rgb), chunk)])


def plot_examples(path: str, model, data: dict[str, np.ndarray], pred_ranges: np.ndarray,
                  cfg, per_world: int = 2) -> None:
    """One row per example frame (``per_world`` per world, spread over the poses):
    camera frame, predicted disparity, true depth, top-down pseudo-laser vs laser."""
    import matplotlib  # lazy: only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: only when plotting


    e = cfg
    rows = [int(i) for k in range(len(data["world_names"]))
            for i in np.flatnonzero(data["world"] == k)[
                np.linspace(0, np.sum(data["world"] == k) - 1, per_world + 2)[1:-1].astype(int)]]
    pred = predict_depth(model, data["rgb"][rows])
    angles = beam_angles(e.env.n_beams, e.camera.width, e.camera.hfov_deg)
    fig, axes = plt.subplots(len(rows), 4, figsize=(15, 3.2 * len(rows)), squeeze=False)
    for r, (i, ax) in enumerate(zip(rows, axes)):
        name = str(data["world_names"][data["world"][i]])
        true_depth = np.where(np.isfinite(data["depth"][i]), data["depth"][i], np.nan)
        ax[0].imshow(data["rgb"][i])
        im = ax[1].imshow(1.0 / pred[r], cmap="magma", vmin=0, vmax=3.0)
        fig.colorbar(im, ax=ax[1], fraction=0.035, label="1/m")
        im = ax[2].imshow(true_depth, cmap="viridis", vmin=0, vmax=8)
        fig.colorbar(im, ax=ax[2], fraction=0.035, label="m")
        for a in ax[:3]:
            a.axhline(e.camera.height // 2, color="w", lw=0.5, ls=":")
            a.set_xticks([]), a.set_yticks([])
        ax[0].set_title(f"{name}, frame {i}: camera", fontsize=9)
        ax[1].set_title("predicted disparity", fontsize=9)
        ax[2].set_title("true depth (white: no surface)", fontsize=9)
        x, y, yaw = (float(v) for v in data["pose"][i])
        scn = load_scenario(name)
        draw_map(ax[3], scn)
        lines = []
        for ranges, style, label in ((data["laser"][i], "o-", "laser (truth)"),
                                     (pred_ranges[i], "x--", "pseudo-laser")):
            px, py = x + ranges * np.cos(yaw + angles), y + ranges * np.sin(yaw + angles)
            lines += ax[3].plot(px, py, style, ms=4, lw=0.9, label=label, zorder=5)
        ax[3].plot([x], [y], "k^", ms=6, zorder=6)
        (hx, hy), reach = scn.half_extent, e.laser.range_max_m + 0.3  # the laser's reach, in the arena
        ax[3].set_xlim(max(x - reach, -hx - 0.2), min(x + reach, hx + 0.2))
        ax[3].set_ylim(max(y - reach, -hy - 0.2), min(y + reach, hy + 0.2))
        ax[3].set_aspect("equal")
        err = np.abs(pred_ranges[i] - data["laser"][i]).mean()
        ax[3].set_title(f"top-down, mean |error| {err:.2f} m", fontsize=9)
        ax[3].legend(handles=lines, fontsize=7, loc="upper right")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
