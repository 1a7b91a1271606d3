"""Zenoh sessions, publishers and liveliness for every zenav role, from the run config.

Findings about zenoh-python 1.10 that shape this module (each is exercised in
tests/test_session.py):

- A router runs in-process: ``zenoh.open(config)`` with ``mode: "router"`` and
  ``listen/endpoints``; the returned Session *is* the router (it routes for as long as it
  is open) and may also publish / subscribe. ``session.close()`` stops it.
- A *peer* only exchanges data with peers it connects to directly (the router gossips
  their addresses but does not forward between peers), so a peer must listen: loopback
  ``tcp/127.0.0.1:0`` when every connect endpoint is on this host, else Zenoh's default.
  Peers keep talking while the router is down. A *client* sends everything through the
  router; ``open`` fails at once (ZError) if no connect endpoint answers (hence
  ``open_session(..., wait_s=...)``, which retries). Both reconnect by themselves when the
  router comes back: Zenoh retries the connect endpoints with a back-off (default 1 s
  doubling to 4 s; zenav sets :data:`CONNECT_RETRY`, 0.25 s to 1 s, so a restarted
  router is rejoined within about a second). Declarations (subscribers, queryables,
  liveliness tokens) are re-announced on the new link; what was published while no
  router was reachable is gone (transitions: a sequence gap the learner counts).
- A link that carries no traffic for the lease (10 s) is dropped, and a BLOCK publisher
  that cannot send for ``wait_before_close`` (5 s) closes its link: a network cut longer
  than that costs a reconnect, a shorter one only delays.
- Subscribers / queryables declared with a Python callback stay active after their
  Python object is dropped; they end with ``undeclare()`` or ``session.close()``. A
  liveliness token is the opposite: dropping its object undeclares it, so keep it.
  Callbacks run on Zenoh threads: keep them short, never close a session inside one.
- Close order: clients and peers first, the router last (else they log reconnect
  attempts until closed). ``close()`` is idempotent and quick (milliseconds).

Quality of service per key kind (see MESSAGES.md): transitions and episodes are
reliable with BLOCK congestion control (a full queue slows the actor, nothing is lost);
weights are reliable with DROP at DATA_HIGH priority (a slow actor must not stall the
learner's broadcast, a newer version always follows and ``weights/latest`` answers);
metrics are reliable, DROP, DATA_LOW; the learner's receipts (``receipts``, the actors'
rate-limiter credit, small and frequent) are reliable, DROP, INTERACTIVE_LOW
and express, so a queue of transitions or weights never delays them. Express (no
batching) is off everywhere else: batching is what gives the throughput.
"""

from __future__ import annotations

import _thread
import collections
import ipaddress
import json
import logging
import os
import queue
import re
import signal
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from protocol.codec import ProtocolError
from deploy.runtime.config import ConfigError, RunConfig, ZenohSection
from protocol.keys import Keys, check_name

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a router listens when neither ``listen``, ``zenoh.listen`` nor the config file
says (loopback)."""

CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""Reconnection back-off of clients and peers (``connect/retry``) unless the config file
sets one."""

ROUTER_WAIT_S = 60.0
"""How long a standalone role waits for its router to answer before it gives up."""

ENCODING = "application/msgpack"
"""Zenoh encoding stamped on every zenav publication."""

def _qos(congestion: zenoh.CongestionControl, priority: zenoh.Priority,
         express: bool = False) -> dict[str, Any]:
    return {"reliability": zenoh.Reliability.RELIABLE, "express": express,
            "congestion_control": congestion, "priority": priority}


QOS: dict[str, dict[str, Any]] = {
    "transitions": _qos(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA),
    "episodes": _qos(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA),
    "weights": _qos(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_HIGH),
    "metrics": _qos(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_LOW),
    "receipts": _qos(zenoh.CongestionControl.DROP, zenoh.Priority.INTERACTIVE_LOW,
                     express=True),
}
"""Publisher settings (keyword arguments of ``Session.declare_publisher``) per key kind."""

PeerCallback = Callable[[str, "int | str"], None]

log = logging.getLogger("zenav.session")


def _section(cfg: RunConfig | ZenohSection) -> ZenohSection:
    return cfg.zenoh if isinstance(cfg, RunConfig) else cfg


def _is_loopback(endpoint: str) -> bool:
    """True for ``tcp/127.0.0.1:7447``, ``tls/localhost:1``, ``tcp/[::1]:7447`` ..."""
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def stop_on_signals(stop: threading.Event, signals: tuple[int, ...]) -> dict[int, Any]:
    """Set ``stop`` when one of ``signals`` arrives; returns the previous handlers.

    Python runs a signal handler on the main thread between two bytecodes, possibly
    while that thread holds ``stop``'s internal lock (inside ``stop.wait`` or
    ``stop.set``, which the roles' main loops call all the time). A handler calling
    ``stop.set()`` there would wait for that lock forever (a double SIGTERM, systemd's
    plus a launcher's, hung ``zenav up`` that way). So the handler only starts a bare
    thread (``_thread``: no Python-level lock taken) that sets ``stop`` once the main
    thread lets go of the lock."""
    def handler(signum: int, frame: Any) -> None:
        _thread.start_new_thread(stop.set, ())

    return {s: signal.signal(s, handler) for s in signals}


def role_stop_event(handle_sigint: bool) -> threading.Event:
    """The stop event of a role's process, set by SIGTERM, and by Ctrl-C when the role
    runs alone (``handle_sigint``). Under a launcher SIGINT is ignored: on Ctrl-C the
    launcher stops its children with SIGTERM, in order, so each can flush first."""
    stop = threading.Event()
    if not handle_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop_on_signals(stop, (signal.SIGTERM, signal.SIGINT) if handle_sigint
                    else (signal.SIGTERM,))
    return stop


def _config_file(path: str) -> zenoh.Config:
    """The Zenoh configuration in the JSON5 file at ``path``; a one-line ConfigError when
    it is missing, not a file or not a valid Zenoh configuration."""
    where = f"zenoh.config_file {path!r}"
    if not os.path.exists(path):
        raise ConfigError(f"{where}: no such file")
    if not os.path.isfile(path):
        raise ConfigError(f"{where}: not a file")
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:  # invalid JSON5 or an unknown / ill-typed Zenoh key
        text = str(exc)
        # A JSON5 syntax error draws the line with a caret: keep its position and reason.
        syntax = re.search(r"-->\s*(\d+:\d+).*?=\s*([^\n]+)", text, re.DOTALL)
        detail = (f"JSON5 syntax error at line:column {syntax[1]}: {one_line(syntax[2])}"
                  if syntax else one_line(text))
        raise ConfigError(f"{where}: not a valid Zenoh configuration: {detail}") from None


def one_line(text: str, limit: int = 300) -> str:
    """``text`` (a Zenoh error: several lines, a Rust source location) as one short line."""
    text = _RUST_LOCATION.sub("", text)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit] + "..."


_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def zenoh_config(cfg: RunConfig | ZenohSection, role: str,
                 listen: list[str] | None = None) -> zenoh.Config:
    """The Zenoh configuration of one process of ``role`` (``router``, ``learner``,
    ``actor``, ``depth``, ``recorder``, ...).

    ``zenoh.config_file`` (JSON5: TLS, access control, tuning) is loaded first; on top:
    ``mode`` (``router`` for role router, else ``zenoh.mode``), connect endpoints
    (``zenoh.connect``; not for the router, whose router-to-router links belong in the
    config file), listen endpoints (``listen``, else for the router ``zenoh.listen``, the
    config file's or :data:`DEFAULT_ROUTER_ENDPOINT`; for a peer loopback when it only
    connects to this host), multicast scouting (``zenoh.multicast_scouting``, off by
    default), Zenoh shared memory (``zenoh.shared_memory``, off by default) and,
    for clients and peers, :data:`CONNECT_RETRY` unless the file has one.

    Shared memory is off by default because zenoh 1.10's transport optimisation puts
    every payload over 3 KB between processes of one host through a 16 MiB ``/dev/shm``
    pool per publishing process, and the router and the subscribers keep each such pool mapped
    after its process is gone: about 17 MB more resident memory in both for every
    actor (re)start (bench/session_churn.py). Loopback TCP carries the same traffic.
    """
    z = _section(cfg)
    check_name("role", role)
    if z.config_file:
        conf = _config_file(z.config_file)
    else:
        conf = zenoh.Config()
    mode = "router" if role == "router" else z.mode
    conf.insert_json5("mode", json.dumps(mode))
    if mode == "router":
        file_listen = z.config_file and isinstance(
            json.loads(conf.get_json("listen/endpoints")), list)
        listen = listen or z.listen or (None if file_listen else [DEFAULT_ROUTER_ENDPOINT])
    else:
        if json.loads(conf.get_json("connect/retry")) is None:
            conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        if z.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(z.connect)))
        if listen is None and mode == "peer" and z.connect and all(
                map(_is_loopback, z.connect)):
            listen = ["tcp/127.0.0.1:0"]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(z.shared_memory))
    return conf


def open_session(cfg: RunConfig | ZenohSection, role: str,
                 listen: list[str] | None = None, wait_s: float = 0.0) -> zenoh.Session:
    """Open the Zenoh session of ``role``; a clear ConnectionError if it cannot.

    A client whose router does not answer fails at once unless ``wait_s`` > 0: then it
    tries again every second (logging every 10 s) for up to ``wait_s`` seconds, so roles
    started before their router (systemd, a rebooting router machine) come up by
    themselves."""
    conf = zenoh_config(cfg, role, listen)
    deadline = time.monotonic() + wait_s
    last_log = time.monotonic()
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            z = _section(cfg)
            error = (f"{role}: cannot open a zenoh session (mode "
                     f"{'router' if role == 'router' else z.mode}, connect {z.connect}, "
                     f"listen {listen}): {one_line(str(exc))}")
            if role == "router" or time.monotonic() + 1.0 > deadline:
                raise ConnectionError(error) from None
            if time.monotonic() - last_log >= 10.0:
                log.warning("%s: waiting for a router at %s", role, ", ".join(z.connect))
                last_log = time.monotonic()
            time.sleep(1.0)
            conf = zenoh_config(cfg, role, listen)  # open() consumed the config


def start_router(listen: list[str] | None,
                 cfg: RunConfig | ZenohSection | None = None) -> zenoh.Session:
    """A Zenoh router in this process, listening on ``listen`` (e.g.
    ``["tcp/127.0.0.1:7447"]``; None: ``zenoh.listen``, the config file's, else
    :data:`DEFAULT_ROUTER_ENDPOINT`); it routes until the returned session is closed."""
    return open_session(cfg if cfg is not None else ZenohSection(), "router", listen)


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (for tests / zenav up)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def declare_publisher(session: zenoh.Session, key: str, kind: str) -> zenoh.Publisher:
    """A publisher on ``key`` with the :data:`QOS` of ``kind``."""
    if kind not in QOS:
        raise ValueError(f"publisher kind {kind!r} is not one of {sorted(QOS)}")
    return session.declare_publisher(key, encoding=zenoh.Encoding(ENCODING), **QOS[kind])


def transitions_publisher(session: zenoh.Session, keys: Keys, actor_id: int
                          ) -> zenoh.Publisher:
    """Reliable, blocking publisher of an actor's TransitionBatch messages."""
    return declare_publisher(session, keys.transitions(actor_id), "transitions")


def episodes_publisher(session: zenoh.Session, keys: Keys, actor_id: int
                       ) -> zenoh.Publisher:
    """Reliable, blocking publisher of an actor's EpisodeStats messages."""
    return declare_publisher(session, keys.episodes(actor_id), "episodes")


def weights_publisher(session: zenoh.Session, keys: Keys) -> zenoh.Publisher:
    """Reliable, dropping, high-priority publisher of the learner's PolicyWeights."""
    return declare_publisher(session, keys.weights, "weights")


def metrics_publisher(session: zenoh.Session, keys: Keys, component: str
                      ) -> zenoh.Publisher:
    """Reliable, dropping, low-priority publisher of ``component``'s Metrics."""
    return declare_publisher(session, keys.metrics(component), "metrics")


def receipts_publisher(session: zenoh.Session, keys: Keys) -> zenoh.Publisher:
    """Reliable, dropping, express, interactive-priority publisher of the learner's
    Receipts (delivery receipts and rate-limiter credit) on ``receipts``."""
    return declare_publisher(session, keys.receipts, "receipts")


UNANNOUNCED_BATCHES = 10_000
"""Batches of senders holding no liveliness token the learner's subscriber holds at most
(beyond, they are dropped and counted)."""
UNANNOUNCED_BYTES = 128 * 2**20
"""Payload bytes of such batches it holds at most."""


class TransitionsSubscriber:
    """The learner's ``transitions/*``: queues between Zenoh's receive thread and the
    learner's loop (:meth:`try_recv`) that a flood cannot use to stall that thread.

    One receive thread serves everything a session gets over its link (liveliness,
    queries, keep-alives). Zenoh's own FIFO handler blocks it while the queue is full:
    the back-pressure that holds the actors back, but also what let 20,000 junk puts on
    ``transitions/77`` hold the learner's link for seconds (its receipts and metrics
    stopped, an actor saw it leave).

    Here a batch of an actor that holds a liveliness token (``alive/actor/<id>``) goes
    to a small queue of ``capacity`` that waits for room (back-pressure, nothing lost,
    as before). A batch of any other sender (a made-up id, or an actor whose token is
    still on its way) goes, without waiting, to a second queue that holds at most
    :data:`UNANNOUNCED_BATCHES` batches and :data:`UNANNOUNCED_BYTES`, and is drained
    only when the first is empty: a burst is taken and validated like any batch, a
    flood fills it and the rest is dropped (:attr:`dropped`), and the receive thread
    never waits for either. An id's batches stay in the second queue while any of its
    earlier ones are still there, so each actor's batches reach the learner in order.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, capacity: int) -> None:
        self.keys, self.capacity = keys, capacity
        self.dropped = 0  # batches of senders without a token, dropped: the queue was full
        self._queue: queue.Queue = queue.Queue(capacity)
        self._closed = threading.Event()
        self._lock = threading.Lock()  # the second queue and its counts
        self._unannounced: collections.deque[tuple[str, int, zenoh.Sample]] = (
            collections.deque())
        self._held: collections.Counter[str] = collections.Counter()  # id -> batches
        self._bytes = 0
        self._watcher = AliveWatcher(session, keys, "actor")
        self._subscriber = session.declare_subscriber(keys.transitions_all, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        announced = ident.isdigit() and self._watcher.is_alive("actor", int(ident))
        with self._lock:
            second = not announced or self._held[ident] > 0  # (keeps an id's order)
            if second:
                size = len(sample.payload)
                if (len(self._unannounced) >= UNANNOUNCED_BATCHES
                        or self._bytes + size > UNANNOUNCED_BYTES):
                    self.dropped += 1
                    dropped = self.dropped
                else:
                    self._unannounced.append((ident, size, sample))
                    self._held[ident] += 1
                    self._bytes += size
                    return
        if second:
            if dropped in (1, 10, 100) or dropped % 10_000 == 0:
                log.warning("dropped %d transition batches of senders holding no "
                            "liveliness token (the latest on %s): their queue was full",
                            dropped, sample.key_expr)
            return
        while not self._closed.is_set():  # wait for room: back-pressure
            try:
                self._queue.put(sample, timeout=0.1)
                return
            except queue.Full:
                continue

    def try_recv(self) -> zenoh.Sample | None:
        """The oldest queued sample of an actor holding a token, else the oldest of the
        others, or None when there is none."""
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            pass
        with self._lock:
            if not self._unannounced:
                return None
            ident, size, sample = self._unannounced.popleft()
            self._held[ident] -= 1
            if not self._held[ident]:
                del self._held[ident]
            self._bytes -= size
            return sample

    def undeclare(self) -> None:
        self._closed.set()  # a callback waiting for room gives up
        self._subscriber.undeclare()
        self._watcher.undeclare()


def transitions_subscriber(session: zenoh.Session, keys: Keys, capacity: int
                           ) -> TransitionsSubscriber:
    """The learner's :class:`TransitionsSubscriber` on ``transitions/*``."""
    return TransitionsSubscriber(session, keys, capacity)


def wait_for(condition: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``condition`` until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def wait_for_router(session: zenoh.Session, timeout_s: float) -> bool:
    """True once the session is connected to at least one router."""
    return wait_for(lambda: bool(session.info.routers_zid()), timeout_s)


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """True once at least one subscriber matches ``publisher`` (puts before that are
    delivered to nobody)."""
    return wait_for(lambda: publisher.matching_status.matching, timeout_s)


def query_one(session: zenoh.Session, key: str, payload: bytes | None = None,
              timeout_s: float = 5.0) -> bytes | None:
    """The payload of the first successful reply to a query on ``key``; None when no
    queryable answered within ``timeout_s``. An error reply raises RuntimeError."""
    errors: list[str] = []
    for reply in session.get(key, payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        errors.append(reply.err.payload.to_string() if reply.err else "unknown error")
    if errors:
        raise RuntimeError(f"query {key}: error reply: {'; '.join(errors)}")
    return None


def declare_alive(session: zenoh.Session, keys: Keys, role: str, ident: int | str
                  ) -> zenoh.LivelinessToken:
    """This process's liveliness token ``alive/<role>/<ident>``; it disappears for every
    watcher when the token is undeclared *or garbage-collected* (keep a reference), the
    session closes or the process dies."""
    return session.liveliness().declare_token(keys.alive(role, ident))


class AliveWatcher:
    """The set of live ``(role, id)`` liveliness tokens of a run (or of one ``role``),
    kept current by a liveliness subscriber with history, with optional callbacks.

    ``on_join(role, id)`` / ``on_leave(role, id)`` run on a Zenoh thread as tokens
    appear and vanish (those alive at declaration are reported as joins at once); ``id``
    is an int when it is all digits. Call :meth:`undeclare` (or close the session) to
    stop. A liveliness *query* (``session.liveliness().get``) is not used because in
    zenoh 1.10 it returned no replies for ~5% of the calls in peer mode here, while the
    subscriber's history never missed a token.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, role: str | None = None,
                 on_join: PeerCallback | None = None,
                 on_leave: PeerCallback | None = None) -> None:
        self.keys, self.on_join, self.on_leave = keys, on_join, on_leave
        self._lock = threading.Lock()
        self._alive: set[tuple[str, int | str]] = set()
        self._subscriber = session.liveliness().declare_subscriber(
            keys.alive_all(role), self._handle, history=True)

    def _handle(self, sample: zenoh.Sample) -> None:
        try:
            kind, who = self.keys.parse(str(sample.key_expr))
        except ProtocolError:
            return  # not a token of this run's layout
        if kind != "alive":
            return
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            (self._alive.add if joined else self._alive.discard)(who)  # type: ignore[arg-type]
        callback = self.on_join if joined else self.on_leave
        if callback is not None:
            callback(*who)  # type: ignore[misc]

    def is_alive(self, role: str, ident: int | str) -> bool:
        """Whether ``alive/<role>/<ident>`` is held now."""
        with self._lock:
            return (role, ident) in self._alive

    def members(self) -> list[tuple[str, int | str]]:
        """The ``(role, id)`` pairs alive now, sorted."""
        with self._lock:
            return sorted(self._alive, key=str)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


def watch_alive(session: zenoh.Session, keys: Keys, on_join: PeerCallback | None = None,
                on_leave: PeerCallback | None = None, role: str | None = None
                ) -> AliveWatcher:
    """An :class:`AliveWatcher` calling ``on_join`` / ``on_leave`` (role, id)."""
    return AliveWatcher(session, keys, role, on_join, on_leave)
