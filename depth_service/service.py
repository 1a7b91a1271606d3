"""The depth service: camera frames from every actor -> pseudo-laser ranges, batched.

It serves the queryable ``zenav/<run>/depth/infer`` (query ``depth_request``, reply
``depth_reply``, see protocol/MESSAGES.md). Dynamic batching, as inference servers do it:

1. intake, on the Zenoh thread that receives the query: decode and validate. A payload
   that is not a ``depth_request`` gets a Zenoh error reply; a request whose frame is not
   this run's camera size (``camera.width`` x ``camera.height``) gets a
   ``depth_reply`` with ``error`` set. Both are counted per reason and logged now and
   then. A valid request joins the pending list *with its Query object*. The intake
   never waits for the model: while a forward pass runs (torch releases the GIL) the
   next batch is received and decoded here, and the worker is woken only when the
   batch it waits for is complete (not once per frame).
2. one worker thread runs the model. As soon as the model is free it takes what is
   pending, without waiting, unless an actor that is expected *soon* is still missing:
   an actor waits for its reply before it sends its next frame, so the service learns
   each actor's turnaround (reply sent -> its next frame here; the low quartile of its
   latest eight, so that jitter does not cut the wait short) and, while the batch is
   not full, waits for the actors in flight whose next frame is predicted before
   ``depth.max_wait_ms`` from when the batch opened (a waited-for frame shares the
   batch's fixed cost instead of paying a forward pass of its own). It never waits past
   that deadline, nor for an actor predicted later (one that steps its simulation for
   longer), nor again for one a batch already waited for in vain (an episode reset, a
   stall, a dead actor) until it sends. A batch holds at most ``depth.max_batch``
   frames. The worker sleeps while it waits.
3. one forward pass (:class:`~depth_service.pseudo_laser.PseudoLaser`, in
   ``torch.inference_mode``, on ``depth.device``) for the whole batch (frames copied
   into one reused input buffer); each query gets its own ranges and disparity row,
   replied from the worker thread at once, and is then finalised with ``Query.drop()``.
   (zenoh-python 1.10 lets a Query be answered later from any thread; the actor's
   client takes the first reply without waiting for the final.)

Every second it publishes ``metrics/depth``: frames/s, totals, a batch-size histogram
(power-of-two buckets), queue wait (arrival -> forward pass), batch fill time (batch
opened -> forward pass), model time (mean / p95 over the second) and the model's busy
fraction, rejections per reason, queue depth and active actors. It holds the liveliness
token ``alive/depth/<ident>``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import zenoh

from deploy.runtime.config import RunConfig, config_from_toml
from deploy.runtime.session import (
    declare_alive,
    metrics_publisher,
    open_session,
    role_stop_event,
)
from depth_service.model import DepthNet
from depth_service.monodepth2_io import load_configured_model
from depth_service.pseudo_laser import PseudoLaser
from protocol.keys import Keys
from protocol.messages import (
    DepthReply,
    DepthRequest,
    Metrics,
    ProtocolError,
    decode_depth_request,
)

log = logging.getLogger("zenav.depth")

METRICS_PERIOD_S = 1.0
ACTIVE_WINDOW_S = 2.0  # metrics: an actor that sent a frame this recently is active
FORGET_S = 60.0  # an actor silent this long is forgotten (its turnaround too)
POLL_S = 0.1  # worker wake-up when idle (metrics, stop)
TURNAROUND_SAMPLES = 8  # an actor's turnaround estimate: low quartile of its latest samples


@dataclass
class _Pending:
    """A valid request waiting for its batch, with the Query to answer."""

    query: zenoh.Query
    request: DepthRequest
    arrived: float  # time.monotonic()


@dataclass
class _Asker:
    """What the service knows of one actor's rhythm (guarded by the service's lock)."""

    last_seen: float  # its latest frame's arrival
    replied_at: float | None = None  # its latest answer went out; None: a frame is pending
    missed: bool = False  # a batch waited for its next frame in vain: not waited for again
    samples: deque = field(default_factory=lambda: deque(maxlen=TURNAROUND_SAMPLES))
    turnaround_s: float = 0.0  # reply -> next frame, low quartile of the samples (0: none)

    def arrived(self, now: float) -> None:
        if self.replied_at is not None:  # its answer -> this frame
            self.samples.append(now - self.replied_at)
            self.turnaround_s = sorted(self.samples)[(len(self.samples) - 1) // 4]
        self.last_seen, self.replied_at, self.missed = now, None, False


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
    fill_ms: list[float] = field(default_factory=list)  # this period, per batch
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
        d, e = cfg.depth, cfg
        if d.device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("depth.device = 'cuda', but torch sees no CUDA device; "
                               "use depth.device = 'cpu'")
        self.cfg, self.session = cfg, session
        self.keys = Keys(cfg.run.name)
        self.frame_shape = (e.camera.height, e.camera.width, 3)
        self.max_batch, self.max_wait_s = d.max_batch, d.max_wait_ms / 1000.0
        self.laser = PseudoLaser.from_config(model, cfg)
        self.laser(np.zeros(self.frame_shape, np.uint8))  # warm-up: first query pays nothing
        self._threads = torch.get_num_threads()  # the process's setting (depth.threads)
        self._inputs = np.zeros((0, *self.frame_shape), np.uint8)  # reused batch buffer
        self.stats = ServiceStats()
        # one lock for the stats, the pending frames and the askers; the condition wakes
        # the worker when len(_pending) reaches _wake_at
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._pending: list[_Pending] = []
        self._wake_at = 1
        self._askers: dict[int, _Asker] = {}
        self._stop = threading.Event()
        self._period_start = time.monotonic()
        self._frames_at_period = 0
        self._model_s_at_period = 0.0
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
                       f"size {w}x{h} (camera.width x camera.height)")
            self._reject("bad_frame", f"actor {request.actor_id} frame {request.frame_id}: "
                         f"{problem}")
            self._finish(query, DepthReply.failure(request.actor_id, request.frame_id, problem))
            return
        now = time.monotonic()
        with self._lock:
            asker = self._askers.get(request.actor_id)
            if asker is None:
                self._askers[request.actor_id] = _Asker(now)
            else:
                asker.arrived(now)
            self._pending.append(_Pending(query, request, now))
            if len(self._pending) >= self._wake_at:
                self._ready.notify()

    def _answer(self, query: zenoh.Query, reply: DepthReply | None = None,
                error: str | None = None) -> None:
        """Answer one query (a reply, or a Zenoh error reply), not finalising it."""
        try:
            if reply is not None:
                query.reply(self.keys.depth_infer, reply.encode())
            else:
                query.reply_err(error or "depth service error")
        except zenoh.ZError as exc:  # the asker gave up or the session is closing
            log.debug("could not answer a depth query: %s", exc)

    def _finish(self, query: zenoh.Query, reply: DepthReply | None = None,
                error: str | None = None) -> None:
        """Answer and finalise one query."""
        try:
            self._answer(query, reply, error)
        finally:
            query.drop()

    # -- batching (worker thread) -------------------------------------------------------

    def _coming(self, deadline: float) -> list[_Asker]:
        """Actors in flight (answered, next frame not here yet) whose next frame is
        predicted before ``deadline``: the reply time plus the low quartile of the actor's
        latest turnarounds (so that jitter does not cut the wait short; 0 while not known
        yet). An actor a batch already waited for in vain (an episode reset, a stall, a
        dead actor) is not waited for again until it sends. Called with the lock held."""
        return [a for a in self._askers.values() if a.replied_at is not None
                and not a.missed and a.replied_at + a.turnaround_s <= deadline]

    def _next_batch(self) -> tuple[list[_Pending], float]:
        """The next batch (empty after an idle ``POLL_S`` or on stop) and when it opened."""
        with self._ready:
            if not self._pending:
                self._wake_at = 1
                self._ready.wait(POLL_S)
                if not self._pending or self._stop.is_set():
                    return [], 0.0
            opened = now = time.monotonic()
            # from when the batch opens, not from the first frame's arrival: frames that
            # queued during the last forward pass must not close the batch before the
            # others, who just got their replies, can send their next frames
            deadline = opened + self.max_wait_s
            while len(self._pending) < self.max_batch and not self._stop.is_set():
                coming = self._coming(deadline)
                want = min(len(self._pending) + len(coming), self.max_batch)
                if want <= len(self._pending):
                    break
                if now >= deadline:  # waited in vain for these: not again until they send
                    for a in coming:
                        a.missed = True
                    break
                self._wake_at = want
                self._ready.wait(deadline - now)
                now = time.monotonic()
            self._wake_at = 1
            batch = self._pending[:self.max_batch]
            del self._pending[:self.max_batch]
        return batch, opened

    def _infer(self, batch: list[_Pending], opened: float) -> None:
        start = time.monotonic()
        n = len(batch)
        if len(self._inputs) < n:
            self._inputs = np.empty((n, *self.frame_shape), np.uint8)
        rgb = np.stack([p.request.rgb for p in batch], out=self._inputs[:n])
        t0 = time.perf_counter()
        try:
            ranges, disp = self.laser.infer(rgb)
        except Exception as exc:  # e.g. CUDA out of memory: fail these frames, keep serving
            log.exception("depth forward pass failed for a batch of %d", n)
            with self._lock:
                self._answered(batch, time.monotonic())
            for p in batch:
                self._reject("model_error", str(exc))
                self._finish(p.query, DepthReply.failure(p.request.actor_id, p.request.frame_id,
                                                         f"depth model failed: {exc}"))
            return
        model_ms = 1000.0 * (time.perf_counter() - t0)
        replies = []
        for p, r, row in zip(batch, ranges, disp):
            try:
                replies.append(DepthReply(p.request.actor_id, p.request.frame_id, r,
                                          model_ms=model_ms, disparity=row))
            except ProtocolError as exc:  # e.g. a NaN out of the model: say so, go on
                self._reject("bad_output", str(exc))
                replies.append(DepthReply.failure(p.request.actor_id, p.request.frame_id,
                                                  f"depth model gave no valid ranges: {exc}"))
        with self._lock:  # counted before the replies go out: an asker sees it counted
            s = self.stats
            s.frames += n
            s.batches += 1
            s.batch_sizes[n] += 1
            s.model_ms.append(model_ms)
            s.model_s += model_ms / 1000.0
            s.fill_ms.append(1000.0 * (start - opened))
            s.wait_ms.extend(1000.0 * (start - p.arrived) for p in batch)
            self._answered(batch, time.monotonic())
        # every answer first, then the finals: an actor needs only its answer (its
        # client takes it as it arrives), so none waits for the others' finals
        try:
            for p, reply in zip(batch, replies):
                self._answer(p.query, reply)
        finally:
            for p in batch:
                p.query.drop()

    def _answered(self, batch: list[_Pending], now: float) -> None:
        """Note that these actors' answers go out now (before they do: an actor's next
        frame can come back before the last reply of the batch is sent). Called with the
        lock held."""
        for p in batch:
            asker = self._askers.get(p.request.actor_id)
            if asker is not None and asker.replied_at is None:
                asker.replied_at = now

    def _serve(self) -> None:
        # OpenMP's thread count is per thread: a new thread would use every core again
        torch.set_num_threads(self._threads)
        while not self._stop.is_set():
            try:
                batch, opened = self._next_batch()
                if batch:
                    self._infer(batch, opened)
                if time.monotonic() - self._period_start >= METRICS_PERIOD_S:
                    self.publish_metrics()
            except Exception:  # never leave the askers without a worker
                log.exception("depth service worker: unexpected error (going on)")
                time.sleep(POLL_S)

    # -- metrics ------------------------------------------------------------------------

    def metrics(self) -> dict[str, Any]:
        """This second's metrics (and totals); starts the next period."""
        now = time.monotonic()
        with self._lock:
            s = self.stats
            elapsed = max(now - self._period_start, 1e-9)

            def mean(xs: list[float]) -> float:
                return float(np.mean(xs)) if xs else 0.0

            def p95(xs: list[float]) -> float:
                return float(np.percentile(xs, 95)) if xs else 0.0

            values: dict[str, Any] = {
                "frames_per_s": (s.frames - self._frames_at_period) / elapsed,
                "frames": s.frames, "batches": s.batches,
                "mean_batch": s.frames / s.batches if s.batches else 0.0,
                "queue_wait_ms_mean": mean(s.wait_ms), "queue_wait_ms_p95": p95(s.wait_ms),
                "batch_fill_ms_mean": mean(s.fill_ms), "batch_fill_ms_p95": p95(s.fill_ms),
                "model_ms_mean": mean(s.model_ms), "model_ms_p95": p95(s.model_ms),
                "model_busy_frac": min((s.model_s - self._model_s_at_period) / elapsed, 1.0),
                "rejected": s.rejected, "queue_depth": len(self._pending),
                "actors_active": sum(now - a.last_seen <= ACTIVE_WINDOW_S
                                     for a in self._askers.values()),
                "max_batch": self.max_batch, "device": str(self.laser.device),
            }
            for size, count in sorted(s.batch_sizes.items()):
                key = _bucket(size)
                values[key] = values.get(key, 0) + count
            values.update({f"rejected_{k}": v for k, v in s.reject_reasons.items()})
            for ident in [i for i, a in self._askers.items()
                          if a.replied_at is not None and now - a.last_seen > FORGET_S]:
                del self._askers[ident]
            s.wait_ms.clear()
            s.fill_ms.clear()
            s.model_ms.clear()
            self._period_start, self._frames_at_period = now, s.frames
            self._model_s_at_period = s.model_s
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
        except zenoh.ZError as exc:  # the session may already be closing
            log.debug("depth/infer queryable: %s", exc)
        self._stop.set()
        with self._ready:
            self._ready.notify_all()
        self._worker.join(timeout=30.0)
        with self._lock:  # finalised unanswered: the askers' clients ask again (another service)
            left, self._pending = self._pending, []
        for p in left:
            p.query.drop()
        try:
            self.publish_metrics()
        except zenoh.ZError as exc:  # a closing session: the last metrics are lost
            log.debug("last depth metrics not published: %s", exc)
        for thing in (self._token, self._metrics):
            try:
                thing.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)


def run_depth_service(config_toml: str, handle_sigint: bool = False) -> None:
    """Spawn target: serve ``depth/infer`` until SIGTERM (and Ctrl-C when standalone).

    Under ``zenav up`` SIGINT is ignored (the launcher stops its children with SIGTERM,
    in order); ``zenav depth`` alone passes ``handle_sigint=True``.
    """
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = config_from_toml(config_toml)
    stop = role_stop_event(handle_sigint)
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


__all__ = ["ACTIVE_WINDOW_S", "DepthService", "ServiceStats", "run_depth_service"]
