"""The actor's side of the depth service: a :class:`~actors.sensors.DepthBackend` that
asks ``zenav/<run>/depth/infer`` for the pseudo-laser of each camera frame.

When the service does not answer (no depth service on the network yet, one that
stopped with the frame still queued, or no reply within ``depth.timeout_s``) the client
logs a clear line ("depth service not answering; waiting"), waits and asks again with
the same frame, for as long as it takes: an observation is never invented. A ``stop`` event ends the wait (it raises
:class:`DepthServiceStopped`) so that the actor can still shut down. A reply that says
the frame is bad, or that does not fit this run (another number of beams), raises
:class:`DepthServiceError`: asking again would give the same answer.

Each frame costs one Zenoh round trip on top of the service's batch, so the client keeps
that short: one :class:`zenoh.Querier` declared once (not one per frame, as
``Session.get`` does), no reply consolidation, and the first reply is taken as it
arrives (a consolidating ``get`` holds it back until the service's final message).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from deploy.runtime.config import RunConfig
from protocol.keys import Keys
from protocol.messages import DepthRequest, ProtocolError, decode_depth_reply

log = logging.getLogger("zenav.depth_client")

RETRY_INTERVAL_S = 0.5  # at most one query per this long while the service is missing
ZENOH_TIMEOUT = "Timeout"  # the error reply Zenoh gives a query whose timeout expired
STILL_WAITING_LOG_S = 30.0


class DepthServiceError(RuntimeError):
    """The depth service answered, but not with usable ranges for this frame."""


class DepthServiceStopped(RuntimeError):
    """The stop event was set while waiting for the depth service."""


class DepthServiceClient:
    """Pseudo-laser ranges from the depth service, one synchronous query per frame.

    Args:
        session: the actor's open Zenoh session.
        cfg: the run configuration (``run.name``, ``depth.timeout_s``, ``env.n_beams``).
        actor_id: stamped on every request (the service batches across actors by it).
        stop: when set, a wait for the service ends with :class:`DepthServiceStopped`.
        retry_interval_s: shortest time between two queries while there is no answer.

    Counters (:meth:`stats`): ``queries``, ``replies``, ``retries`` (queries without an
    answer), ``timeouts`` (of those, the ones that waited the full timeout),
    ``waited_s`` (time spent without an answer), ``round_trip_ms`` (mean of answered
    queries), ``model_ms`` (the last batch's forward pass).
    """

    def __init__(self, session: zenoh.Session, cfg: RunConfig, actor_id: int,
                 stop: threading.Event | None = None,
                 retry_interval_s: float = RETRY_INTERVAL_S) -> None:
        self.session, self.actor_id, self.stop = session, int(actor_id), stop
        self.key = Keys(cfg.run.name).depth_infer
        self.timeout_s = cfg.depth.timeout_s
        self._querier = session.declare_querier(
            self.key, consolidation=zenoh.ConsolidationMode.NONE, timeout=self.timeout_s)
        self.n_beams = cfg.env.n_beams
        self.retry_interval_s = retry_interval_s
        self.frame_id = 0
        self.queries = self.replies = self.retries = self.timeouts = 0
        self.waited_s = 0.0
        self.model_ms = 0.0
        self._round_trip_s = 0.0

    def ranges(self, rgb: np.ndarray, depth_gt: np.ndarray | None = None) -> np.ndarray:
        """float32 (n,) pseudo-laser ranges (m, right to left) of one (H, W, 3) uint8
        frame; ``depth_gt`` is ignored (the service sees only the image). Blocks until
        the service answers."""
        frame_id = self.frame_id
        self.frame_id += 1
        payload = DepthRequest(self.actor_id, frame_id, np.ascontiguousarray(rgb)).encode()
        missing_since: float | None = None
        last_log = 0.0
        while True:
            if self.stop is not None and self.stop.is_set():
                raise DepthServiceStopped(f"actor {self.actor_id}: stopped while waiting for "
                                          f"the depth service (frame {frame_id})")
            t0 = time.monotonic()
            self.queries += 1
            answer = self._ask(payload, frame_id)
            now = time.monotonic()
            if answer is not None:
                ranges = self._check(answer, frame_id)
                self.replies += 1
                self._round_trip_s += now - t0
                if missing_since is not None:
                    log.info("actor %d: depth service answering again after %.1f s",
                             self.actor_id, now - missing_since)
                return ranges
            self.retries += 1
            timed_out = now - t0 >= 0.9 * self.timeout_s
            self.timeouts += timed_out
            if missing_since is None or now - last_log >= STILL_WAITING_LOG_S:
                why = (f"no reply within depth.timeout_s = {self.timeout_s:g} s" if timed_out
                       else "no depth service serves it")
                log.warning("actor %d: depth service not answering on %s (%s); waiting%s",
                            self.actor_id, self.key, why,
                            "" if missing_since is None else
                            f" (for {now - missing_since:.0f} s, {self.retries} retries so far)")
                last_log = now
            if missing_since is None:
                missing_since = t0
            pause = self.retry_interval_s - (time.monotonic() - t0)
            if pause > 0:
                if self.stop is not None:
                    self.stop.wait(pause)
                else:
                    time.sleep(pause)
            self.waited_s += time.monotonic() - t0

    def _ask(self, payload: bytes, frame_id: int) -> bytes | None:
        """The first reply's payload; None when no service answered within the timeout
        (or none serves the key). An error reply from the service (the request was not
        valid) raises DepthServiceError; the error Zenoh itself delivers when the timeout
        expires is no answer."""
        for reply in self._querier.get(payload=payload):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            why = reply.err.payload.to_string() if reply.err is not None else "unknown error"
            # Zenoh's own timeout error: from this session (no replier) or from the
            # router or service session on the way (replier id 0, payload "Timeout")
            if reply.replier_id is None or why == ZENOH_TIMEOUT:
                return None
            raise DepthServiceError(f"actor {self.actor_id}: depth service refused frame "
                                    f"{frame_id}: {why}")
        return None

    def _check(self, payload: bytes, frame_id: int) -> np.ndarray:
        try:
            reply = decode_depth_reply(payload)
        except ProtocolError as exc:
            raise DepthServiceError(f"actor {self.actor_id}: unreadable depth reply: {exc}") from None
        if reply.error is not None:
            raise DepthServiceError(f"actor {self.actor_id}: depth service could not process "
                                    f"frame {frame_id}: {reply.error}")
        if (reply.actor_id, reply.frame_id) != (self.actor_id, frame_id):
            raise DepthServiceError(f"actor {self.actor_id}: depth reply for actor "
                                    f"{reply.actor_id} frame {reply.frame_id}, asked for "
                                    f"frame {frame_id}")
        if reply.ranges.shape != (self.n_beams,):
            raise DepthServiceError(f"actor {self.actor_id}: depth service sent "
                                    f"{reply.ranges.shape[0]} ranges, env.n_beams is "
                                    f"{self.n_beams} (is it running with this run's config?)")
        self.model_ms = reply.model_ms
        return reply.ranges

    def stats(self) -> dict[str, float | int]:
        """The counters (see the class docstring) as plain values."""
        return {"queries": self.queries, "replies": self.replies, "retries": self.retries,
                "timeouts": self.timeouts, "waited_s": self.waited_s,
                "round_trip_ms": 1000.0 * self._round_trip_s / self.replies if self.replies else 0.0,
                "model_ms": self.model_ms}

    def close(self) -> None:
        """Undeclare the querier (closing the session does it too)."""
        try:
            self._querier.undeclare()
        except zenoh.ZError:  # already undeclared, or the session is closed
            pass


__all__ = ["DepthServiceClient", "DepthServiceError", "DepthServiceStopped"]
