"""Camera frames -> n pseudo-laser ranges (the paper's observation, in metres).

Pipeline per batch: resize the uint8 frames to the network's input size, one forward
pass in ``torch.inference_mode``, resize the disparity back to the camera's resolution
(so the beams are exactly the camera rays of :mod:`protocol.camera`, the same rays the
simulator's laser / oracle uses), ``z = scale * disp_to_depth(disp)``, then
:func:`protocol.camera.depth_to_ranges` turns z-depth into ranges along each beam
(``z / cos(angle)``, ordered right to left, clipped to the laser's limits).

Row sampling: ``band=1`` (default) samples the middle row ``j = H / 2`` as the paper
does, which keeps the pseudo-laser comparable with the paper and with a laser mounted
at camera height. ``band > 1`` takes the minimum range over ``band`` rows around it:
use it when obstacles are thin or low / high enough to slip between rows, or when the
predicted depth is noisy along edges; it errs towards shorter ranges (safe for
collision avoidance) at the cost of reporting the nearest of the rows rather than the
plane of the laser.
"""

from __future__ import annotations

import numpy as np
import torch

from depth_service.model import DepthNet, resize_disparity, rgb_to_input
from protocol.camera import depth_to_ranges, middle_rows
from deploy.runtime.config import RunConfig


class PseudoLaser:
    """A depth network plus camera geometry that maps RGB frames to ranges.

    Args:
        model: the depth network (moved to ``device``, set to eval mode).
        hfov_deg: horizontal field of view of the camera, degrees.
        n_beams: number of ranges per frame.
        range_min, range_max: clip limits in metres (the laser's).
        band: rows around the middle row; the minimum range over them is taken.
        columns_per_beam: columns across each beam's sector; the minimum is taken
            (``camera.columns_per_beam``, :func:`protocol.camera.sector_columns`).
        device: torch device of the forward pass.
    """

    def __init__(self, model: DepthNet, hfov_deg: float, n_beams: int, range_min: float,
                 range_max: float, band: int = 1, device: torch.device | str = "cpu",
                 columns_per_beam: int = 1) -> None:
        if n_beams < 1:
            raise ValueError(f"n_beams must be >= 1, got {n_beams}")
        if not 0 <= range_min < range_max:
            raise ValueError(f"need 0 <= range_min < range_max, got {range_min}, {range_max}")
        if band < 1:
            raise ValueError(f"band must be >= 1, got {band}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.hfov_deg, self.n_beams, self.band = float(hfov_deg), int(n_beams), int(band)
        self.range_min, self.range_max = float(range_min), float(range_max)
        self.columns_per_beam = int(columns_per_beam)

    @classmethod
    def from_config(cls, model: DepthNet, cfg: RunConfig) -> PseudoLaser:
        """The pseudo-laser a run's config describes: its camera (``[env]``) and its
        depth row band and device (``[depth]``)."""
        e, d = cfg, cfg.depth
        return cls(model, e.camera.hfov_deg, e.env.n_beams, e.laser.range_min_m, e.laser.range_max_m,
                   band=d.row_band, device=d.device, columns_per_beam=e.camera.columns_per_beam)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 frames (B, H, W, 3) or one (H, W, 3) -> float32 ranges (B, n) or (n,)."""
        return self.infer(rgb)[0]

    def infer(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ranges and the disparity row they come from.

        Returns:
            ranges: float32 (B, n) metres (or (n,) for one frame), right to left;
            disp_row: float32 (B, W) (or (W,)) sigmoid disparity of the sampled band
                (its maximum over the band's rows, i.e. the nearest), camera columns
                left to right.
        """
        frames = np.asarray(rgb)
        single = frames.ndim == 3
        if single:
            frames = frames[None]
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError("rgb must be uint8 of shape (H, W, 3) or (B, H, W, 3), got "
                             f"{frames.dtype} {np.asarray(rgb).shape}")
        _, h, w, _ = frames.shape
        if self.band > h:
            raise ValueError(f"band {self.band} exceeds the frame height {h}")
        m = self.model
        with torch.inference_mode():
            disp = m(rgb_to_input(frames, m.height, m.width, self.device))
            # back to camera resolution, then only the sampled rows leave the device
            disp = resize_disparity(disp, h, w)[:, 0, middle_rows(h, self.band)]
            z = m.metric_depth(disp).cpu().numpy()
            disp_row = disp.amax(dim=1).cpu().numpy().astype(np.float32)
        # the band is already cut out: sample all of its rows
        ranges = depth_to_ranges(z, self.n_beams, self.hfov_deg, self.range_min,
                                 self.range_max, band=self.band,
                                 columns_per_beam=self.columns_per_beam)
        return (ranges[0], disp_row[0]) if single else (ranges, disp_row)
