"""Pinhole-camera geometry shared by the simulator's oracle pseudo-laser and the depth
service: which image columns the n pseudo-laser beams sample, at which angles, and
how a z-depth (distance along the optical axis) becomes a range along each beam.

Conventions (robot / camera frame, as in ROS REP 103):
- a beam angle is measured from the optical axis (straight ahead), counter-clockwise
  positive, so +angle looks left; beams are ordered from right (negative angle) to left,
  like a laser scan from ``angle_min`` to ``angle_max``;
- image column 0 is the left edge of the image, so columns run left to right and the
  beam order (right to left) visits columns from ``W - 1`` down to 0;
- ranges are horizontal distances in the plane of the camera, comparable with a laser
  mounted at the same height: ``range = z / cos(angle)``.
"""

from __future__ import annotations

import math

import numpy as np


def focal_px(width: int, hfov_deg: float) -> float:
    """Focal length in pixels for an image ``width`` pixels wide with horizontal FOV."""
    return (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def beam_columns(n: int, width: int) -> np.ndarray:
    """Image columns (int64, shape (n,)) sampled by n beams, ordered right to left,
    evenly spread from the right-most to the left-most pixel centre."""
    if n < 1 or width < 1:
        raise ValueError(f"need n >= 1 and width >= 1, got n={n}, width={width}")
    if n == 1:
        return np.array([width // 2], dtype=np.int64)
    return np.round(np.linspace(width - 1, 0, n)).astype(np.int64)


def column_angles(columns: np.ndarray, width: int, hfov_deg: float) -> np.ndarray:
    """Angles (rad, float64, same shape) of the rays through image ``columns``."""
    cx = (width - 1) / 2.0
    return np.arctan((cx - np.asarray(columns, dtype=np.float64)) / focal_px(width, hfov_deg))


def beam_angles(n: int, width: int, hfov_deg: float) -> np.ndarray:
    """Angles (rad, float64, shape (n,)) of the beams through :func:`beam_columns`."""
    return column_angles(beam_columns(n, width), width, hfov_deg)


def sector_columns(n: int, width: int, columns_per_beam: int = 1) -> np.ndarray:
    """Columns (int64, shape (n, k)) each beam takes its minimum range over: k columns
    spread evenly across the beam's sector (half the spacing to either neighbour, inside
    the image), like the laser's ``rays_per_beam``; k = 1: :func:`beam_columns`.
    A thin obstacle (a door jamb's end) between two beam columns is then seen."""
    if columns_per_beam < 1:
        raise ValueError(f"columns_per_beam must be >= 1, got {columns_per_beam}")
    cols = beam_columns(n, width)
    if columns_per_beam == 1 or n < 2:
        return cols[:, None]
    half = abs(float(cols[0] - cols[1])) / 2.0
    offsets = np.linspace(-half, half, columns_per_beam)
    return np.clip(np.round(cols[:, None] + offsets[None, :]), 0, width - 1).astype(np.int64)


def middle_rows(height: int, band: int = 1) -> slice:
    """Rows around the middle row ``j = h / 2`` (the paper's choice), ``band`` rows tall."""
    if band < 1 or band > height:
        raise ValueError(f"band must be in 1..{height}, got {band}")
    start = min(max(height // 2 - band // 2, 0), height - band)
    return slice(start, start + band)


def depth_to_ranges(depth: np.ndarray, n: int, hfov_deg: float, range_min: float,
                    range_max: float, band: int = 1, columns_per_beam: int = 1) -> np.ndarray:
    """Pseudo-laser ranges from a metric z-depth image.

    Args:
        depth: (H, W) or (B, H, W) z-depth in metres (distance along the optical axis).
        n: number of beams.
        hfov_deg: horizontal field of view of the camera, degrees.
        range_min, range_max: clip limits in metres (like a laser's).
        band: rows around the middle row; the minimum over them is taken (robust to a
            thin obstacle edge or one bad row). ``band=1`` samples the middle row only.
        columns_per_beam: each range is the minimum over this many columns across the
            beam's sector (:func:`sector_columns`); 1 samples the beam's column only.

    Returns:
        float32 ranges, shape (n,) or (B, n), ordered right to left (see module doc).
    """
    d = np.asarray(depth, dtype=np.float32)
    squeeze = d.ndim == 2
    if squeeze:
        d = d[None]
    if d.ndim != 3:
        raise ValueError(f"depth must be (H, W) or (B, H, W), got shape {depth.shape}")
    _, h, w = d.shape
    cols = sector_columns(n, w, columns_per_beam).reshape(-1)
    z = d[:, middle_rows(h, band)][:, :, cols].min(axis=1)
    ranges = z / np.cos(column_angles(cols, w, hfov_deg)).astype(np.float32)
    ranges = ranges.reshape(len(d), n, -1).min(axis=2)
    ranges = np.clip(ranges, range_min, range_max).astype(np.float32)
    return ranges[0] if squeeze else ranges
