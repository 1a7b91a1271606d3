"""Depth-service throughput over Zenoh against the bare model, in the same run.

Per model (the shipped-default "small" at the camera's 128 x 96, and monodepth2's
full ResNet-18 at 640 x 192 with random weights: speed does not depend on them):

- ``<model>_bare_b<k>_frames_per_s``: :class:`PseudoLaser` alone on batches of k real
  rendered frames (k = 1, 2, 4), no transport;
- ``<model>_service_<k>_actors_frames_per_s``: k actor *processes* (spawned), each
  sending the same real frames one query at a time (as an actor does) through an
  in-process Zenoh router to the :class:`DepthService` in this process, which batches
  them (``depth.max_batch`` = 8, ``max_wait_ms`` = 5);
- ``<model>_service_4_actors_unbatched_frames_per_s``: the same with max_batch = 1;
- ``*_forward_ms``: one forward pass, bare and inside the service (its mean batch), to
  tell transport gaps from a slower model (machine contention) in the overhead;
- ``ratio_service_to_bare_<k>_actors_<model>`` = service / bare at batch k (what the
  service could at best do with k one-frame-at-a-time askers; target >= 0.85, i.e.
  overhead <= 15 %), and ``ratio_batched_to_unbatched_4_actors_<model>`` (target >= 1.5).
  The keys without the ``_<model>`` suffix are the default (small) model's.

Figures are medians over ``--rounds`` rounds that interleave every measurement (so a
change of machine load hits them alike). The model runs with ``--threads`` torch threads
(depth.threads, default 1); actors and Zenoh share the rest of the machine. Prints ONE
JSON object. Usage::

    python bench/depth_service.py [--seconds 1] [--rounds 3] [--models small resnet18]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from typing import Any

import numpy as np
import torch

# Run as a script, this file's folder comes first on sys.path, and this file's name would
# shadow the depth_service package: take the folder off (spawned children inherit it).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

ACTOR_COUNTS = (1, 2, 4)
SIZES = {"small": (96, 128), "resnet18": (192, 640)}  # (H, W) of the camera frames
WARMUP_S = 0.7


def actor_process(cfg_toml: str, actor_id: int, frames: np.ndarray, commands: mp.Queue,
                  results: mp.Queue) -> None:
    """One benchmark actor: on ("run", seconds) query frames back to back after a
    warm-up and report frames/s; on None leave. Spawn target."""
    from actors.depth_client import DepthServiceClient
    from protocol.config import config_from_toml
    from protocol.session import open_session

    cfg = config_from_toml(cfg_toml)
    session = open_session(cfg, "actor")
    client = DepthServiceClient(session, cfg, actor_id)
    results.put(("ready", actor_id))
    try:
        while (command := commands.get()) is not None:
            _, seconds, start_at = command
            i, counted, t_count = 0, 0, None
            while time.time() < start_at:
                time.sleep(0.001)
            end = time.monotonic() + WARMUP_S + seconds
            while (now := time.monotonic()) < end:
                if t_count is None and now >= end - seconds:
                    t_count, counted = now, 0
                client.ranges(frames[i % len(frames)], None)
                i += 1
                counted += 1
            results.put((actor_id, counted / (time.monotonic() - t_count)))
    finally:
        session.close()


def bare_frames_per_s(laser, frames: np.ndarray, batch: int, seconds: float) -> float:
    """PseudoLaser alone on batches of ``batch`` frames: frames / wall second."""
    x = frames[np.arange(batch) % len(frames)]
    laser(x)
    calls, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds or calls < 3:
        laser(x)
        calls += 1
    return batch * calls / elapsed


def render_frames(cfg, n: int = 8) -> np.ndarray:
    from actors.dataset import render_depth_dataset

    return render_depth_dataset(["eval1", "eval2"], n, cfg, seed=0, progress=False)["rgb"]


def bench_model(name: str, seconds: float, threads: int, rounds: int) -> dict[str, Any]:
    from depth_service.model import build_depth_net
    from depth_service.pseudo_laser import PseudoLaser
    from depth_service.service import DepthService
    from protocol.config import RunConfig
    from protocol.session import free_tcp_endpoint, open_session, start_router

    h, w = SIZES[name]
    cfg = RunConfig()
    cfg.run.name = f"bench-{name}"
    cfg.env.camera_height, cfg.env.camera_width = h, w
    cfg.depth.model, cfg.depth.threads = name, threads
    cfg.zenoh.mode = "client"
    frames = render_frames(cfg)
    model = build_depth_net(name).eval()
    laser = PseudoLaser(model, cfg.env.camera_hfov_deg, cfg.env.n_beams, cfg.env.range_min_m,
                        cfg.env.range_max_m)
    # the slow model needs longer windows for the same number of batches
    window = seconds * (3.0 if name == "resnet18" else 1.0)

    endpoint = free_tcp_endpoint()
    router = start_router([endpoint])
    cfg.zenoh.connect = [endpoint]
    session = open_session(cfg, "depth")
    ctx = mp.get_context("spawn")
    results: mp.Queue = ctx.Queue()
    commands = [ctx.Queue() for _ in range(max(ACTOR_COUNTS))]
    actors = [ctx.Process(target=actor_process, args=(cfg.to_toml(), i, frames, commands[i],
                                                      results)) for i in range(len(commands))]

    def through_service(k: int, max_batch: int) -> tuple[float, float]:
        cfg.depth.max_batch = max_batch
        service = DepthService(cfg, session, model)
        try:
            start_at = time.time() + 0.3
            for q in commands[:k]:
                q.put(("run", window, start_at))
            fps = sum(results.get(timeout=120)[1] for _ in range(k))
            st = service.stats
            mean_batch = st.frames / max(st.batches, 1)
            tag = "" if max_batch > 1 else "_unbatched"
            record(f"{name}_service_{k}_actors{tag}_forward_ms",
                   1000 * st.model_s / max(st.batches, 1))
        finally:
            service.close()
        return fps, mean_batch

    samples: dict[str, list[float]] = {}

    def record(key: str, value: float) -> None:
        samples.setdefault(key, []).append(value)

    try:
        for p in actors:
            p.start()
        for _ in actors:
            results.get(timeout=120)
        for _ in range(rounds):  # interleaved, so that load changes hit every figure
            for k in ACTOR_COUNTS:
                bare = bare_frames_per_s(laser, frames, k, window)
                record(f"{name}_bare_b{k}_frames_per_s", bare)
                record(f"{name}_bare_b{k}_forward_ms", 1000 * k / bare)
                fps, mean_batch = through_service(k, 8)
                record(f"{name}_service_{k}_actors_frames_per_s", fps)
                record(f"{name}_service_{k}_actors_mean_batch", mean_batch)
            record(f"{name}_service_4_actors_unbatched_frames_per_s", through_service(4, 1)[0])
    finally:
        for q in commands:
            q.put(None)
        for p in actors:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
        session.close()
        router.close()
    out: dict[str, Any] = {f"{name}_input": f"{model.width}x{model.height}",
                           f"{name}_frame": f"{w}x{h}"}
    out.update({key: round(statistics.median(v), 2) for key, v in samples.items()})
    for k in ACTOR_COUNTS:
        out[f"ratio_service_to_bare_{k}_actors_{name}"] = round(
            out[f"{name}_service_{k}_actors_frames_per_s"] / out[f"{name}_bare_b{k}_frames_per_s"], 3)
    out[f"ratio_batched_to_unbatched_4_actors_{name}"] = round(
        out[f"{name}_service_4_actors_frames_per_s"]
        / out[f"{name}_service_4_actors_unbatched_frames_per_s"], 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0,
                        help="counted seconds per figure (x3 for resnet18)")
    parser.add_argument("--models", nargs="+", default=["small", "resnet18"],
                        choices=sorted(SIZES))
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the model")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; medians")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    out: dict[str, Any] = {"torch": torch.__version__, "threads": args.threads,
                           "cpu_count": os.cpu_count(), "device": "cpu"}
    for name in args.models:
        out.update(bench_model(name, args.seconds, args.threads, args.rounds))
    default = args.models[0]
    for key in [k for k in out if k.startswith("ratio_") and k.endswith(f"_{default}")]:
        out[key[: -len(default) - 1]] = out[key]
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    sys.stdout.flush()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
