"""Depth-service throughput over Zenoh against the bare model, in the same run.

Per model (the shipped default "small" with its shipped weights, at the camera's
128 x 96, and monodepth2's full ResNet-18 at 640 x 192 with random weights: speed does
not depend on them):

- ``<model>_bare_b<k>_frames_per_s``: :class:`PseudoLaser` alone (around the same model
  object, same torch threads) on batches of k real rendered frames (k = 1, 2, 4), no
  transport: the model's batched throughput, k / the median forward pass;
- ``<model>_service_<k>_actors_frames_per_s``: k actor *processes* (spawned), each
  sending the same real frames one query at a time (as an actor does: it waits for each
  reply) through Zenoh to the :class:`DepthService` in this process, which batches them
  (``depth.max_batch`` = 8, ``max_wait_ms`` = 5). Zenoh runs in ``--zenoh-mode``: the
  shipped default ``peer`` (actors and service talk directly; the in-process router only
  introduces them) or ``client`` (everything through the in-process router: one more
  hop each way);
- ``<model>_service_4_actors_unbatched_frames_per_s``: the same with max_batch = 1;
- ``*_forward_ms``: one forward pass of k frames, bare and inside the service (the
  median of its passes that held all k), to tell transport gaps from a slower model
  (machine contention) in the overhead; ``<model>_bare_b<k>_after_idle_forward_ms``:
  the bare pass when the thread slept 0.5 ms before it (shorter than any round trip),
  as every pass of a service that waits for its askers starts: on a host whose idle
  cores wake slowly (a shared VM) this alone is slower than the back-to-back figure,
  which no service can then reach: ``<model>_ceiling_service_to_bare_<k>_actors`` =
  back-to-back / after-idle throughput is the best ratio a service whose model waits
  even 0.5 ms per batch can show on this host, with a transport that costs nothing;
- ``<model>_reference_b<k>_frames_per_s``: what the ratio divides by, the model's batched
  throughput: the faster of the bare figure and k / the in-service forward pass. On a
  quiet host they agree; on a busy shared one the scheduler throttles the bare loop (a
  CPU hog in one thread) far more than the service's worker, which sleeps between
  batches: the same pass then measured up to 2x slower bare than in the service, and
  the service "faster than the model". Taking the faster never lets a slowed reference
  flatter the service;
  ``*_round_trip_ms`` (an actor's query, answer included), ``*_batch_fill_ms`` (a batch
  opened -> its forward pass) and ``*_model_busy_frac`` (forward time / wall time) say
  where the rest goes; ``*_retries`` counts queries that got no answer in time (asked
  again: 0 unless the host stalls for ``depth.timeout_s``);
- ``ratio_service_to_bare_<k>_actors_<model>`` = service / reference at batch k (what
  the service could at best do with k one-frame-at-a-time askers; target >= 0.85, i.e.
  overhead <= 15 %), and ``ratio_batched_to_unbatched_4_actors_<model>`` (target >= 1.5).
  The keys without the ``_<model>`` suffix are the default (small) model's.

Each service figure counts ``--seconds`` (at least 6 forward passes of 4 frames: the
full model's windows are longer) after a warm-up of at least 3 passes; actors count whole
query cycles. Each round measures every figure once, interleaved (so a change of machine
load hits them alike), the bare model just before the service it is compared with;
figures are medians over ``--rounds`` rounds and each ratio is the median of the rounds'
ratios (the two sides measured back to back). The model runs with ``--threads`` torch threads
(depth.threads, default 1); actors and Zenoh share the rest of the machine. Prints ONE
JSON object. Usage::

    python bench/depth_service_speed.py [--seconds 1] [--rounds 5] [--models small resnet18]
                                  [--zenoh-mode peer|client]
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

from actors.dataset import render_depth_dataset
from actors.depth_client import DepthServiceClient
from deploy.runtime.config import RunConfig, config_from_toml
from deploy.runtime.session import free_tcp_endpoint, open_session, start_router
from depth_service.model import build_depth_net
from depth_service.monodepth2_io import load_configured_model
from depth_service.pseudo_laser import PseudoLaser
from depth_service.service import DepthService

# Run as a script, this file's folder comes first on sys.path, and this file's name would
# shadow the depth_service package: take the folder off (spawned children inherit it).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

ACTOR_COUNTS = (1, 2, 4)
SIZES = {"small": (96, 128), "resnet18": (192, 640)}  # (H, W) of the camera frames
WARMUP_S = 0.7
IDLE_S = 0.0005  # bare passes "after idle": sleep this long first (under a round trip)


def actor_process(cfg_toml: str, actor_id: int, frames: np.ndarray, commands: mp.Queue,
                  results: mp.Queue) -> None:
    """One benchmark actor: on ("run", warmup_s, seconds, start_at) query frames back to
    back (as an actor does: the next one when the answer is in) and report (frames/s,
    mean round trip ms, retries) of the answers that came in during the ``seconds`` after
    the warm-up: whole query cycles from the first such answer to the last; on None leave.
    Spawn target."""
    cfg = config_from_toml(cfg_toml)
    session = open_session(cfg, "actor")
    client = DepthServiceClient(session, cfg, actor_id)
    results.put(("ready", actor_id))
    try:
        while (command := commands.get()) is not None:
            _, warmup_s, seconds, start_at = command
            while time.time() < start_at:
                time.sleep(0.001)
            count_from = time.monotonic() + warmup_s
            end = count_from + seconds
            i, cycles, first, last, rt_s = 0, 0, None, 0.0, 0.0
            retries = client.retries
            while (t := time.monotonic()) < end:
                client.ranges(frames[i % len(frames)], None)
                i += 1
                now = time.monotonic()
                if now < count_from:
                    continue
                if first is None:
                    first = now
                else:
                    cycles, last, rt_s = cycles + 1, now, rt_s + now - t
            retries = client.retries - retries  # queries without an answer (asked again)
            if cycles:
                results.put((actor_id, cycles / (last - first), 1000.0 * rt_s / cycles,
                             retries))
            else:  # a window shorter than one query (an overloaded host): that query
                results.put((actor_id, 1.0 / (now - t), 1000.0 * (now - t), retries))
    finally:
        client.close()
        session.close()


def bare_frames_per_s(laser, frames: np.ndarray, batch: int, seconds: float,
                      idle_s: float = 0.0) -> float:
    """PseudoLaser alone on batches of ``batch`` frames, called back to back for
    ``seconds``: ``batch`` / the median call's time (the model's batched throughput; the
    median leaves out calls that other processes preempted, so it is never slower than
    the mean). With ``idle_s`` > 0 the thread sleeps that long before each call (not
    counted): the call then starts on an idle core, as every pass of a service that
    waits for its askers does."""
    x = frames[np.arange(batch) % len(frames)]
    laser(x)
    times: list[float] = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds or len(times) < 5:
        if idle_s > 0:
            time.sleep(idle_s)
        t = time.perf_counter()
        laser(x)
        times.append(time.perf_counter() - t)
    return batch / statistics.median(times)


def probe_forward_s(laser, frames: np.ndarray, batch: int) -> float:
    """Seconds of one forward pass of ``batch`` frames (the fastest of three)."""
    x = frames[np.arange(batch) % len(frames)]
    laser(x)
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        laser(x)
        best = min(best, time.perf_counter() - t)
    return best


def render_frames(cfg, n: int = 8) -> np.ndarray:
    return render_depth_dataset(["eval1", "eval2"], n, cfg, seed=0, progress=False)["rgb"]


def bench_model(name: str, seconds: float, threads: int, rounds: int,
                zenoh_mode: str) -> dict[str, Any]:
    h, w = SIZES[name]
    cfg = RunConfig()
    cfg.run.name = f"bench-{name}"
    cfg.camera.height, cfg.camera.width = h, w
    cfg.depth.model, cfg.depth.threads = name, threads
    cfg.zenoh.mode = zenoh_mode
    frames = render_frames(cfg)
    # the shipped default is what the targets are judged on; ResNet-18 has no shipped
    # weights here (random ones run at the same speed)
    model = (load_configured_model(cfg.depth) if name == "small"
             else build_depth_net(name)).eval()
    endpoint = free_tcp_endpoint()
    router = start_router([endpoint])
    cfg.zenoh.connect = [endpoint]
    session = open_session(cfg, "depth")
    ctx = mp.get_context("spawn")
    results: mp.Queue = ctx.Queue()
    commands = [ctx.Queue() for _ in range(max(ACTOR_COUNTS))]
    actors = [ctx.Process(target=actor_process, args=(cfg.to_toml(), i, frames, commands[i],
                                                      results)) for i in range(len(commands))]
    samples: dict[str, list[float]] = {}

    def record(key: str, value: float) -> None:
        samples.setdefault(key, []).append(value)

    def through_service(k: int, max_batch: int) -> tuple[float, float | None]:
        """k actors through a fresh service: (frames/s, median seconds of its forward
        passes that held k frames; None if none did)."""
        cfg.depth.max_batch = max_batch
        service = DepthService(cfg, session, model)
        tag = f"{name}_service_{k}_actors" + ("" if max_batch > 1 else "_unbatched")
        passes: list[tuple[int, float]] = []  # (frames, seconds) of each forward pass
        infer = service.laser.infer

        def timed_infer(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            t = time.perf_counter()
            out = infer(rgb)
            passes.append((len(rgb), time.perf_counter() - t))
            return out

        service.laser.infer = timed_infer
        try:
            start_at = time.time() + 0.3
            for q in commands[:k]:
                q.put(("run", warmup, window, start_at))
            answers = [results.get(timeout=120) for _ in range(k)]
            wall = time.time() - start_at
            st = service.stats
            full = [dt for n, dt in passes if n == min(k, max_batch)]
            forward_s = statistics.median(full) if full else None
            record(f"{tag}_forward_ms", 1000 * (forward_s or 0.0))
            record(f"{tag}_mean_batch", st.frames / max(st.batches, 1))
            record(f"{tag}_round_trip_ms", statistics.mean(a[2] for a in answers))
            record(f"{tag}_retries", sum(a[3] for a in answers))
            record(f"{tag}_model_busy_frac", st.model_s / wall)
            # batch fill: the last metrics period (under a second) of the run
            record(f"{tag}_batch_fill_ms", service.metrics()["batch_fill_ms_mean"])
        finally:
            service.close()
        fps = sum(a[1] for a in answers)
        record(f"{tag}_frames_per_s", fps)
        return fps, forward_s

    # the bare reference: what the service builds around the same model object
    laser = PseudoLaser(model, cfg.camera.hfov_deg, cfg.env.n_beams,
                        cfg.laser.range_min_m, cfg.laser.range_max_m, band=cfg.depth.row_band)
    # windows long enough for many batches of the slowest figure (4 frames a pass): the
    # slow model gets proportionally longer ones, and a warm-up of a few passes
    b4_s = probe_forward_s(laser, frames, max(ACTOR_COUNTS))
    window = max(seconds, 6.0 * b4_s)
    warmup = max(WARMUP_S, 3.0 * b4_s)
    bare_window = max(seconds, 6.0 * b4_s)
    try:
        for p in actors:
            p.start()
        for _ in actors:
            results.get(timeout=120)
        for _ in range(rounds):  # interleaved, so that load changes hit every figure
            for k in ACTOR_COUNTS:
                bare = bare_frames_per_s(laser, frames, k, bare_window)
                record(f"{name}_bare_b{k}_frames_per_s", bare)
                record(f"{name}_bare_b{k}_forward_ms", 1000 * k / bare)
                after_idle = bare_frames_per_s(laser, frames, k, bare_window / 2, IDLE_S)
                record(f"{name}_bare_b{k}_after_idle_forward_ms", 1000 * k / after_idle)
                record(f"{name}_ceiling_service_to_bare_{k}_actors", after_idle / bare)
                fps, forward_s = through_service(k, 8)
                # the model's speed: the faster of the loop above and the same model's
                # own k-frame passes inside the service (a reference never slower
                # than the model showed it can be, in this very run)
                reference = max(bare, k / forward_s) if forward_s else bare
                record(f"{name}_reference_b{k}_frames_per_s", reference)
                record(f"ratio_service_to_bare_{k}_actors_{name}", fps / reference)
            batched = samples[f"{name}_service_4_actors_frames_per_s"][-1]
            record(f"ratio_batched_to_unbatched_4_actors_{name}",
                   batched / through_service(4, 1)[0])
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
    out.update({key: round(statistics.median(v), 3 if key.startswith("ratio_") else 2)
                for key, v in samples.items()})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0,
                        help="counted seconds per figure; at least 6 forward passes of 4 "
                             "frames (so resnet18 gets longer ones)")
    parser.add_argument("--models", nargs="+", default=["small", "resnet18"],
                        choices=sorted(SIZES))
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the model")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; medians")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                        help="session mode of the actors and the service (default: peer, "
                             "the shipped zenoh.mode; client: all through the router)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    out: dict[str, Any] = {"torch": torch.__version__, "threads": args.threads,
                           "cpu_count": os.cpu_count(), "device": "cpu",
                           "zenoh_mode": args.zenoh_mode, "rounds": args.rounds,
                           "seconds": args.seconds}
    for name in args.models:
        out.update(bench_model(name, args.seconds, args.threads, args.rounds, args.zenoh_mode))
    default = args.models[0]
    for key in [k for k in out if k.startswith("ratio_") and k.endswith(f"_{default}")]:
        out[key[: -len(default) - 1]] = out[key]
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    sys.stdout.flush()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
