"""The actor process: one NavEnv, a local copy of the policy, transitions out over Zenoh.

Loop, top to bottom (:meth:`Actor.run`):

0. wait until a learner is alive (liveliness): nobody would receive the transitions;
1. act: uniformly at random until the learner's first weights arrive (broadcast on
   ``weights`` or answered by ``weights/latest``), then with the newest version held;
2. step the env, append the transition to a columnar batch (stamped with the policy
   version that chose the action);
3. close the batch when it is full or ``actors.max_delay_s`` old, keep it in the
   outbox (:class:`actors.outbox.Outbox`) and publish it on ``transitions/<id>``
   (reliable, blocking congestion control: a slow learner slows the actor, nothing is
   dropped), with this process's ``stream`` and a per-stream sequence number;
4. the rate limiter (:meth:`Actor._throttle`): wait while this actor is out of credit,
   has too much in flight, or its outbox is full;
5. at an episode end publish its stats on ``episodes/<id>`` and reset.

Rate limiting is credit based, from the learner's receipts (``receipts``, every ~0.1 s):
each one carries this actor's next step expected by the learner (what it has received)
and its *credit*, the transitions it may send beyond that. The learner hands out at most
its headroom (what it can still take before it owes more than ``learner.max_behind``
updates) over all live actors together, so all that the actors send, in flight or not,
never pushes the learner past ``max_behind`` however stale a receipt is (staleness only
holds an actor back a little longer). The arithmetic is :class:`actors.throttle.Throttle`
(pure); here it is fed and asked under the one lock that guards everything the Zenoh
callbacks share with the main loop.

Nothing is lost to a learner that goes away and comes back. Every batch stays in the
outbox until the learner's receipts report it *durable* (in the learner's newest
checkpoint). While no learner is alive the actor publishes nothing and acts on into
the outbox (it pauses once that is full, ``actors.resend_buffer``). When a learner is
back (liveliness) the actor waits for its first receipts with a row of ours, rewinds
the outbox to that row's ``next_step`` and sends from there, within credit: a learner
restarted from its checkpoint (a new *incarnation*), or one that missed batches while
the router was down, gets one continuous stream. A new incarnation's weight versions
start again from the checkpoint's update count, lower than what the actor holds, so
the actor takes its next weights whatever their version.

At stop the actor waits up to ``actors.finish_wait_s`` for a learner to receive and
checkpoint everything (one that is down may come back meanwhile); what it did not is
reported as ``transitions_unconfirmed`` in the final metrics.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

import actors  # noqa: F401  (registers zenav/Nav-v0)
from actors.depth_client import DepthServiceClient, DepthServiceStopped
from actors.outbox import Outbox
from actors.throttle import Throttle
from deploy.runtime.config import RunConfig, config_from_toml
from deploy.runtime.policy_spec import spec_mismatch
from deploy.runtime.session import (
    ROUTER_WAIT_S,
    AliveWatcher,
    declare_alive,
    declare_publisher,
    episodes_publisher,
    metrics_publisher,
    open_session,
    query_one,
    role_stop_event,
    transitions_publisher,
)
from protocol.keys import Keys
from protocol.messages import (
    NO_POLICY,
    DepthRequest,
    EpisodeStats,
    Metrics,
    ProtocolError,
    TransitionBatch,
    decode_receipts,
    decode_weights,
)
from protocol.policy import ExportedPolicy, PolicyError

log = logging.getLogger("zenav.actor")

METRICS_PERIOD_S = 1.0
RECEIPTS_SILENT_S = 10.0  # held this long without a receipt: say so (the learner sends
# one every 0.1 s)


@dataclass
class ActorStats:
    """Counters an actor publishes on ``metrics/actor-<id>``."""

    env_steps: int = 0
    transitions_sent: int = 0  # put in batches for the learner (each counted once)
    batches_sent: int = 0
    transitions_resent: int = 0  # sent again (to a learner that came back)
    batches_resent: int = 0
    transitions_unconfirmed: int = 0  # at stop: not confirmed durable by a learner
    outbox_transitions: int = 0  # kept to send again, not durable yet
    outbox_bytes: int = 0
    episodes: int = 0
    goals_reached: int = 0
    collisions: int = 0
    timeouts: int = 0
    weights_received: int = 0
    weights_rejected: int = 0
    receipts_rejected: int = 0  # malformed receipts, ignored
    policy_version: int = NO_POLICY
    learner_alive: bool = False
    learner_losses: int = 0  # times the learner went away while this actor ran
    learner_incarnations: int = 0  # distinct learner incarnations seen
    throttled_s: float = 0.0  # time spent waiting for the learner's receipts (credit)
    throttle_waits: int = 0  # times the rate limiter held this actor
    started: float = field(default_factory=time.monotonic)
    ended: float | None = None  # when acting ended (the stop's wait is not acting)

    def values(self) -> dict[str, int | float | bool]:
        elapsed = max((self.ended or time.monotonic()) - self.started, 1e-9)
        v = {k: getattr(self, k) for k in self.__dataclass_fields__
             if k not in ("started", "ended")}
        v["env_steps_per_s"] = self.env_steps / elapsed
        v["pid"] = os.getpid()
        return v


class _Batch:
    """Preallocated columns of up to ``capacity`` transitions."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, n_ranges: int) -> None:
        self.capacity, self.n = capacity, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, bool)
        self.truncated = np.zeros(capacity, bool)
        self.version = np.zeros(capacity, np.int64)
        self.pose = np.zeros((capacity, 3), np.float32)
        self.ranges = np.zeros((capacity, n_ranges), np.float32)
        self.opened = 0.0

    def add(self, obs, action, reward, next_obs, terminated, truncated, version, pose,
            ranges) -> None:
        i = self.n
        if i == 0:
            self.opened = time.monotonic()
        self.obs[i], self.action[i], self.reward[i], self.next_obs[i] = obs, action, reward, next_obs
        self.terminated[i], self.truncated[i], self.version[i] = terminated, truncated, version
        self.pose[i], self.ranges[i] = pose, ranges
        self.n = i + 1

    def take(self, actor_id: int, seq: int, first_step: int, stream: int) -> TransitionBatch:
        n, self.n = self.n, 0
        return TransitionBatch(
            actor_id=actor_id, seq=seq, first_step=first_step, stream=stream,
            policy_version=self.version[:n].copy(), obs=self.obs[:n].copy(),
            action=self.action[:n].copy(), reward=self.reward[:n].copy(),
            next_obs=self.next_obs[:n].copy(), terminated=self.terminated[:n].copy(),
            truncated=self.truncated[:n].copy(), pose=self.pose[:n].copy(),
            ranges_m=self.ranges[:n].copy())


class Actor:
    """One actor: env + policy + publishers on an open Zenoh session."""

    def __init__(self, cfg: RunConfig, actor_id: int, session, env=None,
                 stop: threading.Event | None = None) -> None:
        """``stop`` also ends a wait for the depth service (camera mode); pass the same
        event to :meth:`run`."""
        self.cfg, self.id, self.session = cfg, actor_id, session
        self.stop = stop if stop is not None else threading.Event()
        self.keys = Keys(cfg.run.name)
        self.stats = ActorStats()
        self.depth = None  # the depth service client (camera mode with depth_backend service)
        self._stopped_errors: tuple[type[BaseException], ...] = ()  # a wait ended by stop
        self.env = env if env is not None else gym.make(
            "zenav/Nav-v0", world=cfg.env.world, obs=cfg.env.obs, config=cfg,
            depth_backend=self._depth_backend()).unwrapped
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.act_dim = int(self.env.action_space.shape[0])
        self.rng = np.random.default_rng(cfg.run.seed + 7919 * (actor_id + 1))
        self.policy: ExportedPolicy | None = None
        # The one lock for all state the Zenoh callbacks share with the main loop (and the
        # metrics thread): policy, _incoming, _any_version, _refetch, throttle,
        # _first_step and the stats the callbacks write. Callbacks only decode, then
        # hand over under it.
        self._lock = threading.Lock()
        self._incoming: ExportedPolicy | None = None
        self._batch = _Batch(cfg.actors.batch_size, self.obs_dim, self.act_dim,
                             cfg.env.n_beams)
        self.stream = time.time_ns() // 1000  # this process's stream of transitions
        self._seq = 0
        self._first_step = 0  # the next batch's first step: the steps made so far
        self.outbox = Outbox(cfg.actors.resend_buffer)
        self._synced = False  # the outbox is rewound to the live learner's next_step
        self._rewinds = 0  # rewinds so far (a send that overlaps one is not advanced)

        self._pub = transitions_publisher(session, self.keys, actor_id)
        self._episodes = episodes_publisher(session, self.keys, actor_id)
        self._metrics = metrics_publisher(session, self.keys, f"actor-{actor_id}")
        self._camera = None  # sampled camera frames for the recorder (camera mode)
        if (cfg.env.obs == "camera" and cfg.recorder.enabled
                and cfg.camera.depth_backend != "raycast"):  # raycast renders no frames
            # reliable, DROP, low priority: a recording aid must never slow the actor
            self._camera = declare_publisher(session, self.keys.camera(actor_id), "metrics")
        self._token = declare_alive(session, self.keys, "actor", actor_id)
        self._weights_sub = session.declare_subscriber(self.keys.weights, self._on_weights)
        self.throttle = Throttle(actor_id, cfg.actors.batch_size, cfg.actors.max_in_flight,
                                 bool(cfg.learner.max_behind), time.monotonic(), self.stream)
        self._receipt = threading.Event()  # set by each receipt: wakes the throttle
        self._any_version = False  # take the next weights whatever their version
        self._refetch = False  # ask weights/latest from the main loop
        self._receipts_sub = session.declare_subscriber(self.keys.receipts,
                                                        self._on_receipts)
        self._watcher = AliveWatcher(session, self.keys, "learner",
                                     on_join=self._learner_joined,
                                     on_leave=self._learner_left)

    # -- weights ----------------------------------------------------------------------

    def _depth_backend(self):
        if self.cfg.env.obs == "camera" and self.cfg.camera.depth_backend == "service":
            self.depth = DepthServiceClient(self.session, self.cfg, self.id, stop=self.stop)
            self._stopped_errors = (DepthServiceStopped,)
            return self.depth
        return None

    def _accept(self, payload: bytes) -> None:
        try:
            msg = decode_weights(payload)
            policy = ExportedPolicy.from_arrays(msg.arrays, msg.meta)
            if (policy.obs_dim, policy.act_dim) != (self.obs_dim, self.act_dim):
                raise PolicyError(f"policy spec obs {policy.obs_dim} / act {policy.act_dim} "
                                  f"does not fit this env ({self.obs_dim} / {self.act_dim})")
            if mismatch := spec_mismatch(policy, self.cfg):  # same sizes, other sensor
                raise PolicyError("policy spec differs from this actor's configuration: "
                                  + "; ".join(mismatch))
        except (ProtocolError, PolicyError) as exc:
            with self._lock:
                self.stats.weights_rejected += 1
            log.warning("actor %d: rejected weights: %s", self.id, exc)
            return
        with self._lock:
            newest = self._incoming or self.policy
            if newest is None or policy.version > newest.version or self._any_version:
                self._incoming = policy
                self._any_version = False
            self.stats.weights_received += 1

    def _on_weights(self, sample) -> None:  # Zenoh thread: decode and hand over
        self._accept(sample.payload.to_bytes())

    def fetch_latest(self, timeout_s: float = 2.0) -> bool:
        """Ask ``weights/latest`` once (a late joiner); True when weights came back."""
        try:
            payload = query_one(self.session, self.keys.weights_latest, timeout_s=timeout_s)
        except RuntimeError as exc:
            log.info("actor %d: weights/latest: %s", self.id, exc)
            return False
        if payload is not None:
            self._accept(payload)
        return payload is not None

    def _on_receipts(self, sample) -> None:  # Zenoh thread: decode and hand over
        try:
            receipts = decode_receipts(sample.payload.to_bytes())
        except ProtocolError as exc:
            with self._lock:
                self.stats.receipts_rejected += 1
                rejected = self.stats.receipts_rejected
            if rejected <= 3 or rejected % 1000 == 0:
                log.warning("actor %d: ignored malformed receipts (%d so far): %s",
                            self.id, rejected, exc)
            return
        with self._lock:
            restarted = self.throttle.on_receipts(receipts, self._first_step,
                                                  time.monotonic())
            self.stats.learner_incarnations = self.throttle.incarnations
            if restarted:  # its weight versions start again lower: take its next ones
                self._any_version = self._refetch = True
                self._synced = False  # and it resumes our stream from its checkpoint
            self.outbox.prune(self.throttle.durable)
            rewind = (not self._synced and self.throttle.seen
                      and self.stats.learner_alive)
            if rewind:  # send (again) from where this learner's stream of us ends
                self.outbox.rewind(self.throttle.acked)
                self._synced = True
                self._rewinds += 1
        if restarted:
            log.info("actor %d: a new learner incarnation; will take its weights", self.id)
        if rewind and self._rewinds > 1:
            log.info("actor %d: sending again from step %d (learner's next step)", self.id,
                     self.throttle.acked)
        self._receipt.set()

    def _learner_alive(self) -> bool:
        with self._lock:
            return self.stats.learner_alive

    def _pump(self) -> None:
        """Publish what waits in the outbox, in order, while the learner's credit covers
        it (main thread only: a blocking put must not run on a Zenoh thread)."""
        while True:
            with self._lock:
                entry = self.outbox.next_unsent() if self._synced else None
                if entry is None or not self.throttle.may_send(entry.end):
                    return
                rewinds = self._rewinds
            self._pub.put(entry.payload)
            with self._lock:
                if self._rewinds == rewinds:  # else a rewind placed the cursor meanwhile
                    if self.outbox.sent(entry):
                        self.stats.batches_resent += 1
                        self.stats.transitions_resent += entry.rows

    def _finished(self) -> bool:
        """Whether a live learner holds everything made in a checkpoint."""
        with self._lock:
            return (self.stats.learner_alive and self._synced
                    and self.throttle.durable >= self._first_step)

    def wait_delivered(self, timeout_s: float) -> bool:
        """Send what is left and wait until a learner reports everything this actor made
        durable (checkpointed): up to ``timeout_s``, for a learner that is down to come
        back too. Closing the session right after the last put would discard what the
        transport still holds. Returns False on time-out (then the final metrics count
        ``transitions_unconfirmed``)."""
        deadline = time.monotonic() + timeout_s
        while self._first_step and not self._finished():
            self._pump()
            if time.monotonic() > deadline:
                with self._lock:
                    confirmed, durable = self.throttle.confirmed, self.throttle.durable
                    alive = self.stats.learner_alive
                    self.stats.transitions_unconfirmed = self._first_step - durable
                log.warning("actor %d: at stop the learner (%s) had received %d and "
                            "checkpointed %d of %d transitions", self.id,
                            "alive" if alive else "gone", confirmed, durable,
                            self._first_step)
                return False
            self._receipt.clear()
            self._receipt.wait(0.05)
        return True

    def _held(self, stop: threading.Event) -> bool:
        """Whether this actor must wait now: its outbox is full, or the rate limiter
        holds it (never for a learner that is gone: then it acts on into the outbox);
        never once ``stop`` is set."""
        with self._lock:
            if stop.is_set():
                return False
            if self.outbox.full(self._batch.n):
                return True
            return (self.stats.learner_alive
                    and self.throttle.held(self._first_step, self._batch.n))

    def _throttle(self, stop: threading.Event) -> None:
        """The rate limiter: wait while :meth:`_held`, woken by each receipt, sending
        what the credit covers meanwhile. A partial batch still closes once
        ``actors.max_delay_s`` old, so the learner always gets what was done. The
        learner itself always drains, so delivery receipts stay prompt."""
        if not self._held(stop):
            return  # the common case, every step: no waiting, no set-up
        t0 = last_log = time.monotonic()
        waited = False
        while True:
            self._receipt.clear()
            self._pump()
            if not self._held(stop):
                break
            waited = True
            now = time.monotonic()
            if self._batch.n and now - self._batch.opened >= self.cfg.actors.max_delay_s:
                self._flush()
            with self._lock:
                silent = now - self.throttle.last_receipt
            if silent >= RECEIPTS_SILENT_S and now - last_log >= 10.0:
                log.warning("actor %d: held by the rate limiter for %.0f s and no receipts "
                            "from the learner for %.0f s (a learner compiling its first "
                            "update is silent for up to a minute; if it goes on, is %s "
                            "allowed by access control?)", self.id, now - t0, silent,
                            self.keys.receipts)
                last_log = now
            self._receipt.wait(0.05)
        if waited:
            self.stats.throttle_waits += 1
            self.stats.throttled_s += time.monotonic() - t0

    def _learner_joined(self, role, ident) -> None:  # Zenoh thread
        with self._lock:
            came_up = not self.stats.learner_alive
            if came_up:
                self.throttle.learner_joined()
                self._synced = False  # sync with its first receipts
            self.stats.learner_alive = True
        if came_up:
            log.info("actor %d: learner %s is up", self.id, ident)
        self._receipt.set()

    def _learner_left(self, role, ident) -> None:  # Zenoh thread
        alive = bool(self._watcher.members())
        with self._lock:
            self.stats.learner_alive = alive
            if not alive:
                self.stats.learner_losses += 1
                self._synced = False  # send nothing until one is back and says from where
            version = self.stats.policy_version
        if not alive:
            log.warning("actor %d: lost the learner; acting on with policy version %d, "
                        "keeping what it makes to send when a learner is back", self.id,
                        version)
        self._receipt.set()  # a throttle waiting for it stops waiting

    def _swap_policy(self) -> None:
        with self._lock:
            incoming, self._incoming = self._incoming, None
            first = self.policy is None
            if incoming is not None:
                self.policy = incoming
                self.stats.policy_version = incoming.version
        if incoming is not None and first:
            log.info("actor %d: first weights (version %d); leaving random actions",
                     self.id, incoming.version)

    # -- acting -----------------------------------------------------------------------

    def _action(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        with self._lock:
            refetch, self._refetch = self._refetch, False
        if refetch:  # a new learner incarnation: its newest weights, now
            self.fetch_latest(timeout_s=0.5)
        self._swap_policy()
        if self.policy is None or self.stats.env_steps < self.cfg.actors.random_steps:
            return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32), NO_POLICY
        return self.policy.act(obs, deterministic=False, rng=self.rng), self.policy.version

    def _flush(self) -> None:
        """Close the open batch into the outbox, then send what the credit covers."""
        if self._batch.n == 0:
            return
        n = self._batch.n
        payload = self._batch.take(self.id, self._seq, self._first_step, self.stream).encode()
        with self._lock:
            self.outbox.add(self._seq, self._first_step, n, payload)
            self._first_step += n
            self.stats.batches_sent += 1
            self.stats.transitions_sent += n
        self._seq += 1
        self._pump()

    def publish_metrics(self, final: bool = False) -> None:
        """``metrics/actor-<id>``: the counters, plus the depth client's (``depth_retries``
        grows while the depth service does not answer)."""
        with self._lock:
            self.stats.outbox_transitions = self.outbox.rows
            self.stats.outbox_bytes = self.outbox.nbytes
            values = self.stats.values()
        values["final"] = final
        if self.depth is not None:
            values.update({f"depth_{k}": v for k, v in self.depth.stats().items()})
        self._metrics.put(Metrics(f"actor-{self.id}", values).encode())

    def _report(self, done: threading.Event) -> None:
        """Metrics every METRICS_PERIOD_S from a thread of their own: they keep coming
        while the main loop waits (for the depth service, for the learner's receipts)."""
        while not done.wait(METRICS_PERIOD_S):
            try:
                self.publish_metrics()
            except Exception as exc:  # noqa: BLE001 (a closing session: the next period tries again)
                log.debug("actor %d: metrics not published: %s", self.id, exc)

    def wait_for_learner(self, stop: threading.Event) -> bool:
        """Block until a learner holds its liveliness token (True) or ``stop`` is set.
        Only at start: transitions published before any learner listens would be lost,
        while a learner that goes away later is waited for by acting on."""
        t0 = last_log = time.monotonic()
        while not self._learner_alive():
            if stop.wait(0.05):
                return False
            if time.monotonic() - last_log >= 10.0:
                log.info("actor %d: waiting for a learner (%.0f s)", self.id,
                         time.monotonic() - t0)
                last_log = time.monotonic()
        return True

    def run(self, stop: threading.Event | None = None,
            max_steps: int | None = None) -> ActorStats:
        """Once a learner is up, act until ``stop`` (default: the constructor's) is set
        or ``max_steps`` env steps are done; flush and report."""
        stop = stop if stop is not None else self.stop
        done = threading.Event()
        reporter = threading.Thread(target=self._report, args=(done,), daemon=True,
                                    name=f"actor-{self.id}-metrics")
        reporter.start()
        try:
            if self.wait_for_learner(stop):
                self._act(stop, max_steps)
            self.stats.ended = time.monotonic()
            self._flush()
            self.wait_delivered(self.cfg.actors.finish_wait_s)  # (metrics go on meanwhile)
        except self._stopped_errors as exc:  # stopped while waiting for the depth service
            log.info("%s", exc)
        finally:
            done.set()
            reporter.join()
        self.publish_metrics(final=True)
        return self.stats

    def _act(self, stop: threading.Event, max_steps: int | None) -> None:
        self.fetch_latest(timeout_s=1.0)
        obs, info = self.env.reset(seed=self.cfg.run.seed + self.id)
        self.stats.started = time.monotonic()  # rates count acting time only
        ep_return, ep_len, ep_goals, ep_start = 0.0, 0, 0, time.monotonic()
        max_delay = self.cfg.actors.max_delay_s
        while not stop.is_set() and (max_steps is None or self.stats.env_steps < max_steps):
            action, version = self._action(obs)
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            x, y = info["position"]
            self._batch.add(obs, action, reward, next_obs, terminated, truncated, version,
                            (x, y, info["yaw"]), info["ranges_m"])
            self.stats.env_steps += 1
            if (self._camera is not None
                    and self.stats.env_steps % self.cfg.recorder.camera_every == 0):
                self._camera.put(DepthRequest(self.id, self.stats.env_steps,
                                              np.ascontiguousarray(info["rgb"])).encode())
            ep_return += reward
            ep_len += 1
            if info["event"] == "arrived":
                ep_goals += 1
                self.stats.goals_reached += 1
            if (self._batch.n >= self._batch.capacity
                    or time.monotonic() - self._batch.opened >= max_delay):
                self._flush()
            self._throttle(stop)
            if terminated or truncated:
                outcome = {"collision": "collision", "timeout": "timeout"}.get(
                    info["event"], "done")
                self.stats.collisions += outcome == "collision"
                self.stats.timeouts += outcome == "timeout"
                self.stats.episodes += 1
                self._episodes.put(EpisodeStats(
                    actor_id=self.id, episode=self.stats.episodes - 1,
                    episode_return=float(ep_return), length=ep_len, goals_reached=ep_goals,
                    outcome=outcome, policy_version=self.stats.policy_version,
                    env_steps=self.stats.env_steps,
                    wall_time_s=time.monotonic() - ep_start).encode())
                if self.policy is not None:
                    self.policy.reset_noise()
                obs, info = self.env.reset()
                ep_return, ep_len, ep_goals, ep_start = 0.0, 0, 0, time.monotonic()
            else:
                obs = next_obs

    def close(self) -> None:
        for thing in (self._watcher, self._weights_sub, self._receipts_sub, self._token,
                      self._pub, self._camera,
                      self._episodes, self._metrics):
            # already gone with a dying session: nothing to release
            with contextlib.suppress(Exception):
                if thing is not None:
                    thing.undeclare()
        if self.depth is not None:
            self.depth.close()
        self.env.close()


def limit_threads(n: int = 1) -> None:
    """One BLAS / OpenMP thread per actor so N actors and the learner share the cores.
    Set before numpy's first BLAS call (spawned children inherit the variables)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def run_actor(config_toml: str, actor_id: int, max_steps: int | None = None,
              handle_sigint: bool = False) -> None:
    """Spawn target: run actor ``actor_id`` until SIGTERM (or ``max_steps``).

    Under ``zenav up`` SIGINT is ignored (the launcher stops children with SIGTERM so
    they flush their last batch); ``zenav actors`` alone stops on Ctrl-C too.
    """
    limit_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = config_from_toml(config_toml)
    stop = role_stop_event(handle_sigint)
    session = open_session(cfg, "actor", wait_s=ROUTER_WAIT_S)
    actor = None
    try:
        actor = Actor(cfg, actor_id, session, stop=stop)
        stats = actor.run(stop, max_steps)
        log.info("actor %d: stopped after %d env steps, %d transitions sent in %d batches",
                 actor_id, stats.env_steps, stats.transitions_sent, stats.batches_sent)
    finally:
        if actor is not None:
            actor.close()
        session.close()


__all__ = ["Actor", "ActorStats", "limit_threads", "run_actor"]
