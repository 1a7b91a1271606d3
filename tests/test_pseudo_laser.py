"""Pseudo-laser: camera frames -> metric ranges along the beams, against known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from depth_service import PseudoLaser, build_depth_net, predict_depth
from depth_service.model import DepthNet
from depth_service.train import evaluate_depth, fit_scale
from protocol.camera import beam_angles, beam_columns, depth_to_ranges

torch.set_num_threads(2)

HFOV, N_BEAMS, R_MIN, R_MAX = 80.0, 10, 0.12, 3.5


def wall_model(z_raw: float, scale: float = 1.0, **size: int) -> DepthNet:
    """A network whose disparity is the same everywhere: a fronto-parallel wall at
    ``disp_to_depth`` depth ``z_raw`` (the scale-0 head sees zero weights)."""
    model = build_depth_net("small", scale=scale, **size).eval()
    disp = (1.0 / z_raw - 1.0 / model.max_depth) / (1.0 / model.min_depth - 1.0 / model.max_depth)
    head = model.decoder.dispconv(0).conv
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(math.log(disp / (1.0 - disp)))
    return model


def frames(b: int, h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (b, h, w, 3), dtype=np.uint8)


def column_angles(n: int, width: int, hfov_deg: float) -> np.ndarray:
    """Beam angles from first principles: n columns evenly from the right-most to the
    left-most pixel centre, pinhole focal length (W / 2) / tan(hfov / 2)."""
    cols = np.round(np.linspace(width - 1, 0, n))
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.arctan(((width - 1) / 2 - cols) / f)


@pytest.mark.parametrize("h, w", [(96, 128), (60, 80)])  # native and resized frames
def test_flat_wall_ranges_are_z_over_cos(h: int, w: int) -> None:
    laser = PseudoLaser(wall_model(2.0), HFOV, N_BEAMS, R_MIN, R_MAX)
    ranges = laser(frames(3, h, w))
    expected = 2.0 / np.cos(column_angles(N_BEAMS, w, HFOV))
    assert ranges.shape == (3, N_BEAMS) and ranges.dtype == np.float32
    np.testing.assert_allclose(ranges, np.broadcast_to(expected, (3, N_BEAMS)), rtol=1e-4)
    assert ranges[0, 0] > ranges[0, N_BEAMS // 2 - 1]  # the edges see the wall farther away
    single = laser(frames(1, h, w)[0])
    assert single.shape == (N_BEAMS,)
    np.testing.assert_allclose(single, expected, rtol=1e-4)


def test_scale_makes_the_depth_metric_and_ranges_clip() -> None:
    scaled = PseudoLaser(wall_model(1.0, scale=2.0), HFOV, N_BEAMS, R_MIN, R_MAX)
    np.testing.assert_allclose(scaled(frames(1)[0]),
                               2.0 / np.cos(column_angles(N_BEAMS, 128, HFOV)), rtol=1e-4)
    far = PseudoLaser(wall_model(3.0), HFOV, N_BEAMS, R_MIN, R_MAX)(frames(1)[0])
    assert far.max() == pytest.approx(R_MAX)  # 3 m / cos(39.8 deg) = 3.9 m > 3.5 m
    assert far[N_BEAMS // 2] == pytest.approx(3.0 / math.cos(column_angles(N_BEAMS, 128, HFOV)[5]),
                                              rel=1e-4)
    near = PseudoLaser(wall_model(0.11), HFOV, N_BEAMS, 0.3, R_MAX)(frames(1)[0])
    np.testing.assert_allclose(near[3:7], 0.3)  # the central beams are clipped to range_min


@pytest.mark.parametrize("band", [1, 5])
def test_service_path_matches_the_full_depth_map(band: int) -> None:
    """PseudoLaser cuts the band out before inverting; the result equals the protocol's
    depth_to_ranges on the whole predicted depth map (one geometry, two code paths)."""
    model = build_depth_net("small", scale=3.0).eval()
    rgb = frames(4, 72, 100, seed=1)
    laser = PseudoLaser(model, HFOV, N_BEAMS, R_MIN, 50.0, band=band)
    full = depth_to_ranges(predict_depth(model, rgb), N_BEAMS, HFOV, R_MIN, 50.0, band=band)
    np.testing.assert_allclose(laser(rgb), full, rtol=1e-5)
    ranges, disp_row = laser.infer(rgb)
    assert disp_row.shape == (4, 100) and ((disp_row > 0) & (disp_row < 1)).all()


def test_disparity_row_of_a_wall() -> None:
    model = wall_model(2.0)
    _, disp_row = PseudoLaser(model, HFOV, N_BEAMS, R_MIN, R_MAX).infer(frames(1)[0])
    expected = (0.5 - 0.01) / (10.0 - 0.01)  # disp_to_depth inverted for 2 m
    np.testing.assert_allclose(disp_row, expected, rtol=1e-5)


def test_bad_frames_are_rejected() -> None:
    laser = PseudoLaser(wall_model(2.0), HFOV, N_BEAMS, R_MIN, R_MAX, band=5)
    with pytest.raises(ValueError, match="uint8"):
        laser(frames(1).astype(np.float32))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        laser(frames(1)[..., :2])
    with pytest.raises(ValueError, match="band 5 exceeds the frame height 4"):
        laser(frames(1, 4, 64))
    with pytest.raises(ValueError, match="n_beams"):
        PseudoLaser(wall_model(2.0), HFOV, 0, R_MIN, R_MAX)


# --- protocol.camera geometry used by the pseudo-laser -----------------------------------

def test_protocol_angles_match_first_principles() -> None:
    np.testing.assert_allclose(beam_angles(N_BEAMS, 128, HFOV), column_angles(N_BEAMS, 128, HFOV))
    angles = beam_angles(N_BEAMS, 128, HFOV)
    assert angles[0] < 0 < angles[-1]  # right to left
    assert math.degrees(angles[-1]) == pytest.approx(40.0, abs=0.5)  # half the FOV


def test_side_wall_gives_one_over_sin() -> None:
    """A wall parallel to the optical axis, 1 m to the left: a beam at angle a > 0 hits
    it at range 1 / sin(a), where the z-depth is 1 / tan(a); the right half sees nothing."""
    h, w = 9, 128
    f = (w / 2) / math.tan(math.radians(HFOV) / 2)
    col_angle = np.arctan(((w - 1) / 2 - np.arange(w)) / f)
    z = np.where(col_angle > 0, 1.0 / np.tan(np.maximum(col_angle, 1e-9)), np.inf)
    depth = np.broadcast_to(z, (h, w)).astype(np.float32)
    ranges = depth_to_ranges(depth, N_BEAMS, HFOV, R_MIN, 10.0)
    a = column_angles(N_BEAMS, w, HFOV)
    np.testing.assert_allclose(ranges[a > 0], np.minimum(1.0 / np.sin(a[a > 0]), 10.0), rtol=1e-5)
    np.testing.assert_allclose(ranges[a < 0], 10.0)


def test_band_sees_a_thin_obstacle_the_middle_row_misses() -> None:
    depth = np.full((2, 48, 64), 3.0, np.float32)
    depth[:, 25, :] = 0.8  # a thin bar one row below the middle row (24)
    middle = depth_to_ranges(depth, N_BEAMS, HFOV, R_MIN, R_MAX, band=1)
    banded = depth_to_ranges(depth, N_BEAMS, HFOV, R_MIN, R_MAX, band=3)
    cos = np.cos(column_angles(N_BEAMS, 64, HFOV))
    np.testing.assert_allclose(middle, np.minimum(3.0 / cos, R_MAX)[None].repeat(2, 0), rtol=1e-5)
    np.testing.assert_allclose(banded, (0.8 / cos)[None].repeat(2, 0), rtol=1e-5)


def test_sector_columns_see_a_thin_obstacle_between_beam_columns() -> None:
    """columns_per_beam: each range is the minimum over its sector's columns, in
    depth_to_ranges and in the service's PseudoLaser path alike."""
    depth = np.full((48, 64), 3.0, np.float32)
    cols = beam_columns(N_BEAMS, 64)
    gap = (int(cols[4]) + int(cols[5])) // 2  # between the two middle beam columns
    depth[:, gap - 1:gap + 2] = 0.8  # 3 columns wide: 5 columns per 7 leave 2-column gaps
    single = depth_to_ranges(depth, N_BEAMS, HFOV, R_MIN, R_MAX)
    sector = depth_to_ranges(depth, N_BEAMS, HFOV, R_MIN, R_MAX, columns_per_beam=5)
    assert single.min() > 2.9 and sector.shape == (N_BEAMS,)
    assert sector[4:6].min() < 0.85 and np.all(sector <= single + 1e-6)
    model = wall_model(3.0)
    laser = PseudoLaser(model, HFOV, N_BEAMS, R_MIN, R_MAX, columns_per_beam=5)
    assert laser.columns_per_beam == 5
    assert laser(np.zeros((48, 64, 3), np.uint8)).shape == (N_BEAMS,)


# --- scale fit and evaluation ----------------------------------------------------------------

def test_fit_scale_and_evaluate_on_a_wall() -> None:
    model = wall_model(1.0)
    rgb = frames(3)
    true_depth = np.full((3, 96, 128), 1.5, np.float32)
    true_depth[:, :10] = np.inf  # no return at the top: ignored
    assert fit_scale(model, rgb, true_depth) == pytest.approx(1.5, rel=1e-4)

    cos = np.cos(column_angles(N_BEAMS, 128, HFOV))
    result = evaluate_depth(model, rgb, true_depth, HFOV, N_BEAMS, R_MIN, R_MAX)
    assert result["n_frames"] == 3
    assert result["laser"]["mae_m"] == pytest.approx(float(np.mean(0.5 / cos)), rel=1e-4)
    assert result["laser"]["abs_rel"] == pytest.approx(1 / 3, rel=1e-4)
    assert result["laser"]["frac_within_10pct"] == 0.0
    assert result["image"]["abs_rel"] == pytest.approx(1 / 3, rel=1e-4)
    assert result["image"]["a1"] == 0.0 and result["image"]["a2"] == 1.0

    model.scale = 1.5
    fitted = evaluate_depth(model, rgb, true_depth, HFOV, N_BEAMS, R_MIN, R_MAX)
    assert fitted["laser"]["mae_m"] == pytest.approx(0.0, abs=1e-4)
    assert fitted["laser"]["frac_within_10pct"] == 1.0
    assert fitted["image"]["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    assert fitted["image"]["a1"] == 1.0

    no_return = true_depth.copy()
    no_return[:, 48] = np.nan  # the middle row sees nothing: the laser reads range_max
    missed = evaluate_depth(model, rgb, no_return, HFOV, N_BEAMS, R_MIN, R_MAX)
    assert missed["laser"]["mae_m"] == pytest.approx(float(np.mean(R_MAX - 1.5 / cos)), rel=1e-4)
    assert missed["image"]["abs_rel"] == pytest.approx(0.0, abs=1e-5)  # NaN pixels dropped

    laser_truth = np.full((3, N_BEAMS), 1.5 / cos, np.float32)
    given = evaluate_depth(model, rgb, true_depth, HFOV, N_BEAMS, true_ranges=laser_truth)
    assert given["laser"]["mae_m"] == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(ValueError, match="true_ranges must be"):
        evaluate_depth(model, rgb, true_depth, HFOV, N_BEAMS, true_ranges=laser_truth[:, :3])
