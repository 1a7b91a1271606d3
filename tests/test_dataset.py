"""Depth datasets rendered in real PyBullet worlds: shapes, collision-free poses, ground
truth consistent with the simulator, determinism, random layouts, save / load."""

from __future__ import annotations

import numpy as np
import pytest

from actors.dataset import (EVAL_WORLDS, NEAR_CLEARANCE_M, dataset_meta, load_dataset,
                            random_scenario, render_depth_dataset, sample_poses, save_dataset,
                            training_worlds)
from actors.scenario import START_CLEARANCE_M, Scenario
from actors.scenario_reader import load_scenario
from actors.sim import NavWorld
from protocol.camera import depth_to_ranges
from deploy.runtime.config import RunConfig, load_config

CFG = RunConfig()


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    return render_depth_dataset(["env2", "eval1"], 24, CFG, seed=7, progress=False)


def test_arrays_have_the_documented_shapes(data):
    e = CFG
    n, h, w = 24, e.camera.height, e.camera.width
    assert data["rgb"].shape == (n, h, w, 3) and data["rgb"].dtype == np.uint8
    assert data["depth"].shape == (n, h, w) and data["depth"].dtype == np.float32
    assert data["laser"].shape == (n, e.env.n_beams) and data["laser"].dtype == np.float32
    assert data["pose"].shape == (n, 3) and data["world"].shape == (n,)
    assert list(data["world_names"]) == ["env2", "eval1"]
    assert np.bincount(data["world"]).tolist() == [12, 12]
    assert dataset_meta(data)["camera_width"] == w
    assert ((data["laser"] >= e.laser.range_min_m) & (data["laser"] <= e.laser.range_max_m)).all()
    assert data["rgb"].std(axis=(1, 2, 3)).min() > 1.0  # real pictures, not blank


def test_poses_are_collision_free_and_the_truth_matches_the_simulator(data):
    for k, name in enumerate(data["world_names"]):
        scn = load_scenario(str(name))
        poses = data["pose"][data["world"] == k]
        assert (scn.clearance(poses[:, :2]) >= START_CLEARANCE_M - 1e-6).all()
        hx, hy = scn.half_extent
        assert (np.abs(poses[:, 0]) <= hx).all() and (np.abs(poses[:, 1]) <= hy).all()
    e = CFG
    i = int(np.flatnonzero(data["world"] == 1)[3])
    with NavWorld(load_scenario("eval1"), e) as world:
        x, y, yaw = (float(v) for v in data["pose"][i])
        assert data["laser"][i] == pytest.approx(world.camera_beam_ranges(x, y, yaw), abs=1e-5)
        _, depth = world.render_camera(x, y, yaw)
    finite = np.isfinite(data["depth"][i])
    assert data["depth"][i][finite] == pytest.approx(depth[finite], abs=1e-5)
    # the middle row always hits a wall or an obstacle inside the closed worlds
    assert np.isfinite(data["depth"][:, e.camera.height // 2]).all()
    oracle = depth_to_ranges(data["depth"], e.env.n_beams, e.camera.hfov_deg, e.laser.range_min_m,
                             e.laser.range_max_m)
    assert np.median(np.abs(oracle - data["laser"]) / data["laser"]) < 0.02


def test_no_surface_is_infinite_depth(data):
    sky = ~np.isfinite(data["depth"])
    assert sky.any()  # walls are low: the background shows above them
    assert (np.isinf(data["depth"][sky])).all() and not np.isnan(data["depth"]).any()
    assert not sky[:, -10:].any()  # the floor fills the bottom rows


def test_rendering_is_deterministic_and_the_seed_matters():
    a = render_depth_dataset(["env1"], 4, CFG, seed=3, progress=False)
    b = render_depth_dataset(["env1"], 4, CFG, seed=3, progress=False)
    c = render_depth_dataset(["env1"], 4, CFG, seed=4, progress=False)
    assert all(np.array_equal(a[k], b[k]) for k in ("rgb", "depth", "laser", "pose"))
    assert not np.array_equal(a["pose"], c["pose"])


def test_randomisation_changes_the_look_not_the_geometry():
    plain = render_depth_dataset(["env2"], 6, CFG, seed=5, randomise=False, progress=False)
    varied = render_depth_dataset(["env2"], 6, CFG, seed=5, randomise=True, progress=False)
    assert np.array_equal(plain["pose"], varied["pose"])
    assert np.array_equal(plain["depth"], varied["depth"])
    assert not np.array_equal(plain["rgb"], varied["rgb"])


def test_near_poses_face_a_close_surface():
    scn = load_scenario("env2")
    rng = np.random.default_rng(0)
    poses = sample_poses(scn, 200, rng, near_fraction=0.5)
    c = scn.clearance(poses[:, :2])
    assert (c >= START_CLEARANCE_M).all()
    assert (c[:100] <= NEAR_CLEARANCE_M).all()
    with NavWorld(scn, CFG) as world:
        ahead = np.array([world.camera_beam_ranges(*p)[4:6].mean() for p in poses[:20]])
    assert np.median(ahead) < 1.5  # looking at the surface it stands by


def test_random_layouts_are_valid_training_worlds():
    rng = np.random.default_rng(1)
    layouts = [random_scenario(rng, f"r{i}") for i in range(8)]
    for scn in layouts:
        assert isinstance(scn, Scenario) and scn.goal_region is not None
        assert scn.clearance(np.array([[scn.start.x, scn.start.y]]))[0] >= 0.5 - 1e-6
    assert len({s.arena_size for s in layouts}) == 8
    assert sum(len(s.boxes) + len(s.cylinders) for s in layouts) > 8 * 4 + 8 * 2
    worlds = training_worlds(3, seed=0)
    assert worlds[:2] == ["env1", "env2"] and len(worlds) == 5
    assert not set(EVAL_WORLDS) & {w for w in worlds if isinstance(w, str)}
    d = render_depth_dataset(worlds[2:], 6, CFG, seed=0, progress=False)
    assert list(d["world_names"]) == ["random-0", "random-1", "random-2"]


def test_save_and_load_round_trip(data, tmp_path):
    path = save_dataset(tmp_path / "d.npz", data)
    back = load_dataset(path, CFG)
    for key, value in data.items():
        assert np.array_equal(back[key], value), key
    other = load_config(None, ["camera.width=160"])
    with pytest.raises(ValueError, match="camera_width"):
        load_dataset(path, other)
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "missing.npz")
    np.savez(tmp_path / "bad.npz", rgb=data["rgb"])
    with pytest.raises(ValueError, match="not a depth dataset"):
        load_dataset(tmp_path / "bad.npz")
