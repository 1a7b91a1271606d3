"""Supervised depth loss (training on simulator ground truth) and monodepth2's metrics.

Loss (:func:`supervised_depth_loss`), on the valid pixels only (finite ground truth in
[min_depth, max_depth]; simulator background beyond the far plane and holes drop out):

- scale-invariant log loss (Eigen et al., NIPS 2014, eq. 4):
  ``mean(g**2) - lam * mean(g)**2`` with ``g = log(pred) - log(gt)`` and ``lam = 0.5``,
  which weights every pixel's *relative* error equally and forgives half of a global
  scale error, so the structure of the scene is learnt first;
- L1 on inverse depth: ``mean(|1 / pred - 1 / gt|)`` in 1/m, which pins the absolute
  scale and, like a disparity loss, weighs near obstacles (what the robot hits) most.

``loss = si_weight * si + l1_weight * l1_inv``; both default to 1.

Metrics (:func:`depth_metrics`): monodepth2's ``compute_errors`` (abs_rel, sq_rel, rmse,
rmse_log, a1/a2/a3 = fraction with max(gt/pred, pred/gt) < 1.25, 1.25**2, 1.25**3),
computed per image on gt in (min_depth, max_depth), predictions clipped to
[min_depth, max_depth], then averaged over images, as ``evaluate_depth.py`` does.
"""

from __future__ import annotations

import numpy as np
import torch

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def valid_depth_mask(gt: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Pixels with finite ground truth in [min_depth, max_depth] (bool, same shape)."""
    return torch.isfinite(gt) & (gt >= min_depth) & (gt <= max_depth)


def supervised_depth_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, *,
                          si_lambda: float = 0.5, si_weight: float = 1.0,
                          l1_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Scale-invariant log loss + L1 on inverse depth over ``mask``.

    Args:
        pred: predicted depth, metres, > 0, shape (B, 1, H, W) (or any, like ``gt``).
        gt: ground-truth depth, metres, same shape.
        mask: bool, same shape; True where ``gt`` is valid (:func:`valid_depth_mask`).

    Returns:
        (scalar loss with gradient, {"si": ..., "l1_inv": ...} as floats). A batch with
        no valid pixel gives a zero loss that still backpropagates.
    """
    if pred.shape != gt.shape or mask.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)}, gt {tuple(gt.shape)} and mask "
                         f"{tuple(mask.shape)} must have the same shape")
    if not bool(mask.any()):
        zero = pred.sum() * 0.0
        return zero, {"si": 0.0, "l1_inv": 0.0}
    p, g = pred[mask], gt[mask]
    log_diff = torch.log(p) - torch.log(g)
    si = (log_diff ** 2).mean() - si_lambda * log_diff.mean() ** 2
    l1_inv = (1.0 / p - 1.0 / g).abs().mean()
    loss = si_weight * si + l1_weight * l1_inv
    return loss, {"si": float(si.detach()), "l1_inv": float(l1_inv.detach())}


def _errors(gt: np.ndarray, pred: np.ndarray) -> list[float]:
    thresh = np.maximum(gt / pred, pred / gt)
    return [float(np.mean(np.abs(gt - pred) / gt)),
            float(np.mean((gt - pred) ** 2 / gt)),
            float(np.sqrt(np.mean((gt - pred) ** 2))),
            float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
            float(np.mean(thresh < 1.25)),
            float(np.mean(thresh < 1.25 ** 2)),
            float(np.mean(thresh < 1.25 ** 3))]


def depth_metrics(pred: np.ndarray | torch.Tensor, gt: np.ndarray | torch.Tensor,
                  min_depth: float, max_depth: float, median_scaling: bool = False
                  ) -> dict[str, float]:
    """monodepth2's standard depth metrics, averaged over images.

    Args:
        pred, gt: depth in metres, shape (H, W) or (B, H, W) (a channel axis of 1 is
            squeezed), same shape.
        min_depth, max_depth: gt outside (min, max) is ignored; pred is clipped to it.
        median_scaling: rescale each image's prediction by median(gt) / median(pred)
            first (monodepth2's protocol for scale-ambiguous mono models).

    Returns:
        dict with :data:`METRIC_NAMES`, ``n_images`` (images with a valid pixel) and,
        when ``median_scaling``, ``median_ratio`` (median of the per-image ratios).
    """
    p = _as_images(pred, "pred")
    g = _as_images(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred shape {p.shape} != gt shape {g.shape}")
    errors, ratios = [], []
    for pi, gi in zip(p, g):
        mask = np.isfinite(gi) & (gi > min_depth) & (gi < max_depth)
        if not mask.any():
            continue
        gv, pv = gi[mask], pi[mask].copy()
        if median_scaling:
            ratio = float(np.median(gv) / np.median(pv))
            ratios.append(ratio)
            pv *= ratio
        errors.append(_errors(gv, np.clip(pv, min_depth, max_depth)))
    if not errors:
        raise ValueError(f"no ground-truth pixel inside ({min_depth}, {max_depth}) m")
    out = dict(zip(METRIC_NAMES, np.mean(errors, axis=0).tolist()))
    out["n_images"] = len(errors)
    if median_scaling:
        out["median_ratio"] = float(np.median(ratios))
    return out


def range_metrics(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Pseudo-laser error against the true ranges on the same rays.

    Args:
        pred, true: ranges in metres (> 0), same shape, e.g. (N, n_beams), both clipped
            to the laser's limits the same way.

    Returns:
        ``mae_m`` (mean absolute error, m), ``abs_rel`` (mean |pred - true| / true),
        ``frac_within_10pct`` (fraction with |pred - true| <= 0.1 * true), ``n_ranges``.
    """
    p, t = np.asarray(pred, dtype=np.float64), np.asarray(true, dtype=np.float64)
    if p.shape != t.shape or p.size == 0:
        raise ValueError(f"pred {p.shape} and true {t.shape} ranges must match and be non-empty")
    if not (t > 0).all():
        raise ValueError("true ranges must be > 0 (clip them to the laser's range_min)")
    err = np.abs(p - t)
    return {"mae_m": float(err.mean()), "abs_rel": float((err / t).mean()),
            "frac_within_10pct": float((err <= 0.1 * t).mean()), "n_ranges": int(p.size)}


def _as_images(x: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    a = a.astype(np.float64)
    if a.ndim == 4 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise ValueError(f"{name} must be (H, W), (B, H, W) or (B, 1, H, W), got {a.shape}")
    return a
