"""Recorder benchmark: messages/s and MB/s the MCAP recorder sustains, and its CPU share.

Two processes: a spawned publisher (an in-process Zenoh router plus four laser-actor
stand-ins putting real TransitionBatch messages, 64 rows with ``pose`` and
``ranges_m`` columns, with the transitions QoS: reliable, BLOCK) and this process,
which runs only the Recorder (its Zenoh session, subscriber and writer thread). The
publisher puts as fast as it can for ``--seconds``; with BLOCK congestion control and a
bounded FIFO a slower recorder slows the publisher, so the measured rate is what the
recorder sustains. CPU share = this process's CPU seconds (all threads) / wall seconds.

Modes, each with a fresh file: ``raw`` (recorder.foxglove off: raw channels only),
``foxglove`` (the default: Foxglove pose / tf / scan at recorder.viz_hz = 30 Hz per
actor) and ``foxglove_all_rows`` (viz_hz = 0: three JSON messages per env step, the
worst case). ``--chunk-size`` compares chunking: the file / payload byte ratio.

Crash-loss window (defaults: 256 KiB chunks, a chunk closed at least every
recorder.flush_interval_s = 1 s): batches published at a fixed rate while the file is
polled on disk; the lag of what is readable behind what was sent is what a SIGKILL of
the recorder would lose.

The issue's target, with ``zenav up`` (``--up-steps``, 0 skips): the same run (4
laser actors, ``--up-steps`` env steps) with recording on and off, alternated
``--up-repeats`` times; ``ratio_env_steps_per_s_recording_over_off`` compares the best
env steps/s of each (summary.json; target >= 0.9: recording costs < 10%). For the
recorded runs: the recorder's messages/s, MB/s and CPU share from its own account in
the file (Metadata ``zenav.recorder``). Prints one JSON object.

    python bench/record.py [--seconds 3] [--actors 4] [--batch-size 64] [--up-steps 6000]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from deploy.runtime.session import (
    free_tcp_endpoint,
    start_router,
    transitions_publisher,
    wait_for,
    wait_matching,
)
from protocol.keys import Keys
from protocol.messages import TransitionBatch
from recorder.inspection import inspect_log
from recorder.reader import LogReader
from recorder.recorder import Recorder

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from deploy.runtime.config import RunConfig  # noqa: E402

RUN = "benchrec"
OBS_DIM, N_RANGES = 14, 10  # the paper's state; 10 laser beams


def _publisher(endpoint: str, actors: int, batch_size: int, control: mp.Queue,
               done: mp.Queue) -> None:
    """Router + publishers. On ("go", seconds, rate): put batches round-robin over the
    actors' keys for that long, as fast as possible (rate None) or ``rate`` batches/s,
    then report ("sent", batches, rows, payload bytes)."""
    router = start_router([endpoint])
    keys = Keys(RUN)
    pubs = [transitions_publisher(router, keys, a) for a in range(actors)]
    rng = np.random.default_rng(0)
    n = batch_size
    seq = [0] * actors
    done.put(("ready",))
    while (msg := control.get())[0] == "go":
        _, seconds, rate = msg
        for p in pubs:
            wait_matching(p, 10.0)
        batches = nbytes = 0
        t0 = time.monotonic()
        t_end = t0 + seconds
        while time.monotonic() < t_end:
            if rate is not None:  # paced: batch k leaves at t0 + k / rate
                time.sleep(max(t0 + batches / rate - time.monotonic(), 0.0))
            a = batches % actors
            walk = np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0).astype(np.float32)
            obs = rng.uniform(0.12, 3.5, (n, OBS_DIM)).astype(np.float32)
            payload = TransitionBatch(
                a, seq[a], seq[a] * n, 0, obs, rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                rng.normal(size=n).astype(np.float32), obs, np.zeros(n, bool),
                np.zeros(n, bool), pose=walk, ranges_m=obs[:, :N_RANGES]).encode()
            pubs[a].put(payload)
            seq[a] += 1
            batches += 1
            nbytes += len(payload)
        done.put(("sent", batches, batches * n, nbytes))
    router.close()


def _config(endpoint: str, chunk_size: int, recorder: dict[str, object]) -> RunConfig:
    cfg = RunConfig()
    cfg.run.name = RUN
    cfg.zenoh.connect = [endpoint]
    cfg.recorder.chunk_size = chunk_size
    for k, v in recorder.items():
        setattr(cfg.recorder, k, v)
    return cfg


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _measure(cfg: RunConfig, path: str, seconds: float, control: mp.Queue,
             done: mp.Queue) -> dict[str, float]:
    rec = Recorder(cfg, path).start()
    cpu0, t0 = _cpu_s(), time.monotonic()
    control.put(("go", seconds, None))
    _, batches, rows, payload_bytes = done.get(timeout=seconds + 60)
    if not wait_for(lambda: rec.stats.received >= batches, 120.0):
        raise RuntimeError(f"recorder received {rec.stats.received} of {batches} batches")
    wall, cpu = time.monotonic() - t0, _cpu_s() - cpu0
    t_close = time.monotonic()
    stats = rec.stop()
    close_s = time.monotonic() - t_close
    w = stats.write
    return {
        "transition_messages_per_s": batches / wall,
        "mcap_messages_per_s": w.total_messages / wall,
        "rows_per_s": rows / wall,
        "payload_MB_per_s": payload_bytes / wall / 1e6,
        "file_MB_per_s": w.file_bytes / wall / 1e6,
        "cpu_share": cpu / wall,
        "cpu_s_per_million_rows": cpu / rows * 1e6,
        "file_bytes_per_payload_byte": w.file_bytes / payload_bytes,
        "close_s": close_s,
        "seconds": wall,
    }


def _loss_window(cfg: RunConfig, path: str, seconds: float, rate: float, batch_size: int,
                 control: mp.Queue, done: mp.Queue) -> dict[str, float]:
    """How long a batch lives only in the recorder's memory (what a SIGKILL would lose):
    publish ``rate`` batches/s while polling the file on disk; at each poll the lag is
    now minus the send time of the newest batch already readable from the file."""
    rec = Recorder(cfg, path).start()
    lags = []
    control.put(("go", seconds, rate))
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(0.02)
        on_disk = sum(1 for _ in LogReader(path).messages(lambda t: "/transitions/" in t))
        expected = min((time.monotonic() - t0) * rate, seconds * rate)
        lags.append((expected - on_disk) / rate)
    done.get(timeout=60)
    rec.stop()
    steady = lags[len(lags) // 4:]  # after the first chunk boundaries
    return {"batches_per_s": rate, "rows_per_s": rate * batch_size,
            "max_s": max(steady), "mean_s": sum(steady) / len(steady)}


def _zenav_up(run_dir: str, steps: int, actors: int, record: bool) -> dict[str, float]:
    """One ``zenav up`` run (laser, env2); its summary plus, when recording, the
    recorder's throughput and CPU share from the file."""
    summary_path = os.path.join(run_dir, "bench_summary.json")
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--obs", "laser", "--actors",
           str(actors), "--steps", str(steps), "--run-dir", run_dir, "--json", summary_path,
           "--quiet"] + ([] if record else ["--no-record"])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=900)
    if proc.returncode != 0 or not os.path.exists(summary_path):
        raise RuntimeError(f"zenav up failed ({proc.returncode}): {proc.stderr[-2000:]}")
    with open(summary_path) as f:
        summary = json.load(f)
    out = {"env_steps": summary["env_steps"], "wall_s": summary["wall_s"],
           "env_steps_per_s": summary["env_steps_per_s"]}
    if record:
        ins = inspect_log(os.path.join(run_dir, "run.mcap"))
        rec = ins.recorder
        wall = float(rec["wall_s"])
        messages = sum(t.messages for t in ins.topics.values())
        nbytes = sum(t.bytes for t in ins.topics.values())
        out |= {"recorder_messages_per_s": messages / wall,
                "recorder_raw_samples_per_s": int(rec["received"]) / wall,
                "recorder_MB_per_s": nbytes / wall / 1e6,
                "recorder_cpu_share": float(rec["process_cpu_s"]) / wall,
                "file_complete": ins.read.complete,
                "transitions_in_file": sum(a.transitions for a in ins.actors.values()),
                "transitions_sent": summary.get("transitions_sent")}
    return out


def _up_comparison(steps: int, actors: int, repeats: int) -> dict[str, object]:
    runs: dict[str, list[dict[str, float]]] = {"on": [], "off": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            for mode in ("on", "off"):
                runs[mode].append(_zenav_up(os.path.join(tmp, f"{mode}{i}"), steps, actors,
                                            record=mode == "on"))
    best = {m: max(runs[m], key=lambda r: r["env_steps_per_s"]) for m in runs}
    return {"steps": steps, "actors": actors, "runs": runs,
            "env_steps_per_s_recording": best["on"]["env_steps_per_s"],
            "env_steps_per_s_no_recording": best["off"]["env_steps_per_s"],
            "ratio_env_steps_per_s_recording_over_off":
                best["on"]["env_steps_per_s"] / best["off"]["env_steps_per_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="publishing time per mode")
    ap.add_argument("--actors", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--chunk-size", type=int, default=RunConfig().recorder.chunk_size)
    ap.add_argument("--up-steps", type=int, default=6000,
                    help="env steps of each zenav up run (0: skip the zenav up comparison)")
    ap.add_argument("--up-repeats", type=int, default=2)
    args = ap.parse_args()


    ctx = mp.get_context("spawn")
    endpoint = free_tcp_endpoint()
    control, done = ctx.Queue(), ctx.Queue()
    pub = ctx.Process(target=_publisher, args=(endpoint, args.actors, args.batch_size,
                                               control, done))
    pub.start()
    results: dict[str, object] = {"actors": args.actors, "batch_size": args.batch_size,
                                  "chunk_size": args.chunk_size, "cpu_count": os.cpu_count()}
    try:
        done.get(timeout=60)
        modes = {"raw": {"foxglove": False}, "foxglove": {},
                 "foxglove_all_rows": {"viz_hz": 0.0}}
        with tempfile.TemporaryDirectory() as tmp:
            for mode, settings in modes.items():
                cfg = _config(endpoint, args.chunk_size, settings)
                results[mode] = _measure(cfg, os.path.join(tmp, f"{mode}.mcap"),
                                         args.seconds, control, done)
            for rate in (100.0, 10.0):  # a fast laser run; a slow camera run
                cfg = _config(endpoint, args.chunk_size, {})
                results[f"loss_window_at_{rate:g}_batches_per_s"] = _loss_window(
                    cfg, os.path.join(tmp, f"loss{rate:g}.mcap"), args.seconds, rate,
                    args.batch_size, control, done)
    finally:
        control.put(("stop",))
        pub.join(30)
        if pub.is_alive():
            pub.kill()
    if args.up_steps > 0:
        up = _up_comparison(args.up_steps, args.actors, args.up_repeats)
        results["zenav_up"] = up
        results["ratio_env_steps_per_s_recording_over_off"] = up[
            "ratio_env_steps_per_s_recording_over_off"]
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
