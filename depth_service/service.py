"""The depth service: camera frames from every actor -> pseudo-laser ranges, batched.

It serves the queryable ``zenav/<run>/depth/infer`` (query ``depth_request``, reply
``depth_reply``, see protocol/MESSAGES.md):

1. on a Zenoh thread, each query is decoded and validated. A payload that is not a
   ``depth_request`` gets a Zenoh error reply; a request whose frame is not this run's
   camera size (``env.camera_width`` x ``env.camera_height``) gets a ``depth_reply``
   with ``error`` set. Both are counted per reason and logged now and then; valid
   requests go into a queue *with their Query object*.
2. one worker thread batches: it opens a batch with the oldest request, then waits for
   more until the batch holds ``depth.max_batch`` frames, or ``depth.max_wait_ms`` passed
   since it opened, or every actor seen in the last ``ACTIVE_WINDOW_S`` has a frame in it
   (an actor waits for its reply before it sends the next frame, so no more can come:
   waiting longer would only add latency); it then takes whatever else is queued, up to
   ``max_batch``, without waiting.
3. one forward pass (:class:`~depth_service.pseudo_laser.PseudoLaser`, in
   ``torch.inference_mode``, on ``depth.device``) for the whole batch; each query gets
   its own ranges and disparity row, replied from the worker thread, and is then
   finalised with ``Query.drop()``. (zenoh-python 1.10 lets a Query be answered later
   from any thread; until it is dropped the asker's ``get`` stays open and, with the
   default consolidation, holds the reply back until its timeout.)

Every second it publishes ``metrics/depth``: frames/s, totals, a batch-size histogram
(power-of-two buckets), queue wait and model time (mean / p95 over the second),
rejections per reason, queue depth and active actors. It holds the liveliness token
``alive/depth/<ident>``.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import zenoh

from depth_service.model import DepthNet
from depth_service.pseudo_laser import PseudoLaser
from protocol.config import RunConfig
from protocol.keys import Keys
from protocol.messages import DepthReply, DepthRequest, Metrics, ProtocolError, decode_depth_request
from protocol.session import declare_alive, metrics_publisher

log = logging.getLogger("zenav.depth")

METRICS_PERIOD_S = 1.0
ACTIVE_WINDOW_S = 2.0  # an actor that sent a frame this recently is expected to send more
POLL_S = 0.1  # worker wake-up when idle (metrics, stop)


@dataclass
class _Pending:
    """A valid request waiting for its batch, with the Query to answer."""

    query: zenoh.Query
    request: DepthRequest
    arrived: float  # time.monotonic()


def _bucket(size: int) -> str:
    """Histogram bucket of a batch size: 1, 2, 3-4, 5-8, 9-16, ..."""
    hi = 1 << (size - 1).bit_length()
    lo = hi // 2 + 1
    return f"batch_{hi}" if lo >= hi else f"batch_{lo}-{hi}"


@dataclass
class ServiceStats:
    """Counters of the service (totals since start, plus samples of the current second)."""

    frames: int = 0
    batches: int = 0
    rejected: int = 0
    reject_reasons: Counter = field(default_factory=Counter)
    batch_sizes: Counter = field(default_factory=Counter)  # size -> batches
    model_s: float = 0.0  # forward passes, in all
    wait_ms: list[float] = field(default_factory=list)  # this period, per frame
    model_ms: list[float] = field(default_factory=list)  # this period, per batch


class DepthService:
    """Batched pseudo-laser inference behind ``zenav/<run>/depth/infer``.

    Args:
        cfg: the run configuration (``[depth]`` batching and device, ``[env]`` camera
            and beams, ``run.name`` for the keys).
        session: an open Zenoh session (closed by the caller, after :meth:`close`).
        model: the depth network; moved to ``depth.device`` and set to eval mode.
        ident: the liveliness id (``alive/depth/<ident>``).
    """

    def __init__(self, cfg: RunConfig, session: zenoh.Session, model: DepthNet,
                 ident: int = 0) -> None:
        d, e = cfg.depth, cfg.env
        if d.device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("depth.device = 'cuda', but torch sees no CUDA device; "
                               "use depth.device = 'cpu'")
        self.cfg, self.session = cfg, session
        self.keys = Keys(cfg.run.name)
        self.frame_shape = (e.camera_height, e.camera_width, 3)
        self.max_batch, self.max_wait_s = d.max_batch, d.max_wait_ms / 1000.0
        self.laser = PseudoLaser(model, e.camera_hfov_deg, e.n_beams, e.range_min_m,
                                 e.range_max_m, band=d.row_band, device=d.device)
        self.laser(np.zeros(self.frame_shape, np.uint8))  # warm-up: first query pays nothing
        self._threads = torch.get_num_threads()  # the process's setting (depth.threads)
        self.stats = ServiceStats()
        self._lock = threading.Lock()  # stats and _last_seen, shared with Zenoh threads
        self._last_seen: dict[int, float] = {}
        self._queue: queue.Queue[_Pending] = queue.Queue()
        self._stop = threading.Event()
        self._period_start = time.monotonic()
        self._frames_at_period = 0
        self._metrics = metrics_publisher(session, self.keys, "depth")
        self._worker = threading.Thread(target=self._serve, name="depth-batcher", daemon=True)
        self._worker.start()
        self._queryable = session.declare_queryable(self.keys.depth_infer, self._on_query)
        self._token = declare_alive(session, self.keys, "depth", ident)

    # -- intake (Zenoh threads) ---------------------------------------------------------

    def _reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self.stats.rejected += 1
            self.stats.reject_reasons[reason] += 1
            count = self.stats.reject_reasons[reason]
        if count <= 3 or count % 1000 == 0:
            log.warning("rejected a depth request (%s, %d so far): %s", reason, count, detail)

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload
        try:
            request = decode_depth_request(payload.to_bytes() if payload is not None else b"")
        except ProtocolError as exc:
            self._reject("malformed", str(exc))
            self._finish(query, error=f"not a valid depth_request: {exc}")
            return
        rgb = request.rgb
        if rgb.shape != self.frame_shape:
            h, w, _ = self.frame_shape
            problem = (f"frame {rgb.shape[1]}x{rgb.shape[0]} (W x H) is not this run's camera "
                       f"size {w}x{h} (env.camera_width x env.camera_height)")
            self._reject("bad_frame", f"actor {request.actor_id} frame {request.frame_id}: "
                         f"{problem}")
            self._finish(query, DepthReply.failure(request.actor_id, request.frame_id, problem))
            return
        now = time.monotonic()
        with self._lock:
            self._last_seen[request.actor_id] = now
        self._queue.put(_Pending(query, request, now))

    def _finish(self, query: zenoh.Query, reply: DepthReply | None = None,
                error: str | None = None) -> None:
        """Answer (a reply, or a Zenoh error reply) and finalise one query."""
        try:
            if reply is not None:
                query.reply(self.keys.depth_infer, reply.encode())
            else:
                query.reply_err(error or "depth service error")
        except Exception as exc:  # the asker gave up or the session is closing
            log.debug("could not answer a depth query: %s", exc)
        finally:
            query.drop()

    # -- batching (worker thread) -------------------------------------------------------

    def _expected_batch(self) -> int:
        """Frames to wait for: the actors active lately (each sends one frame at a time)."""
        now = time.monotonic()
        with self._lock:
            active = sum(now - t <= ACTIVE_WINDOW_S for t in self._last_seen.values())
        return min(max(active, 1), self.max_batch)

    def _collect(self, first: _Pending) -> list[_Pending]:
        batch, target = [first], self._expected_batch()
        # from when the batch opens, not from the first frame's arrival: frames that queued
        # during the last forward pass must not close the batch before the others, who
        # just got their replies, can send their next frames
        deadline = time.monotonic() + self.max_wait_s
        while len(batch) < target:
            remaining = deadline - time.monotonic()
            try:
                batch.append(self._queue.get(timeout=remaining) if remaining > 0
                             else self._queue.get_nowait())
            except queue.Empty:
                break
        while len(batch) < self.max_batch:  # whatever else is already here
            try:
                batch.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return batch

    def _infer(self, batch: list[_Pending]) -> None:
        start = time.monotonic()
        rgb = np.stack([p.request.rgb for p in batch])
        t0 = time.perf_counter()
        try:
            ranges, disp = self.laser.infer(rgb)
        except Exception as exc:  # e.g. CUDA out of memory: fail these frames, keep serving
            log.exception("depth forward pass failed for a batch of %d", len(batch))
            for p in batch:
                self._reject("model_error", str(exc))
                self._finish(p.query, DepthReply.failure(p.request.actor_id, p.request.frame_id,
                                                         f"depth model failed: {exc}"))
            return
        model_ms = 1000.0 * (time.perf_counter() - t0)
        with self._lock:  # counted before the replies go out: an asker sees it counted
            s = self.stats
            s.frames += len(batch)
            s.batches += 1
            s.batch_sizes[len(batch)] += 1
            s.model_ms.append(model_ms)
            s.model_s += model_ms / 1000.0
            s.wait_ms.extend(1000.0 * (start - p.arrived) for p in batch)
        for p, r, row in zip(batch, ranges, disp):
            self._finish(p.query, DepthReply(p.request.actor_id, p.request.frame_id, r,
                                             model_ms=model_ms, disparity=row))

    def _serve(self) -> None:
        # OpenMP's thread count is per thread: a new thread would use every core again
        torch.set_num_threads(self._threads)
        while not self._stop.is_set():
            try:
                first = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                first = None
            if first is not None:
                self._infer(self._collect(first))
            if time.monotonic() - self._period_start >= METRICS_PERIOD_S:
                self.publish_metrics()

    # -- metrics ------------------------------------------------------------------------

    def metrics(self) -> dict[str, Any]:
        """This second's metrics (and totals); starts the next period."""
        now = time.monotonic()
        with self._lock:
            s = self.stats
            elapsed = max(now - self._period_start, 1e-9)
            values: dict[str, Any] = {
                "frames_per_s": (s.frames - self._frames_at_period) / elapsed,
                "frames": s.frames, "batches": s.batches,
                "mean_batch": s.frames / s.batches if s.batches else 0.0,
                "queue_wait_ms_mean": float(np.mean(s.wait_ms)) if s.wait_ms else 0.0,
                "queue_wait_ms_p95": float(np.percentile(s.wait_ms, 95)) if s.wait_ms else 0.0,
                "model_ms_mean": float(np.mean(s.model_ms)) if s.model_ms else 0.0,
                "model_ms_p95": float(np.percentile(s.model_ms, 95)) if s.model_ms else 0.0,
                "rejected": s.rejected, "queue_depth": self._queue.qsize(),
                "actors_active": sum(now - t <= ACTIVE_WINDOW_S for t in self._last_seen.values()),
                "max_batch": self.max_batch, "device": str(self.laser.device),
            }
            for size, count in sorted(s.batch_sizes.items()):
                key = _bucket(size)
                values[key] = values.get(key, 0) + count
            values.update({f"rejected_{k}": v for k, v in s.reject_reasons.items()})
            s.wait_ms.clear()
            s.model_ms.clear()
            self._period_start, self._frames_at_period = now, s.frames
        return values

    def publish_metrics(self) -> None:
        self._metrics.put(Metrics("depth", self.metrics()).encode())

    # -- lifetime -----------------------------------------------------------------------

    def close(self) -> None:
        """Stop taking queries, finish the batch in progress, finalise what is still
        queued without an answer (an actor's client then asks again, as when no service
        runs), publish the last metrics and undeclare everything (the session stays
        open)."""
        try:
            self._queryable.undeclare()
        except Exception:  # the session may already be closing
            pass
        self._stop.set()
        self._worker.join(timeout=30.0)
        while True:  # finalised unanswered: the askers' clients ask again (another service)
            try:
                self._queue.get_nowait().query.drop()
            except queue.Empty:
                break
        try:
            self.publish_metrics()
        except Exception:  # a closing session: the last metrics are lost, nothing else
            pass
        for thing in (self._token, self._metrics):
            try:
                thing.undeclare()
            except Exception:
                pass


def run_depth_service(config_toml: str, handle_sigint: bool = False) -> None:
    """Spawn target: serve ``depth/infer`` until SIGTERM (and Ctrl-C when standalone).

    Under ``zenav up`` SIGINT is ignored (the launcher stops its children with SIGTERM,
    in order); ``zenav depth`` alone passes ``handle_sigint=True``.
    """
    from depth_service.monodepth2_io import load_configured_model
    from protocol.config import config_from_toml
    from protocol.session import open_session

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = config_from_toml(config_toml)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, (lambda *_: stop.set()) if handle_sigint else signal.SIG_IGN)
    torch.set_num_threads(cfg.depth.threads)
    model = load_configured_model(cfg.depth)
    session = open_session(cfg, "depth")
    service = None
    try:
        service = DepthService(cfg, session, model)
        info = model.describe()
        log.info("depth service up: %s model (%s x %s input, %d parameters) on %s, "
                 "max_batch %d, max_wait %.1f ms, serving %s", info["variant"], info["width"],
                 info["height"], info["parameters"], cfg.depth.device, cfg.depth.max_batch,
                 cfg.depth.max_wait_ms, service.keys.depth_infer)
        while not stop.wait(0.5):
            pass
        s = service.stats
        log.info("depth service stopping: %d frames in %d batches, %d rejected",
                 s.frames, s.batches, s.rejected)
    finally:
        if service is not None:
            service.close()
        session.close()


__all__ = ["DepthService", "ServiceStats", "run_depth_service", "ACTIVE_WINDOW_S"]
