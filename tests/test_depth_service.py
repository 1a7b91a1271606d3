"""The depth service over real Zenoh on loopback (in-process router, client sessions):
batching across concurrent askers, bad frames, metrics, liveliness, the actor's client
waiting for a missing service, the spawned service process, and the shipped model on
held-out evaluation-world frames."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import torch
import zenoh

from actors.dataset import render_depth_dataset
from actors.depth_client import (
    DepthServiceClient,
    DepthServiceError,
    DepthServiceStopped,
)
from depth_service.model import DepthNet
from depth_service.monodepth2_io import SHIPPED_WEIGHTS, load_configured_model
from depth_service.service import DepthService, run_depth_service
from depth_service.train import evaluate_depth
from protocol.camera import depth_to_ranges
from deploy.runtime.config import RunConfig
from protocol.keys import Keys
from protocol.messages import (
    DepthReply,
    DepthRequest,
    Metrics,
    decode_depth_reply,
    decode_depth_request,
    decode_metrics,
)
from deploy.runtime.session import AliveWatcher, open_session, query_one, wait_for

torch.set_num_threads(1)
RUN = "depthtest"
KEYS = Keys(RUN)
H, W = 96, 128


class FrameDepth(torch.nn.Module):
    """A stand-in depth network with a known answer per frame: every pixel at the same
    z-depth ``0.5 + 2.5 * mean brightness`` (m). Records the batch sizes it is given."""

    height, width, scale, min_depth, max_depth = H, W, 1.0, 0.1, 100.0
    metric_depth = DepthNet.metric_depth

    def __init__(self) -> None:
        super().__init__()
        self.batches: list[int] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.batches.append(int(x.shape[0]))
        z = 0.5 + 2.5 * x.mean(dim=(1, 2, 3), keepdim=True)
        disp = (1.0 / z - 1.0 / self.max_depth) / (1.0 / self.min_depth - 1.0 / self.max_depth)
        return disp.expand(-1, 1, x.shape[2], x.shape[3])


def expected_ranges(value: int, cfg: RunConfig) -> np.ndarray:
    """What FrameDepth + the pseudo-laser give for a frame filled with ``value``."""
    e = cfg
    z = np.full((H, W), 0.5 + 2.5 * value / 255.0, np.float32)
    return depth_to_ranges(z, e.env.n_beams, e.camera.hfov_deg, e.laser.range_min_m, e.laser.range_max_m)


def frame(value: int) -> np.ndarray:
    return np.full((H, W, 3), value, np.uint8)


def make_config(endpoint: str, **depth: object) -> RunConfig:
    cfg = RunConfig()
    cfg.run.name = RUN
    cfg.zenoh.mode = "client"
    cfg.zenoh.connect = [endpoint]
    for key, value in depth.items():
        setattr(cfg.depth, key, value)
    return cfg




@pytest.fixture
def sessions(router) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(service session, asker session), both clients of the router."""
    a = open_session(make_config(router), "depth")
    b = open_session(make_config(router), "actor")
    yield a, b
    b.close()
    a.close()


@pytest.fixture
def served(router, sessions) -> Iterator[tuple[DepthService, FrameDepth, zenoh.Session, RunConfig]]:
    cfg = make_config(router, max_batch=8, max_wait_ms=30.0, timeout_s=5.0)
    model = FrameDepth()
    service = DepthService(cfg, sessions[0], model)
    assert wait_for(lambda: query_one(sessions[1], KEYS.depth_infer,
                                      DepthRequest(99, 0, frame(0)).encode(), 1.0) is not None, 5)
    yield service, model, sessions[1], cfg
    service.close()


def test_concurrent_askers_are_batched_and_each_gets_its_own_answer(served):
    service, model, asker, cfg = served
    frames_before = service.stats.frames
    n_actors, n_frames = 6, 5
    results: dict[int, list[tuple[int, np.ndarray]]] = {}
    errors: list[BaseException] = []
    start = threading.Barrier(n_actors)

    def actor(i: int) -> None:
        client = DepthServiceClient(asker, cfg, actor_id=i)
        start.wait()
        try:
            results[i] = [(v, client.ranges(frame(v), None))
                          for v in (10 + 40 * i + 7 * j for j in range(n_frames))]
        except BaseException as exc:  # noqa: BLE001 (reported in the main thread)
            errors.append(exc)

    threads = [threading.Thread(target=actor, args=(i,)) for i in range(n_actors)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors and len(results) == n_actors
    for i, answers in results.items():
        for value, ranges in answers:  # the answer to this asker's own frame
            assert ranges.dtype == np.float32
            assert ranges == pytest.approx(expected_ranges(value, cfg), rel=1e-4), (i, value)
    assert service.stats.frames - frames_before == n_actors * n_frames
    assert max(model.batches) > 1  # concurrent frames shared forward passes
    assert service.stats.batches < n_actors * n_frames


def test_reply_carries_ids_model_time_and_disparity_row(served):
    _, _, asker, cfg = served
    reply = decode_depth_reply(query_one(asker, KEYS.depth_infer,
                                         DepthRequest(4, 17, frame(100)).encode(), 5.0))
    assert (reply.actor_id, reply.frame_id, reply.error) == (4, 17, None)
    assert reply.ranges == pytest.approx(expected_ranges(100, cfg), rel=1e-4)
    assert reply.disparity.shape == (W,) and reply.model_ms > 0


def test_bad_frames_are_rejected_counted_and_the_service_goes_on(served):
    service, _, asker, cfg = served
    small = decode_depth_reply(query_one(asker, KEYS.depth_infer,
                                         DepthRequest(2, 5, np.zeros((48, 64, 3), np.uint8)).encode()))
    assert (small.actor_id, small.frame_id, small.ranges.size) == (2, 5, 0)
    assert "64x48" in small.error and "camera.width" in small.error
    with pytest.raises(RuntimeError, match="not a valid depth_request"):
        query_one(asker, KEYS.depth_infer, b"\xc1 not msgpack")
    with pytest.raises(RuntimeError, match="not a valid depth_request"):
        query_one(asker, KEYS.depth_infer, Metrics("x", {"a": 1}).encode())  # another type
    with pytest.raises(RuntimeError, match="not a valid depth_request"):
        query_one(asker, KEYS.depth_infer)  # no payload at all
    assert service.stats.reject_reasons == {"bad_frame": 1, "malformed": 3}
    client = DepthServiceClient(asker, cfg, actor_id=3)
    with pytest.raises(DepthServiceError, match="camera size"):
        client.ranges(np.zeros((48, 64, 3), np.uint8), None)
    assert client.ranges(frame(60), None) == pytest.approx(expected_ranges(60, cfg), rel=1e-4)
    assert service.stats.rejected == 5


class NaNDepth(FrameDepth):
    """FrameDepth, but a frame of brightness 13 gives NaN (a model that went wrong)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        disp = super().forward(x).clone()
        bad = (x.mean(dim=(1, 2, 3)) * 255.0 - 13.0).abs() < 0.5
        disp[bad] = float("nan")
        return disp


def test_a_model_output_that_is_not_valid_is_rejected_and_the_service_goes_on(router, sessions):
    cfg = make_config(router, max_batch=8, max_wait_ms=5.0, timeout_s=5.0)
    service = DepthService(cfg, sessions[0], NaNDepth())
    try:
        client = DepthServiceClient(sessions[1], cfg, actor_id=7)
        with pytest.raises(DepthServiceError, match="no valid ranges"):
            client.ranges(frame(13), None)
        assert client.ranges(frame(60), None) == pytest.approx(expected_ranges(60, cfg), rel=1e-4)
        assert service.stats.reject_reasons == {"bad_output": 1}
    finally:
        service.close()


def test_no_wait_for_an_actor_that_went_quiet_or_is_slow(router, sessions):
    """A batch waits only for actors expected soon: not for one that sent a frame and
    went quiet (an episode reset, a dead actor), nor for one that takes longer than
    max_wait_ms between frames. The old rule (wait for every actor seen in the last 2 s)
    made every batch of the fast actor wait the full 400 ms here."""
    cfg = make_config(router, max_batch=8, max_wait_ms=400.0, timeout_s=5.0)
    service = DepthService(cfg, sessions[0], FrameDepth())
    asker = sessions[1]
    stop = threading.Event()
    slow_client = DepthServiceClient(asker, cfg, actor_id=2)

    def slow() -> None:  # a frame every 0.6 s: always predicted after the deadline
        while not stop.wait(0.6):
            slow_client.ranges(frame(20), None)

    thread = threading.Thread(target=slow)
    try:
        thread.start()
        assert wait_for(lambda: slow_client.replies >= 3, 10)  # its turnaround is known
        DepthServiceClient(asker, cfg, actor_id=1).ranges(frame(10), None)  # then quiet
        time.sleep(0.5)
        fast = DepthServiceClient(asker, cfg, actor_id=3)
        t0 = time.monotonic()
        for v in range(20):
            assert fast.ranges(frame(v), None) == pytest.approx(expected_ranges(v, cfg), rel=1e-4)
        assert time.monotonic() - t0 < 1.5  # the old rule: >= 20 x 0.4 s
    finally:
        stop.set()
        thread.join(5)
        service.close()


def test_actors_in_step_share_batches(router, sessions):
    """Two actors that ask back to back: the batch waits for the second one (expected
    within max_wait_ms), so nearly every forward pass holds both frames."""
    cfg = make_config(router, max_batch=8, max_wait_ms=50.0, timeout_s=5.0)
    model = FrameDepth()
    service = DepthService(cfg, sessions[0], model)
    start = threading.Barrier(2)
    errors: list[BaseException] = []

    def actor(i: int) -> None:
        client = DepthServiceClient(sessions[1], cfg, actor_id=i)
        # both start in step only once each sees the service (a querier declared before
        # discovery finds no queryable and its client waits a retry interval)
        wait_for(lambda: client._querier.matching_status.matching, 5.0)
        start.wait()
        try:
            for v in range(30):
                client.ranges(frame(v + i), None)
        except BaseException as exc:  # noqa: BLE001 (reported in the main thread)
            errors.append(exc)

    threads = [threading.Thread(target=actor, args=(i,)) for i in range(2)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert not errors
        assert service.stats.frames == 60
        assert model.batches.count(2) >= 20, model.batches
    finally:
        service.close()


def test_the_client_takes_the_reply_without_waiting_for_the_final(router, sessions):
    """A service that answers at once but finalises its queries late (as the depth
    service does after a batch's last reply): the answer is used as it arrives."""
    service_session, asker = sessions
    cfg = make_config(router, timeout_s=5.0)
    value = expected_ranges(50, cfg)
    timers: list[threading.Timer] = []

    def answer(query: zenoh.Query) -> None:
        request = decode_depth_request(query.payload.to_bytes())
        query.reply(KEYS.depth_infer, DepthReply(request.actor_id, request.frame_id,
                                                 value).encode())
        timer = threading.Timer(1.5, query.drop)
        timer.start()
        timers.append(timer)

    queryable = service_session.declare_queryable(KEYS.depth_infer, answer)
    try:
        client = DepthServiceClient(asker, cfg, actor_id=4, retry_interval_s=0.1)
        assert client.ranges(frame(50), None) == pytest.approx(value)
        # the answered query's own round trip (asking again while the queryable was not
        # known yet is not counted): well below the 1.5 s the final takes
        assert client.stats()["round_trip_ms"] < 750.0, client.stats()
        time.sleep(0.2)  # let the Zenoh callback append its timer
    finally:
        for t in timers:
            t.join()
        queryable.undeclare()


def test_metrics_and_liveliness(served, sessions):
    service, _, asker, cfg = served
    got: list[dict] = []
    sub = asker.declare_subscriber(KEYS.metrics("depth"),
                                   lambda s: got.append(decode_metrics(s.payload.to_bytes()).values))
    watcher = AliveWatcher(asker, KEYS, "depth")
    client = DepthServiceClient(asker, cfg, actor_id=1)
    client.ranges(frame(30), None)
    with pytest.raises(RuntimeError, match="not a valid depth_request"):
        query_one(asker, KEYS.depth_infer, b"junk")
    assert wait_for(lambda: any(v["frames"] >= 2 and v["rejected"] >= 1 for v in got), 5)
    v = got[-1]
    for key in ("frames_per_s", "batches", "mean_batch", "queue_wait_ms_mean",
                "queue_wait_ms_p95", "batch_fill_ms_mean", "model_ms_mean", "model_busy_frac",
                "queue_depth", "actors_active", "rejected_malformed", "batch_1"):
        assert key in v, key
    assert wait_for(lambda: watcher.members() == [("depth", 0)], 5)
    service.close()
    assert wait_for(lambda: watcher.members() == [], 5)
    watcher.undeclare()
    sub.undeclare()


def test_client_waits_for_a_missing_service_then_succeeds(router, sessions, caplog):
    service_session, asker = sessions
    cfg = make_config(router, timeout_s=0.3)
    client = DepthServiceClient(asker, cfg, actor_id=5, retry_interval_s=0.1)
    out: list[np.ndarray] = []
    caplog.set_level(logging.WARNING, logger="zenav.depth_client")
    t = threading.Thread(target=lambda: out.append(client.ranges(frame(80), None)))
    t.start()
    assert wait_for(lambda: client.retries >= 3, 5)  # asking again and again, no answer
    assert not out
    service = DepthService(cfg, service_session, FrameDepth())
    try:
        t.join(10)
        assert out and out[0] == pytest.approx(expected_ranges(80, cfg), rel=1e-4)
    finally:
        service.close()
    assert "depth service not answering" in caplog.text and "waiting" in caplog.text
    assert client.stats()["replies"] == 1 and client.stats()["waited_s"] > 0


def test_client_asks_again_after_a_timeout(router, sessions):
    """A service that takes the query but does not answer within depth.timeout_s (Zenoh
    then delivers its own "Timeout" error): the client asks again, it does not fail."""
    service_session, asker = sessions
    cfg = make_config(router, timeout_s=0.3)
    value = expected_ranges(70, cfg)
    answer_now = threading.Event()
    held: list[zenoh.Query] = []

    def maybe_answer(query: zenoh.Query) -> None:
        if not answer_now.is_set():
            held.append(query)  # no answer, no final: the asker's timeout runs out
            return
        request = decode_depth_request(query.payload.to_bytes())
        query.reply(KEYS.depth_infer, DepthReply(request.actor_id, request.frame_id,
                                                 value).encode())
        query.drop()

    queryable = service_session.declare_queryable(KEYS.depth_infer, maybe_answer)
    client = DepthServiceClient(asker, cfg, actor_id=6, retry_interval_s=0.1)
    out: list[np.ndarray] = []
    t = threading.Thread(target=lambda: out.append(client.ranges(frame(70), None)))
    try:
        t.start()
        assert wait_for(lambda: client.timeouts >= 2, 10), (client.stats(), out)
        answer_now.set()
        t.join(10)
        assert out and out[0] == pytest.approx(value)
        assert client.stats()["replies"] == 1 and client.retries >= 2
    finally:
        answer_now.set()
        t.join(10)
        for q in held:
            q.drop()
        queryable.undeclare()


def test_a_stop_event_ends_the_wait(router, sessions):
    stop = threading.Event()
    client = DepthServiceClient(sessions[1], make_config(router, timeout_s=0.3), 0, stop=stop,
                                retry_interval_s=0.1)
    threading.Timer(0.4, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(DepthServiceStopped):
        client.ranges(frame(1), None)
    assert time.monotonic() - t0 < 2.0


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="no shipped checkpoint")
def test_spawned_service_with_the_shipped_model_stops_on_sigterm(router, sessions):
    cfg = make_config(router)
    child = mp.get_context("spawn").Process(target=run_depth_service, args=(cfg.to_toml(),))
    child.start()
    try:
        watcher = AliveWatcher(sessions[1], KEYS, "depth")
        assert wait_for(lambda: watcher.members() == [("depth", 0)], 60)
        os.kill(child.pid, signal.SIGINT)  # ignored: only the launcher's SIGTERM stops it
        rgb = render_depth_dataset(["eval1"], 1, cfg, seed=3, progress=False)["rgb"][0]
        ranges = DepthServiceClient(sessions[1], cfg, 0).ranges(rgb, None)
        assert ranges.shape == (cfg.env.n_beams,) and child.is_alive()
        os.kill(child.pid, signal.SIGTERM)
        child.join(20)
        assert child.exitcode == 0
        assert wait_for(lambda: watcher.members() == [], 5)
        watcher.undeclare()
    finally:
        if child.is_alive():
            child.kill()
            child.join()


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="no shipped checkpoint")
def test_shipped_model_beats_a_fixed_threshold_on_unseen_worlds():
    cfg = RunConfig()
    model = load_configured_model(cfg.depth)  # depth.weights empty: the shipped file
    assert model.variant == "small" and SHIPPED_WEIGHTS.stat().st_size <= 10e6
    data = render_depth_dataset(["eval1", "eval2"], 40, cfg, seed=12345, randomise=False,
                                progress=False)
    e = cfg
    result = evaluate_depth(model, data["rgb"], data["depth"], e.camera.hfov_deg, e.env.n_beams,
                            e.laser.range_min_m, e.laser.range_max_m, true_ranges=data["laser"])
    # shipped model here: mae 0.14 m, abs rel 0.096, image abs rel 0.052, a1 0.956 (the
    # 600-step pilot: 0.32 m / 0.25; random weights: > 1 m)
    assert result["laser"]["mae_m"] < 0.20
    assert result["laser"]["abs_rel"] < 0.14
    assert result["image"]["abs_rel"] < 0.08
    assert result["image"]["a1"] > 0.92
