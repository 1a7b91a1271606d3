"""The PyBullet world: robot kinematics, bumper, laser and camera against known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from actors.robot import CAMERA_MOUNT_M, LASER_MOUNT_M, BODY_X_M
from actors.scenario_reader import parse_scenario
from actors.sim import NavWorld
from protocol.camera import beam_angles
from deploy.runtime.config import RunConfig

WALL_X = 2.0  # inner face of the east wall of the 4 x 4 m test room


def room(**extra) -> dict:
    """An empty 4 x 4 m room (inner faces at +-2 m), start at the centre facing east."""
    return {"arena": {"size_m": [4.0, 4.0]}, "start": {"x": 0.0, "y": 0.0},
            "goal_region": {"x": [-1.5, 1.5], "y": [-1.5, 1.5]}, **extra}


@pytest.fixture(scope="module")
def world():
    cfg = RunConfig()
    with NavWorld(parse_scenario(room(), "test-room"), cfg) as w:
        yield w


@pytest.fixture(autouse=True)
def _fresh(world):
    world.default_appearance()
    world.reset(0.0, 0.0, 0.0)


def settle(world: NavWorld, steps: int = 2) -> None:
    for _ in range(steps):
        assert not world.step(0.0, 0.0)


def test_drives_straight_at_commanded_speed(world):
    for _ in range(30):  # 3 s at the Burger's top speed
        assert not world.step(0.22, 0.0)
    x, y, yaw = world.pose()
    assert 0.22 * 3 * 0.93 < x < 0.22 * 3  # short of 0.66 m only by the wheels' spin-up
    assert abs(y) < 0.01 and abs(yaw) < 0.01


def test_turns_in_place_at_commanded_rate(world):
    for _ in range(10):  # 1 s at 1 rad/s
        world.step(0.0, 1.0)
    x, y, yaw = world.pose()
    assert 0.85 < yaw < 1.0  # counter-clockwise positive, minus spin-up
    assert math.hypot(x, y) < 0.02  # pivots about the axle centre


def test_pose_is_the_robot_frame_not_the_centre_of_mass(world):
    world.reset(1.0, -0.5, math.pi / 2)
    settle(world)
    x, y, yaw = world.pose()
    assert (x, y) == pytest.approx((1.0, -0.5), abs=2e-3)
    assert yaw == pytest.approx(math.pi / 2, abs=2e-3)


def test_laser_ranges_match_a_wall_at_known_distance(world):
    world.reset(1.0, 0.0, 0.0)
    settle(world)
    ranges = world.scan()
    d = WALL_X - (1.0 + LASER_MOUNT_M[0])  # laser to the wall straight ahead
    for a, r in zip(world.laser.angles, ranges):
        along = d / math.cos(a) if math.cos(a) > 1e-6 else math.inf
        side = 2.0 / abs(math.sin(a)) if abs(math.sin(a)) > 1e-6 else math.inf
        expected = min(along, side, world.cfg.laser.range_max_m)
        assert r == pytest.approx(expected, abs=0.01), math.degrees(a)
    # beams are ordered right (negative angle) to left
    assert np.all(np.diff(world.laser.angles) > 0)
    assert world.laser.angles[0] == pytest.approx(-math.pi / 2)


def test_laser_clips_to_its_range_limits(world):
    world.reset(0.0, 0.0, 0.0)
    r = world.scan()
    assert r.dtype == np.float32 and r.shape == (10,)
    assert r.max() <= 3.5 and r.min() >= 0.12
    # a laser 0.05 m from a wall reads its minimum range, as the LDS-01 would
    close = world.laser_at(WALL_X - 0.05 - LASER_MOUNT_M[0], 0.0, 0.0)
    assert close[4] == close[5] == np.float32(0.12)


def test_laser_fixed_to_the_body_agrees_with_a_scan_from_the_pose(world):
    world.reset(0.3, -0.4, 0.7)
    settle(world)
    assert world.scan() == pytest.approx(world.laser_at(*world.pose()), abs=2e-3)


def test_laser_noise_is_gaussian_and_seeded(world):
    world.reset(1.0, 0.0, 0.0)
    settle(world)
    world.laser.noise_std = 0.02
    try:
        clean = world.laser_at(*world.pose())
        scans = np.array([world.scan(np.random.default_rng(i)) for i in range(300)])
        again = world.scan(np.random.default_rng(7))
    finally:
        world.laser.noise_std = 0.0
    inner = clean < 3.0  # not clipped at range_max
    assert np.std(scans[:, inner] - clean[inner]) == pytest.approx(0.02, rel=0.15)
    assert np.array_equal(again, scans[7])


def test_camera_depth_matches_the_same_wall(world):
    x = 1.0
    rgb, depth = world.render_camera(x, 0.0, 0.0)
    cfg = world.cfg
    assert rgb.shape == (cfg.camera.height, cfg.camera.width, 3) and rgb.dtype == np.uint8
    assert depth.shape == (cfg.camera.height, cfg.camera.width) and depth.dtype == np.float32
    z = WALL_X - (x + CAMERA_MOUNT_M[0])  # a wall facing the camera has constant z-depth
    assert depth[cfg.camera.height // 2] == pytest.approx(np.full(cfg.camera.width, z), abs=0.01)
    assert depth[-1].max() < z  # the bottom rows see the floor, closer than the wall


def test_oracle_ranges_match_rays_along_the_camera_beams(world):
    from actors.sensors import OracleDepth

    cfg = world.cfg
    oracle = OracleDepth(cfg.env.n_beams, cfg.camera.hfov_deg, cfg.laser.range_min_m, cfg.laser.range_max_m)
    for yaw in (0.0, math.radians(25.0), math.radians(-40.0)):
        rgb, depth = world.render_camera(1.0, 0.3, yaw)
        truth = world.camera_beam_ranges(1.0, 0.3, yaw)
        # the renderer's pixel centres sit a fraction of a pixel off the ideal pinhole:
        # a few mm on walls seen obliquely
        assert oracle.ranges(rgb, depth) == pytest.approx(truth, rel=0.015, abs=0.005)
    # beams span the camera's FOV, not the laser's
    a = beam_angles(cfg.env.n_beams, cfg.camera.width, cfg.camera.hfov_deg)
    assert abs(a).max() < math.radians(cfg.camera.hfov_deg / 2)


def test_render_from_a_pose_leaves_the_robot_alone(world):
    before = world.pose()
    world.render_camera(-1.0, 1.0, 2.0)
    world.camera_beam_ranges(-1.0, 1.0, 2.0)
    assert world.pose() == before


def test_bumper_fires_when_driving_into_a_wall(world):
    world.reset(WALL_X - 0.3, 0.0, 0.0)
    for k in range(40):
        if world.step(0.22, 0.0):
            break
    else:
        pytest.fail("no collision after 4 s towards a wall 0.26 m ahead")
    x, _, _ = world.pose()
    assert x + BODY_X_M[1] == pytest.approx(WALL_X, abs=0.01)  # the front plate touches
    assert 8 <= k <= 14  # 0.26 m at 0.22 m/s, after the spin-up


def test_no_collision_close_to_a_wall_or_from_the_floor(world):
    world.reset(WALL_X - BODY_X_M[1] - 0.01, 0.0, 0.0)  # 1 cm short of the wall
    for _ in range(20):
        assert not world.step(0.0, 0.0)


def test_bumper_fires_on_a_sideways_scrape(world):
    world.reset(0.0, 2.0 - 0.12, 0.0)  # left side 3 cm from the north wall
    bumped = False
    for _ in range(20):
        bumped = world.step(0.1, 1.0)  # arcs left into the wall
        if bumped:
            break
    assert bumped


def test_reset_is_deterministic_whatever_came_before():
    def run(w: NavWorld):
        w.reset(0.0, 0.0, 0.0)  # the start pose the world was built with
        poses = []
        for k in range(25):
            w.step(0.15, -math.cos(k / 3))  # turning from the first step on
            poses.append(w.pose())
        return poses

    def one_step(w: NavWorld):
        w.reset(0.0, 0.0, 0.0)
        w.step(0.15, -1.0)
        return w.pose()

    with NavWorld(parse_scenario(room(), "test-room"), RunConfig()) as w:
        assert one_step(w) == one_step(w)  # the first episode of a fresh world, too
        first = run(w)
        w.reset(WALL_X - 0.2, 0.0, 0.0)  # an episode that ends against a wall
        while not w.step(0.22, 0.0):
            pass
        w.render_camera(0.0, 0.0, 0.0)
        assert run(w) == first  # bit for bit


def test_randomised_appearance_changes_pixels_not_geometry(world):
    rgb0, depth0 = world.render_camera(0.5, 0.2, 0.4)
    world.randomise_appearance(np.random.default_rng(3))
    rgb1, depth1 = world.render_camera(0.5, 0.2, 0.4)
    assert np.abs(rgb1.astype(int) - rgb0.astype(int)).mean() > 10
    assert np.array_equal(depth0, depth1)
    world.default_appearance()
    assert np.array_equal(world.render_camera(0.5, 0.2, 0.4)[0], rgb0)


def test_two_worlds_in_one_process_are_independent(world):
    other = NavWorld(parse_scenario(room(), "other-room"), RunConfig())
    try:
        other.reset(0.0, 0.0, 0.0)
        for _ in range(10):
            other.step(0.22, 0.0)
        assert world.pose()[0] == pytest.approx(0.0, abs=1e-3)
        assert other.pose()[0] > 0.1
    finally:
        other.close()


def test_obstacles_are_built_where_the_scenario_says(world):
    scn = parse_scenario(room(cylinders=[{"center": [1.0, 0.0], "radius_m": 0.25,
                                          "height_m": 0.5}]), "cyl-room")
    with NavWorld(scn, RunConfig()) as w:
        w.reset(0.0, 0.0, 0.0)
        settle(w)
        x, y, yaw = w.pose()
        ranges = w.scan()
        ox = x + LASER_MOUNT_M[0] - 1.0  # laser relative to the cylinder's axis
        for i in (4, 5):  # the beams at -10 and +10 degrees hit the cylinder
            d = (math.cos(w.laser.angles[i]), math.sin(w.laser.angles[i]))
            b = d[0] * ox + d[1] * y
            expected = -b - math.sqrt(b * b - (ox * ox + y * y - 0.25 ** 2))
            assert ranges[i] == pytest.approx(expected, abs=0.01)


def test_sector_rays_see_a_thin_pole_between_two_beams():
    """10 beams over 180 degrees are 20 degrees apart: a 3 cm pole 1 m straight ahead
    falls between the -10 and +10 degree beams. With ``laser.rays_per_beam = 5``
    each beam is the minimum over its sector and both beams next to it see the pole."""
    from actors.sensors import sector_ray_angles

    rays = sector_ray_angles(np.radians([-90.0, 0.0, 90.0]), 3, 180.0)
    assert np.degrees(rays) == pytest.approx([-90, -90, -45, -45, 0, 45, 45, 90, 90])
    scn = parse_scenario(room(cylinders=[{"center": [1.0, 0.0], "radius_m": 0.03,
                                          "height_m": 0.5}]), "pole-room")
    seen = {}
    for k in (1, 5):
        cfg = RunConfig()
        cfg.laser.rays_per_beam = k
        with NavWorld(scn, cfg) as w:
            w.reset(0.0, 0.0, 0.0)
            settle(w)
            seen[k] = w.scan()
            assert w.laser_at(*w.pose()) == pytest.approx(seen[k], abs=2e-3)
            assert len(w.laser.ray_angles) == 10 * k
    pole = 1.0 - 0.03 - LASER_MOUNT_M[0]  # laser to the pole's near face
    assert seen[1][4] > 1.5 and seen[1][5] > 1.5  # both rays pass beside it
    assert seen[5][4] == pytest.approx(pole, abs=0.02)
    assert seen[5][5] == pytest.approx(pole, abs=0.02)
    # away from the pole a sector is no nearer than its beam by more than the walls' slant
    assert np.all(seen[5] <= seen[1] + 1e-3)


def test_camera_sector_columns_see_a_thin_pole_between_two_beam_columns():
    """The camera's 10 beam columns over 128 pixels are 14 columns apart: a 3 cm pole
    1 m straight ahead falls between the two middle ones. With
    ``camera.columns_per_beam = 5`` each beam is the minimum over its sector, in the
    rendered oracle and in the raycast alike."""
    from actors.sensors import OracleDepth
    from protocol.camera import sector_columns

    cols = sector_columns(10, 128, 5)
    assert cols.shape == (10, 5) and cols.min() == 0 and cols.max() == 127
    assert sector_columns(10, 128, 1)[:, 0].tolist() == [127, 113, 99, 85, 71, 56, 42, 28, 14, 0]
    scn = parse_scenario(room(cylinders=[{"center": [1.0 + CAMERA_MOUNT_M[0], 0.0],
                                          "radius_m": 0.03, "height_m": 0.5}]), "pole-room")
    seen = {}
    for k in (1, 5):
        cfg = RunConfig()
        cfg.camera.columns_per_beam = k
        oracle = OracleDepth(cfg.env.n_beams, cfg.camera.hfov_deg, cfg.laser.range_min_m,
                             cfg.laser.range_max_m, columns_per_beam=k)
        with NavWorld(scn, cfg) as w:
            w.reset(0.0, 0.0, 0.0)
            settle(w)
            pose = w.pose()
            seen[k] = w.camera_beam_ranges(*pose)
            rendered = oracle.ranges(*w.render_camera(*pose))
            assert rendered[4:6] == pytest.approx(seen[k][4:6], rel=0.015, abs=0.005)
    assert seen[1][4] > 1.5 and seen[1][5] > 1.5  # both beam columns pass beside it
    assert seen[5][4] < 1.05 and seen[5][5] < 1.05
    assert np.all(seen[5] <= seen[1] + 1e-3)
