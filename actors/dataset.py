"""Camera frames with ground truth for training and evaluating the depth network.

:func:`render_depth_dataset` renders RGB frames, their true z-depth and the true laser
ranges along the pseudo-laser's beams from random collision-free poses in a list of
worlds, with domain randomisation (colours, textures, lighting, shadows) so that a
network trained on them does not learn one world's look. ``actors.layouts.random_scenario``
builds random layouts (arena size, wall height, interior walls, boxes, cylinders) to add to the
training worlds; the evaluation worlds ``eval1`` / ``eval2`` are kept for ``zenav
depth-eval`` and never rendered for training.

Arrays (``N`` frames, camera ``H x W`` = ``camera.height x camera.width``,
``n`` = ``env.n_beams``):

=========  ==============  =======  ======================================================
key        shape           dtype    meaning
=========  ==============  =======  ======================================================
rgb        (N, H, W, 3)    uint8    camera frame, row 0 at the top
depth      (N, H, W)       float32  true z-depth, m; ``inf`` where no surface is in view
                                    (the renderer's background beyond the far plane)
laser      (N, n)          float32  true ranges along the camera beams, m, right to left,
                                    clipped to [range_min_m, range_max_m]
pose       (N, 3)          float32  robot pose (x m, y m, yaw rad) the frame was taken at
world      (N,)            int16    index into ``world_names``
=========  ==============  =======  ======================================================

plus ``world_names`` (str array) and ``meta`` (camera geometry, seed, options as JSON).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import Progress

from actors.layouts import random_scenario
from actors.scenario import START_CLEARANCE_M, Scenario
from actors.scenario_reader import load_scenario
from actors.sensors import CAMERA_FAR_M
from actors.sim import NavWorld
from deploy.runtime.config import RunConfig

TRAIN_WORLDS = ("env1", "env2")
EVAL_WORLDS = ("eval1", "eval2")
DATASET_FORMAT = "zenav-depth-dataset-1"
ARRAY_KEYS = ("rgb", "depth", "laser", "pose", "world")

# Poses: the robot's origin at least START_CLEARANCE_M from every surface (its body
# reaches 0.135 m, the camera 0.045 m ahead), so neither robot nor camera is inside an
# obstacle. NEAR_FRACTION of the frames are taken within NEAR_CLEARANCE_M of a surface,
# facing it: the close ranges where a collision is decided are rare in uniform poses.
NEAR_FRACTION = 0.3
NEAR_CLEARANCE_M = 0.7
NEAR_YAW_SPREAD_RAD = math.radians(60.0)
DEFAULT_LOOK_PROB = 0.2  # with randomise: share of frames in the world's own look
_CANDIDATES = 4096


WorldSpec = str | Path | Scenario


def _as_scenario(world: WorldSpec) -> Scenario:
    return world if isinstance(world, Scenario) else load_scenario(world)


def sample_poses(scn: Scenario, n: int, rng: np.random.Generator,
                 near_fraction: float = NEAR_FRACTION) -> np.ndarray:
    """``n`` random collision-free poses (float64 (n, 3): x m, y m, yaw rad).

    Positions are uniform over the free floor (clearance >= START_CLEARANCE_M); a
    ``near_fraction`` of them lie within NEAR_CLEARANCE_M of a surface and look towards
    it (yaw = direction of the nearest surface +- 60 degrees), the rest look anywhere.
    """
    hx, hy = scn.half_extent
    out = np.zeros((n, 3))
    n_near = int(round(near_fraction * n))
    filled = 0
    for _ in range(1000):
        if filled == n:
            return out
        cand = np.stack([rng.uniform(-hx, hx, _CANDIDATES), rng.uniform(-hy, hy, _CANDIDATES)], 1)
        c = scn.clearance(cand)
        ok = c >= START_CLEARANCE_M
        near = filled < n_near
        if near:
            ok &= c <= NEAR_CLEARANCE_M
        pts = cand[ok][: (n_near if near else n) - filled]
        if not len(pts):
            continue
        if near:  # look down the clearance gradient, i.e. at the nearest surface
            eps = 0.01
            gx = scn.clearance(pts + [eps, 0]) - scn.clearance(pts - [eps, 0])
            gy = scn.clearance(pts + [0, eps]) - scn.clearance(pts - [0, eps])
            yaw = np.arctan2(-gy, -gx) + rng.uniform(-NEAR_YAW_SPREAD_RAD, NEAR_YAW_SPREAD_RAD,
                                                     len(pts))
        else:
            yaw = rng.uniform(-math.pi, math.pi, len(pts))
        out[filled:filled + len(pts)] = np.column_stack([pts, np.remainder(yaw + math.pi,
                                                                           math.tau) - math.pi])
        filled += len(pts)
    raise RuntimeError(f"{scn.source}: found only {filled} of {n} poses with "
                       f"{START_CLEARANCE_M} m clearance")


def training_worlds(n_random: int, seed: int) -> list[WorldSpec]:
    """The built-in training worlds (env1, env2) plus ``n_random`` random layouts."""
    rng = np.random.default_rng([seed, 1])
    return [*TRAIN_WORLDS, *(random_scenario(rng, f"random-{i}") for i in range(n_random))]


def render_depth_dataset(worlds: Sequence[WorldSpec], n_frames: int, cfg: RunConfig,
                         seed: int, randomise: bool = True, progress: bool = True,
                         near_fraction: float = NEAR_FRACTION) -> dict[str, np.ndarray]:
    """Render ``n_frames`` frames spread evenly over ``worlds`` (see the module table).

    Args:
        worlds: built-in names, scenario files or :class:`Scenario` objects.
        n_frames: frames in total (the first worlds get one more when it does not divide).
        cfg: the run configuration; ``[env]`` gives the camera and the beams.
        seed: seeds poses and appearance; the same arguments render the same arrays.
        randomise: per frame, random colours / textures / lighting (a share
            DEFAULT_LOOK_PROB keeps the world's own look); False: the scenario's look.
        progress: show a rich progress bar.
        near_fraction: share of the poses close to and facing a surface.
    """
    if n_frames < 1 or not worlds:
        raise ValueError(f"need n_frames >= 1 and at least one world, got {n_frames}, {worlds}")
    h, w, n = cfg.camera.height, cfg.camera.width, cfg.env.n_beams
    data = {"rgb": np.zeros((n_frames, h, w, 3), np.uint8),
            "depth": np.zeros((n_frames, h, w), np.float32),
            "laser": np.zeros((n_frames, n), np.float32),
            "pose": np.zeros((n_frames, 3), np.float32),
            "world": np.zeros(n_frames, np.int16)}
    scenarios = [_as_scenario(wld) for wld in worlds]
    counts = np.full(len(scenarios), n_frames // len(scenarios))
    counts[: n_frames % len(scenarios)] += 1
    rng = np.random.default_rng(seed)
    i = 0
    with Progress(*Progress.get_default_columns(), disable=not progress) as bar:
        task = bar.add_task("render frames", total=n_frames)
        for k, (scn, count) in enumerate(zip(scenarios, counts)):
            if count == 0:
                continue
            with NavWorld(scn, cfg) as world:
                for x, y, yaw in sample_poses(scn, int(count), rng, near_fraction):
                    if randomise and rng.random() >= DEFAULT_LOOK_PROB:
                        world.randomise_appearance(rng)
                    else:
                        world.default_appearance()
                    rgb, depth = world.render_camera(x, y, yaw)
                    data["rgb"][i] = rgb
                    data["depth"][i] = np.where(depth < 0.999 * CAMERA_FAR_M, depth, np.inf)
                    data["laser"][i] = world.camera_beam_ranges(x, y, yaw)
                    data["pose"][i] = (x, y, yaw)
                    data["world"][i] = k
                    i += 1
                    bar.advance(task)
    data["world_names"] = np.array([s.name for s in scenarios])
    data["meta"] = np.array(json.dumps({
        "format": DATASET_FORMAT, "seed": seed, "randomise": randomise,
        "near_fraction": near_fraction, "camera_width": w, "camera_height": h,
        "camera_hfov_deg": cfg.camera.hfov_deg, "n_beams": n,
        "range_min_m": cfg.laser.range_min_m, "range_max_m": cfg.laser.range_max_m}))
    return data


def dataset_meta(data: dict[str, np.ndarray]) -> dict[str, Any]:
    """The ``meta`` entry of a dataset as a dict."""
    return json.loads(str(data["meta"]))


def save_dataset(path: str | Path, data: dict[str, np.ndarray]) -> Path:
    """Write a dataset as one uncompressed ``.npz`` file (fast to read back)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, **data)
    return path


def load_dataset(path: str | Path, cfg: RunConfig | None = None) -> dict[str, np.ndarray]:
    """Read a dataset of :func:`save_dataset`; with ``cfg``, check that its camera and
    beams are the run's (a dataset of another camera would train the wrong geometry)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such dataset file")
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in (*ARRAY_KEYS, "world_names", "meta") if k not in z.files]
        if missing:
            raise ValueError(f"{path}: not a depth dataset, missing {missing}")
        data = {k: z[k] for k in z.files}
    meta = dataset_meta(data)
    if meta.get("format") != DATASET_FORMAT:
        raise ValueError(f"{path}: dataset format {meta.get('format')!r}, expected {DATASET_FORMAT!r}")
    if cfg is not None:
        e = cfg
        want = {"camera_width": e.camera.width, "camera_height": e.camera.height,
                "camera_hfov_deg": e.camera.hfov_deg, "n_beams": e.env.n_beams,
                "range_min_m": e.laser.range_min_m, "range_max_m": e.laser.range_max_m}
        wrong = {k: (meta.get(k), v) for k, v in want.items() if meta.get(k) != v}
        if wrong:
            raise ValueError(f"{path}: rendered with another camera / beams than this run's "
                             f"[env] (dataset, config): {wrong}")
    return data


__all__ = ["TRAIN_WORLDS", "EVAL_WORLDS", "render_depth_dataset", "random_scenario",
           "training_worlds", "sample_poses", "save_dataset", "load_dataset", "dataset_meta"]
