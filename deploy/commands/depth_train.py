"""``zenav depth-train``: train the depth network on simulator frames.

Renders ``--frames`` RGB + true-depth frames from random collision-free poses in the
training worlds (env1, env2 and ``--random-worlds`` random layouts; never eval1 / eval2)
with randomised colours, textures and lighting, trains the network on them (from scratch
or fine-tuned from ``--init``), fits the metric scale on ``--val-frames`` held-out frames
of the same worlds (other poses), and writes the checkpoint plus a JSON report: the
command line, frames, steps, wall times, the loss curve and the held-out image and
pseudo-laser metrics.

    zenav depth-train --frames 4000 --steps 4000 --out depth_service/weights/small.pt
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import torch

from actors.dataset import (
    load_dataset,
    render_depth_dataset,
    save_dataset,
    training_worlds,
)
from deploy.cli import add_config_arguments
from deploy.runtime.config import load_config
from depth_service.monodepth2_io import save_depth_checkpoint
from depth_service.train import evaluate_depth, train_depth

DEFAULT_OUT = "runs/depth/depth.pt"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--frames", type=int, default=4000, help="training frames to render")
    parser.add_argument("--val-frames", type=int, default=300,
                        help="held-out frames (same worlds, other poses) for the scale fit "
                             "and the validation metrics")
    parser.add_argument("--random-worlds", type=int, default=16,
                        help="random layouts rendered besides env1 and env2")
    parser.add_argument("--steps", type=int, default=4000, help="optimiser steps")
    parser.add_argument("--batch", type=int, default=16, help="frames per step")
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (cosine)")
    parser.add_argument("--variant", choices=("small", "resnet18"),
                        help="network variant (default: depth.model)")
    parser.add_argument("--init", metavar="FOLDER_OR_FILE",
                        help="fine-tune from a monodepth2 folder or a zenav checkpoint")
    parser.add_argument("--band-weight", type=float, default=0.0,
                        help="extra loss weight on the rows around the middle row, "
                             "where the pseudo-laser samples (0: off)")
    parser.add_argument("--band-rows", type=int, default=8,
                        help="rows of that band (at the camera's resolution)")
    parser.add_argument("--dataset", metavar="FILE.npz",
                        help="cache of the rendered training frames: read when it exists "
                             "(and matches the camera), else rendered and written there")
    parser.add_argument("--out", default=DEFAULT_OUT, help="checkpoint to write")
    parser.add_argument("--report", metavar="FILE.json",
                        help="JSON report (default: the checkpoint's name with .json)")
    parser.add_argument("--seed", type=int, help="poses, looks, init, batches (run.seed)")
    parser.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default: depth.device")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _frames(args: argparse.Namespace, cfg, worlds: list, seed: int) -> tuple[dict, float]:
    """Training frames (from the --dataset cache when it is there) and render seconds."""
    cache = Path(args.dataset) if args.dataset else None
    if cache is not None and cache.is_file():
        data = load_dataset(cache, cfg)
        print(f"depth-train: {len(data['rgb'])} training frames from {cache}", file=sys.stderr)
        return data, 0.0
    t0 = time.perf_counter()
    data = render_depth_dataset(worlds, args.frames, cfg, seed, progress=not args.no_progress)
    if cache is not None:
        save_dataset(cache, data)
    return data, time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    cfg = load_config(args.config, args.overrides)
    seed = cfg.run.seed if args.seed is None else args.seed
    variant = args.variant or cfg.depth.model
    device = args.device or cfg.depth.device
    if args.threads:
        torch.set_num_threads(args.threads)
    worlds = training_worlds(args.random_worlds, seed)
    data, render_s = _frames(args, cfg, worlds, seed)
    t0 = time.perf_counter()
    val = render_depth_dataset(worlds, args.val_frames, cfg, seed + 1_000_003,
                               progress=not args.no_progress)
    render_s += time.perf_counter() - t0
    model, train_report = train_depth(
        data["rgb"], data["depth"], variant, steps=args.steps, batch=args.batch, lr=args.lr,
        init_weights=args.init, progress=not args.no_progress, seed=seed,
        val=(val["rgb"], val["depth"]), band_weight=args.band_weight,
        band_rows=args.band_rows, min_depth=cfg.depth.min_depth_m,
        max_depth=cfg.depth.max_depth_m, device=device)
    e = cfg
    val_eval = evaluate_depth(model, val["rgb"], val["depth"], e.camera.hfov_deg, e.env.n_beams,
                              e.laser.range_min_m, e.laser.range_max_m, band=cfg.depth.row_band,
                              true_ranges=val["laser"], device=device)
    out = Path(args.out)
    report: dict[str, Any] = {
        "command": shlex.join(["zenav", "depth-train", *sys.argv[2:]])
        if sys.argv[1:2] == ["depth-train"] else shlex.join(sys.argv),
        "variant": variant, "seed": seed, "frames": int(len(data["rgb"])),
        "val_frames": int(len(val["rgb"])), "steps": args.steps, "batch": args.batch,
        "lr": args.lr, "band_weight": args.band_weight, "band_rows": args.band_rows, "init": args.init,
        "worlds": [str(n) for n in data["world_names"]],
        "render_s": round(render_s, 1), "wall_time_s": None, "torch": str(torch.__version__),
        "threads": torch.get_num_threads(), "device": device,
        "train": train_report,
        "val_laser": val_eval["laser"], "val_image": val_eval["image"],
        "checkpoint": str(out),
    }
    save_depth_checkpoint(out, model, meta={k: v for k, v in report.items() if k != "train"})
    report["checkpoint_mb"] = round(out.stat().st_size / 1e6, 2)
    report["wall_time_s"] = round(time.perf_counter() - started, 1)
    report_path = Path(args.report) if args.report else out.with_suffix(".json")
    report_path.parent.mkdir(parents=True, exist_ok=True)
    report_path.write_text(json.dumps(report, indent=2))
    lz = report["val_laser"]
    print(f"depth-train: {out} ({report['checkpoint_mb']} MB), held-out pseudo-laser "
          f"mae {lz['mae_m']:.3f} m, abs rel {lz['abs_rel']:.3f}; image abs rel "
          f"{report['val_image']['abs_rel']:.3f}; report {report_path}", file=sys.stderr)
    return 0
