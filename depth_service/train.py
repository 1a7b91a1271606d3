"""Supervised training of the depth network on arrays of simulator frames.

The simulator's dataset renderer (actors package) hands over RGB frames and their
ground-truth z-depth as arrays; this module trains on them, fits the metric scale on
held-out frames and evaluates. ``zenav depth-train`` / ``depth-eval`` wrap these.

Training step: sample a batch, resize the frames to the network's input size, augment
(random horizontal flip of frame and depth together; monodepth2's colour jitter:
brightness, contrast, saturation +-0.2 and hue +-0.1, each sample with probability
0.5), predict disparity at scales 0..3, resize each to the ground-truth size (as
monodepth2 does for its multi-scale loss), convert with ``disp_to_depth`` and average
:func:`depth_service.losses.supervised_depth_loss` over the scales; Adam.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from rich.progress import Progress, TextColumn

from depth_service.losses import (depth_metrics, range_metrics, supervised_depth_loss,
                                  valid_depth_mask)
from depth_service.model import (VARIANTS, DepthNet, build_depth_net, disp_to_depth,
                                 predict_depth, resize_disparity, rgb_to_input)
from depth_service.monodepth2_io import load_depth_weights
from protocol.camera import depth_to_ranges, middle_rows

_GRAY = (0.299, 0.587, 0.114)  # ITU-R 601 luma, as torchvision's rgb_to_grayscale
_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114],
                            [0.596, -0.274, -0.322],
                            [0.211, -0.523, 0.312]])


def _gray(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(dim=1)
    return (_GRAY[0] * r + _GRAY[1] * g + _GRAY[2] * b).unsqueeze(1)


def _rotate_hue(x: torch.Tensor, turns: torch.Tensor) -> torch.Tensor:
    """Rotate the chroma of RGB (B, 3, H, W) by ``turns`` (B,) of the hue circle (YIQ)."""
    angle = turns * 2.0 * math.pi
    cos, sin = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(cos), torch.zeros_like(cos)
    rot = torch.stack([torch.stack([one, zero, zero], -1),
                       torch.stack([zero, cos, -sin], -1),
                       torch.stack([zero, sin, cos], -1)], -2)  # (B, 3, 3)
    to_yiq = _RGB_TO_YIQ.to(x)
    m = torch.linalg.inv(to_yiq) @ rot @ to_yiq
    return torch.einsum("bij,bjhw->bihw", m, x)


def colour_jitter(x: torch.Tensor, generator: torch.Generator, brightness: float = 0.2,
                  contrast: float = 0.2, saturation: float = 0.2, hue: float = 0.1,
                  p: float = 0.5) -> torch.Tensor:
    """monodepth2's colour augmentation on RGB (B, 3, H, W) in [0, 1], per sample with
    probability ``p``; factors uniform in [1 - a, 1 + a], hue shift in [-hue, hue] turns."""
    b = x.shape[0]

    def uniform(amount: float) -> torch.Tensor:
        u = torch.rand(b, generator=generator) * 2.0 - 1.0
        return (u * amount).to(x.device)

    def per_sample(v: torch.Tensor) -> torch.Tensor:
        return v.view(b, 1, 1, 1)

    y = x * per_sample(1.0 + uniform(brightness))
    mean = _gray(y).mean(dim=(1, 2, 3), keepdim=True)
    y = (y - mean) * per_sample(1.0 + uniform(contrast)) + mean
    gray = _gray(y)
    y = (y - gray) * per_sample(1.0 + uniform(saturation)) + gray
    y = _rotate_hue(y, uniform(hue)).clamp(0.0, 1.0)
    apply = per_sample(torch.rand(b, generator=generator) < p).to(x.device)
    return torch.where(apply, y, x)


def random_flip(x: torch.Tensor, depth: torch.Tensor, generator: torch.Generator
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Flip frame (B, 3, h, w) and depth (B, 1, H, W) left-right together, p = 0.5 each."""
    flip = torch.rand(x.shape[0], generator=generator) < 0.5
    flip = flip.to(x.device).view(-1, 1, 1, 1)
    return (torch.where(flip, x.flip(-1), x), torch.where(flip, depth.flip(-1), depth))


def _check_dataset(frames_rgb: np.ndarray, frames_depth: np.ndarray) -> None:
    if frames_rgb.dtype != np.uint8 or frames_rgb.ndim != 4 or frames_rgb.shape[-1] != 3:
        raise ValueError(f"frames_rgb must be uint8 (N, H, W, 3), got {frames_rgb.dtype} "
                         f"{frames_rgb.shape}")
    if frames_depth.shape != frames_rgb.shape[:3]:
        raise ValueError(f"frames_depth must be (N, H, W) = {frames_rgb.shape[:3]}, got "
                         f"{frames_depth.shape}")
    if len(frames_rgb) == 0:
        raise ValueError("no frames to train on")


def _initial_model(variant: str, init_weights: str | None, input_size: tuple[int, int] | None,
                   **limits: float) -> DepthNet:
    height, width = input_size if input_size is not None else (None, None)
    fresh = build_depth_net(variant, height=height, width=width, **limits)
    if init_weights is None:
        return fresh
    model = load_depth_weights(init_weights)
    want = VARIANTS[variant]
    if model.encoder.width_mult != want.width_mult:
        raise ValueError(f"init_weights {init_weights} has width x{model.encoder.width_mult:g}, "
                         f"variant {variant!r} needs x{want.width_mult:g}")
    model.variant, model.height, model.width = fresh.variant, fresh.height, fresh.width
    model.min_depth, model.max_depth = limits["min_depth"], limits["max_depth"]
    return model


def train_depth(frames_rgb: np.ndarray, frames_depth: np.ndarray, variant: str = "small", *,
                steps: int = 2000, epochs: float | None = None, batch: int = 16,
                lr: float = 1e-4, lr_schedule: str = "cosine",
                input_size: tuple[int, int] | None = None, init_weights: str | None = None, augment: bool = True,
                progress: bool = True, seed: int = 0, val_fraction: float = 0.1,
                val: tuple[np.ndarray, np.ndarray] | None = None, band_weight: float = 0.0,
                band_rows: int = 8, min_depth: float = 0.1, max_depth: float = 100.0,
                device: torch.device | str = "cpu") -> tuple[DepthNet, dict[str, Any]]:
    """Train (or fine-tune) a depth network on simulator frames.

    Args:
        frames_rgb: uint8 (N, H, W, 3) camera frames.
        frames_depth: float32 (N, H, W) ground-truth z-depth in metres (inf / nan /
            out-of-range pixels are ignored by the loss).
        variant: a :data:`depth_service.model.VARIANTS` name.
        steps: optimiser steps; ``epochs`` (passes over the training frames), when
            given, replaces it: ``steps = ceil(epochs * n_train / batch)``.
        batch: frames per step. lr: Adam learning rate.
        lr_schedule: "cosine" (anneal to 0 over the run) or "constant".
        input_size: (H, W) network input, multiples of 32; default the variant's.
        init_weights: zenav checkpoint or monodepth2 folder to fine-tune from
            (transfer learning, as the paper); None trains from scratch.
        augment: flip + colour jitter. progress: show a rich progress bar.
        seed: seeds weight init, batch sampling, augmentation and the val split.
        val_fraction: share of frames held out for the scale fit and val metrics.
        val: explicit held-out (rgb, depth) frames for the scale fit and val metrics
            instead of a ``val_fraction`` split (then every given frame trains).
        band_weight, band_rows: the loss over the ``band_rows`` rows around the middle
            row (what the pseudo-laser samples) is added with this weight (0: off).
        min_depth, max_depth: disp_to_depth limits (metres) and the loss's valid range.

    Returns:
        (model in eval mode with ``scale`` fitted on the held-out frames, report dict
        of plain values: sizes, timings, loss curve, scale, val metrics).
    """
    _check_dataset(frames_rgb, frames_depth)
    if lr_schedule not in ("cosine", "constant"):
        raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {lr_schedule!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(frames_rgb))
    n_val = int(round(val_fraction * len(order))) if len(order) > 1 and val is None else 0
    val_idx, train_idx = np.sort(order[:n_val]), np.sort(order[n_val:])
    if val is not None:
        _check_dataset(*val)
    val_rgb, val_depth = val if val is not None else (frames_rgb[val_idx], frames_depth[val_idx])
    if epochs is not None:
        steps = max(1, math.ceil(epochs * len(train_idx) / batch))
    if steps < 1 or batch < 1:
        raise ValueError(f"steps and batch must be >= 1, got {steps}, {batch}")
    if band_weight < 0:
        raise ValueError(f"band_weight must be >= 0, got {band_weight}")

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = _initial_model(variant, init_weights, input_size, min_depth=min_depth, max_depth=max_depth)
    model.scale = 1.0  # the network learns metric depth; the scale fit corrects the rest
    model.to(device).train()
    gen = torch.Generator().manual_seed(seed)
    rgb_all = torch.from_numpy(np.ascontiguousarray(frames_rgb[train_idx]))
    depth_all = torch.from_numpy(np.ascontiguousarray(frames_depth[train_idx], dtype=np.float32))
    optim = torch.optim.Adam(model.parameters(), lr=lr)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=steps)
             if lr_schedule == "cosine" else None)
    h, w = frames_depth.shape[1:]
    band = middle_rows(h, band_rows)

    def scale_loss(disp: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        pred = disp_to_depth(resize_disparity(disp, h, w), min_depth, max_depth)[1]
        loss = supervised_depth_loss(pred, gt, mask)[0]
        if band_weight:
            loss = loss + band_weight * supervised_depth_loss(
                pred[..., band, :], gt[..., band, :], mask[..., band, :])[0]
        return loss

    losses: list[float] = []
    t0 = time.perf_counter()
    bar = Progress(*Progress.get_default_columns(), TextColumn("loss {task.fields[loss]:.4f}"),
                   disable=not progress)
    with bar:
        task = bar.add_task(f"depth {variant}", total=steps, loss=float("nan"))
        for _ in range(steps):
            idx = torch.randint(len(train_idx), (batch,), generator=gen)
            x = rgb_to_input(rgb_all[idx], model.height, model.width, device)
            gt = depth_all[idx].to(device).unsqueeze(1)
            if augment:
                x, gt = random_flip(x, gt, gen)
                x = colour_jitter(x, gen)
            mask = valid_depth_mask(gt, min_depth, max_depth)
            loss = torch.stack([scale_loss(d, gt, mask)
                                for d in model.forward_all_scales(x)]).mean()
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            if sched is not None:
                sched.step()
            losses.append(float(loss.detach()))
            bar.update(task, advance=1, loss=losses[-1])
    train_s = time.perf_counter() - t0
    model.eval()

    n_val = len(val_rgb)
    scale_rgb, scale_depth = ((val_rgb, val_depth) if n_val
                              else (frames_rgb[train_idx], frames_depth[train_idx]))
    model.scale = fit_scale(model, scale_rgb, scale_depth, device=device)
    window = max(1, steps // 10)
    report: dict[str, Any] = {
        "variant": model.variant, "init_weights": init_weights, "seed": seed, "steps": steps,
        "batch": batch, "lr": lr, "lr_schedule": lr_schedule, "augment": augment,
        "band_weight": band_weight, "band_rows": band_rows,
        "n_train": int(len(train_idx)), "n_val": int(n_val),
        "frame_size": [int(h), int(w)], "input_size": [model.height, model.width],
        "min_depth": min_depth, "max_depth": max_depth,
        "train_s": train_s, "steps_per_s": steps / train_s,
        "loss_first": float(np.mean(losses[:window])),
        "loss_last": float(np.mean(losses[-window:])),
        "loss_curve": [float(v) for v in losses[::max(1, steps // 100)]],
        "scale": model.scale, "parameters": model.describe()["parameters"],
    }
    if n_val:
        pred = predict_depth(model, val_rgb, device=device)
        report["val"] = depth_metrics(pred, val_depth, min_depth, max_depth)
    return model, report


def fit_scale(model: DepthNet, rgb: np.ndarray, depth: np.ndarray, *, batch_size: int = 16,
              device: torch.device | str = "cpu") -> float:
    """Metric scale: median over all valid pixels of true / predicted depth.

    Args:
        rgb: uint8 (N, H, W, 3) held-out frames; depth: (N, H, W) true z-depth, metres.
        Valid pixels: finite true depth inside [model.min_depth, model.max_depth].

    Returns:
        the factor s with ``z_m = s * disp_to_depth(disp)[1]``; ``model`` is not changed.
    """
    _check_dataset(rgb, depth)
    pred = predict_depth(model, rgb, metric=False, batch_size=batch_size, device=device)
    gt = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(gt) & (gt >= model.min_depth) & (gt <= model.max_depth)
    if not valid.any():
        raise ValueError(f"no true depth inside [{model.min_depth}, {model.max_depth}] m "
                         "to fit the scale on")
    return float(np.median(gt[valid] / pred[valid]))


def evaluate_depth(model: DepthNet, rgb: np.ndarray, depth: np.ndarray, hfov_deg: float,
                   n_beams: int, range_min: float = 0.12, range_max: float = 3.5, *,
                   band: int = 1, columns_per_beam: int = 1,
                   true_ranges: np.ndarray | None = None,
                   median_scaling: bool = False, batch_size: int = 16,
                   device: torch.device | str = "cpu") -> dict[str, Any]:
    """Image and pseudo-laser error of ``model`` on held-out frames.

    Args:
        rgb: uint8 (N, H, W, 3); depth: (N, H, W) true z-depth in metres.
        hfov_deg, n_beams, range_min, range_max, band, columns_per_beam: the
            pseudo-laser's geometry
            (:class:`depth_service.pseudo_laser.PseudoLaser`).
        true_ranges: (N, n_beams) true laser ranges on the same rays, metres; by default
            they come from ``depth`` through :func:`protocol.camera.depth_to_ranges`
            (non-finite depth = no return = ``range_max``).
        median_scaling: image metrics with monodepth2's per-image median scaling
            (otherwise the model's metric ``scale`` is used as is).

    Returns:
        {"n_frames", "laser": :func:`range_metrics`, "image": :func:`depth_metrics`}
        with the image metrics on gt in (model.min_depth, model.max_depth).
    """
    _check_dataset(rgb, depth)
    pred = predict_depth(model, rgb, batch_size=batch_size, device=device)
    # the same rays and clipping as PseudoLaser (it cuts the band out before inverting)
    pred_ranges = depth_to_ranges(pred, n_beams, hfov_deg, range_min, range_max, band,
                                  columns_per_beam)
    if true_ranges is None:  # a pixel without a finite depth is a beam without a return
        no_return = np.where(np.isfinite(depth), depth, np.inf)
        true_ranges = depth_to_ranges(no_return, n_beams, hfov_deg, range_min, range_max, band,
                                      columns_per_beam)
    true_ranges = np.clip(np.asarray(true_ranges, dtype=np.float32), range_min, range_max)
    if true_ranges.shape != pred_ranges.shape:
        raise ValueError(f"true_ranges must be (N, n_beams) = {pred_ranges.shape}, got "
                         f"{true_ranges.shape}")
    return {"n_frames": int(len(rgb)),
            "laser": range_metrics(pred_ranges, true_ranges),
            "image": depth_metrics(pred, depth, model.min_depth, model.max_depth,
                                   median_scaling=median_scaling)}
