"""Faults against real processes over real Zenoh on loopback: an actor, the learner and
the router are SIGKILLed and restarted, and hostile payloads hit every key the learner
listens to. Each test checks that the run goes on by itself and that the accounting
says what happened. Processes are started with the ``spawn`` context
(:mod:`test_faults_harness`); every test kills what it started, even on failure. Tests
that do not restart the router share the in-process one of ``conftest.router`` (each
test has its own run name, so its own key space).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh
from test_faults_harness import Observer, Roles, fast_config
from test_faults_harness import valid_batch as batch

from deploy.runtime.session import (
    free_tcp_endpoint,
    open_session,
    query_one,
    transitions_publisher,
    wait_matching,
)
from learner import make_agent
from learner.checkpoint import checkpoint_counters, latest_checkpoint, load_checkpoint
from learner.replay import ReplayBuffer
from protocol.keys import Keys
from protocol.messages import TransitionBatch, decode_weights
from protocol.spaces import ACT_DIM, obs_dim

BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK}  # lossless session.put
STARTUP_S = 90  # a role's first metrics, on a loaded 2-core machine


def received(obs: Observer, actor_id: int) -> int:
    return int(obs.get("learner", f"actor{actor_id}_received", 0))


def test_actor_sigkill_learner_goes_on_and_takes_it_back(router, tmp_path):
    cfg = fast_config("f-actor", [router])
    with Roles() as roles, Observer(cfg) as obs:
        roles.learner(cfg, tmp_path / "run")
        doomed = roles.actor(cfg, 0)
        roles.actor(cfg, 1)
        obs.wait(lambda: received(obs, 0) > 200 and received(obs, 1) > 200
                 and obs.get("learner", "actors_alive") == 2, STARTUP_S, "both actors")
        roles.kill(doomed)
        obs.wait(lambda: obs.get("learner", "actors_alive") == 1, 10,
                 "the learner to see actor 0 gone (liveliness)")
        before = {k: obs.get("learner", k) for k in ("updates", "transitions_received")}
        got0 = received(obs, 0)
        obs.wait(lambda: obs.get("learner", "updates") > before["updates"] + 20
                 and received(obs, 1) > obs.get("learner", "actor1_received", 0) - 1
                 and obs.get("learner", "transitions_received")
                 > before["transitions_received"] + 100, 30,
                 "the learner to go on with actor 1")
        assert received(obs, 0) == got0  # nothing from the dead actor meanwhile
        roles.actor(cfg, 0)  # the same id comes back: a new stream of actor 0
        obs.wait(lambda: obs.get("learner", "actors_alive") == 2
                 and obs.get("learner", "actor0_restarts") == 1
                 and received(obs, 0) > got0 + 100, STARTUP_S,
                 "the learner to accept actor 0 back")
        learner = obs.latest["learner"]
        assert learner["transitions_rejected"] == 0
        assert learner["actor1_restarts"] == 0 and learner["sequence_gaps"] == 0, {
            k: v for k, v in learner.items() if re.fullmatch(r"actor\d_\w+", k)}
        assert learner["transitions_sent_seen"] == (learner["transitions_received"]
                                                     + learner["transitions_lost"])


def test_learner_sigkill_restarts_from_its_checkpoint(router, tmp_path):
    run_dir = tmp_path / "run"
    cfg = fast_config("f-learner", [router])
    with Roles() as roles, Observer(cfg) as obs:
        learner = roles.learner(cfg, run_dir)
        roles.actor(cfg, 0)
        obs.wait(lambda: obs.get("actor-0", "policy_version", -1) > 0
                 and latest_checkpoint(run_dir) is not None
                 and obs.get("learner", "updates", 0) > 60, STARTUP_S,
                 "training with weights out and a checkpoint on disk")
        first_incarnation = obs.get("learner", "incarnation")
        roles.kill(learner)
        broadcasts: list[bytes] = []  # weights put after the kill: the new learner's
        sub = obs.session.declare_subscriber(obs.keys.weights,
                                             lambda s: broadcasts.append(s.payload.to_bytes()))
        ckpt = latest_checkpoint(run_dir)  # nothing is written after the SIGKILL
        saved = restore(cfg, ckpt)
        obs.wait(lambda: obs.get("actor-0", "learner_alive") is False, 10,
                 "the actor to notice the learner is gone")
        version, steps = (obs.get("actor-0", k) for k in ("policy_version", "env_steps"))
        obs.wait(lambda: obs.get("actor-0", "env_steps") > steps + 30, 20,
                 "the actor to act on without a learner")
        assert obs.get("actor-0", "policy_version") == version  # with the last weights
        roles.learner(cfg, run_dir)  # same run directory: resumes from the newest ckpt
        obs.wait(lambda: obs.get("learner", "incarnation", first_incarnation)
                 != first_incarnation, STARTUP_S, "the restarted learner's metrics")
        first = next(m for m in obs.learner_history if m["incarnation"] != first_incarnation)
        assert first["resumed_updates"] == saved["updates"]
        assert first["updates"] >= saved["updates"]
        assert first["buffer_size"] >= saved["buffer_size"]
        assert first["actor0_received"] >= saved["received"]
        # Its first broadcast (at once on resume) is the checkpoint's policy network.
        obs.wait(lambda: broadcasts, 10, "the resumed learner's first broadcast")
        sub.undeclare()
        resumed = decode_weights(broadcasts[0])
        assert resumed.version == saved["updates"]
        for name, array in saved["policy"].items():
            np.testing.assert_array_equal(resumed.arrays[name], array, err_msg=name)
        # The actor takes the new incarnation's weights (lower versions than it held)
        # and its transitions flow again: no deadlock on the old receipts.
        got = int(first["actor0_received"])
        obs.wait(lambda: obs.get("actor-0", "learner_incarnations") == 2
                 and obs.get("actor-0", "policy_version") != version
                 and received(obs, 0) > got + 200
                 and obs.get("learner", "updates") > saved["updates"] + 40, 60,
                 "the actor to switch to the new learner and training to go on")
        m = obs.latest["learner"]
        # What the old process received after its checkpoint, and what the actor made
        # while no learner was alive, came again from the actor's outbox: no gap.
        assert m["transitions_lost"] == 0 and m["sequence_gaps"] == 0
        assert obs.get("actor-0", "transitions_resent") > 0
        assert m["transitions_sent_seen"] == m["transitions_received"]
        assert m["transitions_rejected"] == 0
        # The optimisers went on from the checkpoint's: Adam's step counts continue.
        obs.wait(lambda: (latest_checkpoint(run_dir) or ckpt) != ckpt, 15, "a new checkpoint")
        later = restore(cfg, latest_checkpoint(run_dir))
        assert later["adam_steps"] - saved["adam_steps"] == later["updates"] - saved["updates"]


def test_learner_sigkill_loses_nothing_and_keeps_its_rejections(router, tmp_path):
    """Two actors of 2,500 steps each; hostile batches counted after a checkpoint; the
    learner SIGKILLed mid-run and started again only once both actors have made all
    their steps (they wait for it, ``actors.finish_wait_s``). Every transition made is
    received exactly once (sent = received, lost = 0, nothing unconfirmed) and the
    rejections counted by the killed process are still counted."""
    steps = 2500
    run_dir = tmp_path / "run"
    cfg = fast_config("f-lossless", [router])  # a checkpoint every second
    keys = Keys(cfg.run.name)
    with Roles() as roles, Observer(cfg) as obs:
        learner = roles.learner(cfg, run_dir)
        for i in (0, 1):
            roles.actor(cfg, i, steps)
        obs.wait(lambda: min(obs.get(f"actor-{i}", "env_steps", 0) for i in (0, 1)) > 600
                 and obs.get("learner", "updates", 0) > 0, STARTUP_S, "training")
        attacker = open_session(cfg, "attacker")
        try:
            pub = transitions_publisher(attacker, keys, 9)
            assert wait_matching(pub, 10)
            for seq in range(5):  # actor 9 holds no liveliness token: not admitted
                pub.put(batch(9, seq).encode())
            for _ in range(7):
                pub.put(b"\xc1junk")
            obs.wait(lambda: obs.get("learner", "transitions_rejected", 0) == 12, 10,
                     "12 rejections reported")
        finally:
            attacker.close()
        got = obs.get("learner", "transitions_received")
        roles.kill(learner)  # the checkpoint is from before those; the metrics said them
        obs.wait(lambda: all(obs.get(f"actor-{i}", "env_steps", 0) >= steps
                             for i in (0, 1)), 60, "the actors to make all their steps")
        assert all(obs.get(f"actor-{i}", "final") is False for i in (0, 1)), \
            "an actor stopped without the learner"
        learner = roles.learner(cfg, run_dir)  # resumes from its checkpoint
        obs.wait(lambda: all(obs.get(f"actor-{i}", "final") is True for i in (0, 1)), 90,
                 "both actors to hand over everything and stop")
        assert roles.stop(learner) == 0
    report = json.loads((run_dir / "learner.json").read_text())
    sent = sum(obs.latest[f"actor-{i}"]["transitions_sent"] for i in (0, 1))
    unconfirmed = sum(obs.latest[f"actor-{i}"]["transitions_unconfirmed"] for i in (0, 1))
    resent = sum(obs.latest[f"actor-{i}"]["transitions_resent"] for i in (0, 1))
    print(f"learner SIGKILL: sent {sent} = received {report['transitions_received']} + lost "
          f"{report['transitions_lost']} + unconfirmed {unconfirmed}; {resent} resent "
          f"(received {got} before the kill); rejected {report['transitions_rejected']}")
    assert sent == 2 * steps
    assert report["transitions_received"] == sent and report["transitions_lost"] == 0
    assert unconfirmed == 0 and report["sequence_gaps"] == 0 and resent > 0
    assert report["transitions_rejected"] == 12
    assert (report["rejected_not_alive"], report["rejected_malformed"]) == (5, 7)
    assert report["buffer_size"] == sent  # once each: the buffer holds 8192


def test_an_actor_whose_learner_does_not_come_back_reports_what_it_kept(router, tmp_path):
    """The learner SIGKILLed for good: the actor makes its steps, waits
    ``actors.finish_wait_s`` (2 s here) and stops, reporting every transition the
    learner's checkpoints do not hold as unconfirmed."""
    cfg = fast_config("f-gone", [router], "actors.finish_wait_s=2.0")
    with Roles() as roles, Observer(cfg) as obs:
        learner = roles.learner(cfg, tmp_path / "run")
        actor = roles.actor(cfg, 0, 1500)
        obs.wait(lambda: obs.get("actor-0", "env_steps", 0) > 500, STARTUP_S, "training")
        roles.kill(learner)
        obs.wait(lambda: obs.get("actor-0", "final") is True, 60,
                 "the actor to give up on the learner")
        actor.join(10)
        assert actor.exitcode == 0
        a = obs.latest["actor-0"]
        assert a["transitions_sent"] == 1500
        ckpt = latest_checkpoint(tmp_path / "run")
        durable = checkpoint_counters(ckpt).get("actor.0.next_step", 0) if ckpt else 0
        # (the newest checkpoint, or one older if its receipts died with the learner)
        assert a["transitions_unconfirmed"] >= 1500 - durable > 0


def restore(cfg, path: Path) -> dict:
    """What a learner restored from ``path`` holds (read in this process)."""
    agent = make_agent(cfg, obs_dim(cfg.env.n_beams), 2)
    buffer = ReplayBuffer(cfg.learner.replay_capacity, obs_dim(cfg.env.n_beams), ACT_DIM)
    state = load_checkpoint(path, agent, buffer, restore_rng=False)
    optim = agent.state_dict()["optims"]["critic"]
    return {"updates": agent.updates, "buffer_size": len(buffer),
            "received": int(state["counters"]["actor.0.received"]),
            "adam_steps": int(max(s["step"] for s in optim["state"].values())),
            "policy": agent.export_policy().weights}


def test_router_restart_every_role_reconnects(tmp_path):
    endpoint = free_tcp_endpoint()
    cfg = fast_config("f-router", [endpoint])
    with Roles() as roles:
        router = roles.router(cfg, [endpoint])
        with Observer(cfg) as obs:
            roles.learner(cfg, tmp_path / "run")
            roles.actor(cfg, 0)
            obs.wait(lambda: received(obs, 0) > 200, STARTUP_S, "training through the router")
            roles.kill(router)
            time.sleep(2.0)  # down for a while: clients retry meanwhile
            got = received(obs, 0)
            router = roles.router(cfg, [endpoint])
            t0 = time.monotonic()
            obs.wait(lambda: received(obs, 0) > got + 50
                     and obs.get("actor-0", "learner_alive") is True
                     and sorted(obs.alive("learner") + obs.alive("actor")) == [0, 0], 20,
                     "learner, actor and observer to reconnect")
            reconnect_s = time.monotonic() - t0
            m = obs.latest["learner"]
            assert m["transitions_rejected"] == 0
            assert m["transitions_sent_seen"] == m["transitions_received"] + m[
                "transitions_lost"]
            print(f"router restart: every role back and training in {reconnect_s:.1f} s; "
                  f"{m['transitions_lost']} transitions lost while it was down")
            assert reconnect_s < 10


# -- hostile input --------------------------------------------------------------------------

def smuggle(msg: TransitionBatch, field: str, value: float) -> bytes:
    """``msg`` on the wire with one value of ``field`` replaced (past the sender's own
    validation, as a hostile sender would)."""
    wire = msg.to_wire()
    array = getattr(msg, field).copy()
    array.flat[3] = value
    wire[field]["data"] = array.tobytes()
    return msgpack.packb(wire, use_bin_type=True)


def hostile_payloads() -> dict[str, list[bytes]]:
    """Bad payloads for ``transitions/7``, by the rejection reason each must get."""
    rng = np.random.default_rng(5)
    good = batch(7, 0)
    wire = good.to_wire()
    huge = dict(wire, N=70_000)  # more rows than the protocol allows
    return {
        "malformed": [
            *(rng.bytes(int(n)) for n in rng.integers(1, 2000, 20)),  # random bytes
            b"", msgpack.packb([1, 2, 3]), msgpack.packb({"v": 1}),  # wrong shapes
            msgpack.packb(dict(wire, v=99), use_bin_type=True),  # wrong protocol version
            msgpack.packb(dict(wire, type="weights"), use_bin_type=True),
            msgpack.packb(dict(wire, obs={"dtype": "<f8", "shape": [8, 14],
                                          "data": b"\0" * 8 * 14 * 8}), use_bin_type=True),
            msgpack.packb(huge, use_bin_type=True),
            b"\x00" * (65 * 2 ** 20),  # over the 64 MiB payload limit
            smuggle(good, "obs", np.nan), smuggle(good, "next_obs", np.inf),  # NaN / Inf
            smuggle(good, "reward", -np.inf),
        ],
        "invalid_values": [batch(7, 0, action=np.full((8, 2), 3.0, np.float32)).encode(),
                           smuggle(good, "action", -1.5)],
        "actor_id_mismatch": [batch(8, 0).encode()],
    }


def test_hostile_input_to_the_learner_process(router, tmp_path):
    cfg = fast_config("f-hostile", [router], "learner.warmup_steps=100000")
    keys = Keys(cfg.run.name)
    with Roles() as roles, Observer(cfg) as obs:
        roles.learner(cfg, tmp_path / "run")
        obs.wait(lambda: obs.alive("learner") == [0], STARTUP_S, "the learner")
        attacker = open_session(cfg, "attacker")
        token = attacker.liveliness().declare_token(keys.alive("actor", 7))
        try:
            pub = transitions_publisher(attacker, keys, 7)
            assert wait_matching(pub, 10)
            obs.wait(lambda: obs.get("learner", "actors_alive") == 1, 10, "actor 7 alive")
            pub.put(batch(7, 0, n=16).encode())  # a real batch first: actor 7 is known
            obs.wait(lambda: obs.get("learner", "actor7_received") == 16, 10, "batch 0")
            expected: dict[str, int] = {}
            for reason, payloads in hostile_payloads().items():
                for payload in payloads:
                    pub.put(payload)
                expected[reason] = len(payloads)
            # Keys the learner's transitions/* subscription matches but that name no
            # actor the protocol allows.
            for bad_key in ("transitions/abc", "transitions/007", "transitions/-1",
                            "transitions/99999999999999999999"):
                attacker.put(f"{keys.prefix}/{bad_key}", batch(7, 0).encode(), **BLOCK)
            expected["bad_key"] = 4
            # Unknown actor ids: valid batches of 520 made-up actors that hold no
            # liveliness token: none is accounted (tests/test_hostile_learner.py has the
            # table limit), so the accounting and metrics/learner stay bounded.
            for i in range(1000, 1520):
                attacker.put(keys.transitions(i), batch(i, 0, n=1).encode(), **BLOCK)
            expected["not_alive"] = 520
            # A flood: 5,000 garbage messages as fast as the transport takes them.
            for _ in range(5000):
                pub.put(b"\xc1flood")
            expected["malformed"] += 5000
            # Hostile queries on weights/latest and tokens on the watched liveliness keys.
            # (still warming up: the learner answers with an error reply, and goes on).
            for payload in (b"\xff" * 100, b"", msgpack.packb({"give": "me"})):
                with pytest.raises(RuntimeError, match="no weights yet"):
                    query_one(attacker, keys.weights_latest, payload, 5.0)
            tokens = [attacker.liveliness().declare_token(f"{keys.prefix}/alive/actor/{n}")
                      for n in ("x", "007", "12")]
            pub.put(batch(7, 1, n=16).encode())  # after all of that, a real batch goes in
            total = sum(expected.values())
            obs.wait(lambda: obs.get("learner", "transitions_rejected") == total
                     and obs.get("learner", "actor7_received") == 32, 60,
                     f"{total} rejections and the second real batch")
            m = obs.latest["learner"]
            for reason, n in expected.items():
                assert m[f"rejected_{reason}"] == n, (reason, m[f"rejected_{reason}"], n)
            assert m["buffer_size"] == 32  # actor 7's rows alone
            assert m["actor7_received"] == 32 and m["actor7_gaps"] == 0
            assert sum(1 for k in m if re.fullmatch(r"actor\d+_received", k)) == 1
            assert len(tokens) == 3
        finally:
            token.undeclare()
            attacker.close()
        assert roles.procs[0].is_alive()  # nothing crashed it


# -- the depth service ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def depth_weights(tmp_path_factory) -> Path:
    """An untrained "small" depth network: the service answers, the ranges mean nothing
    (these tests are about the plumbing, not the pseudo-laser's accuracy)."""
    from depth_service.model import build_depth_net
    from depth_service.monodepth2_io import save_depth_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("depth") / "untrained-small.pt"
    save_depth_checkpoint(path, build_depth_net("small"))
    return path


def depth_roles(roles: Roles, cfg) -> None:
    from depth_service.service import run_depth_service

    roles.start(run_depth_service, cfg.to_toml(), name="depth")


def test_depth_service_sigkill_camera_actors_wait_and_go_on(router, tmp_path, depth_weights):
    cfg = fast_config("f-depth", [router], "env.obs=camera", "camera.depth_backend=service",
                      f"depth.weights={str(depth_weights)!r}", "depth.timeout_s=1.0")
    with Roles() as roles, Observer(cfg) as obs:
        depth_roles(roles, cfg)
        roles.learner(cfg, tmp_path / "run")
        obs.wait(lambda: obs.alive("depth") == [0] and obs.alive("learner") == [0],
                 STARTUP_S, "the depth service and the learner")
        roles.actor(cfg, 0)
        obs.wait(lambda: obs.get("actor-0", "env_steps", 0) > 50
                 and obs.get("depth", "frames", 0) > 50, STARTUP_S, "camera-mode acting")
        roles.kill(next(p for p in roles.procs if p.name == "depth"))
        retries = obs.get("actor-0", "depth_retries", 0)
        obs.wait(lambda: obs.get("actor-0", "depth_retries", 0) > retries + 2, 15,
                 "the actor to report the depth service missing")
        stalled = obs.get("actor-0", "env_steps")
        time.sleep(1.5)
        assert obs.get("actor-0", "env_steps") <= stalled + 1  # it waits: no invented ranges
        depth_roles(roles, cfg)  # back: the actor goes on by itself
        obs.wait(lambda: obs.get("actor-0", "env_steps") > stalled + 50
                 and 0 < obs.get("depth", "frames", 0) < 10_000, STARTUP_S,
                 "the actor to act again with the restarted service")
        actor = obs.latest["actor-0"]
        assert actor["depth_waited_s"] > 1.0
        assert obs.get("learner", "transitions_rejected") == 0


def test_hostile_input_to_the_depth_service(router, depth_weights):
    from protocol.messages import DepthRequest, decode_depth_reply

    cfg = fast_config("f-depth-hostile", [router], f"depth.weights={str(depth_weights)!r}")
    keys = Keys(cfg.run.name)
    e = cfg
    good = DepthRequest(1, 0, np.zeros((e.camera.height, e.camera.width, 3), np.uint8))
    with Roles() as roles, Observer(cfg) as obs:
        depth_roles(roles, cfg)
        obs.wait(lambda: obs.alive("depth") == [0], STARTUP_S, "the depth service")
        asker = obs.session
        wire = good.to_wire()

        def ask(payload: bytes) -> str:
            try:
                reply = query_one(asker, keys.depth_infer, payload, 10.0)
            except RuntimeError:
                return "error reply"
            return "no reply" if reply is None else (decode_depth_reply(reply).error
                                                      and "failure reply" or "ranges")

        rng = np.random.default_rng(3)
        malformed = [rng.bytes(int(n)) for n in rng.integers(1, 3000, 10)] + [
            b"", msgpack.packb([1, 2]), msgpack.packb(dict(wire, v=99), use_bin_type=True),
            msgpack.packb(dict(wire, type="transitions"), use_bin_type=True),
            msgpack.packb(dict(wire, rgb=dict(wire["rgb"], dtype="<f4")), use_bin_type=True),
            b"\x00" * (65 * 2 ** 20)]
        bad_frame = [DepthRequest(1, 1, np.zeros((4096, 4096, 3), np.uint8)).encode(),
                     DepthRequest(1, 2, np.zeros((e.camera.height, 7, 3), np.uint8)).encode()]
        answers = [ask(p) for p in malformed] + [ask(p) for p in bad_frame]
        assert answers == ["error reply"] * len(malformed) + ["failure reply"] * 2
        # A flood of garbage queries: each is answered with an error, none crashes it.
        for reply in [asker.get(keys.depth_infer, payload=b"\xc1", timeout=10.0)
                      for _ in range(300)]:
            assert all(r.err is not None for r in reply)
        assert ask(good.encode()) == "ranges"  # and a real frame still gets its ranges
        want = {"rejected_malformed": len(malformed) + 300, "rejected_bad_frame": 2}
        obs.wait(lambda: all(obs.get("depth", k) == n for k, n in want.items()), 10,
                 f"the depth service to count {want}")
        assert obs.get("depth", "rejected") == sum(want.values())
        assert roles.procs[0].is_alive()


# -- supervision and actor ids ------------------------------------------------------------------

def test_supervisor_backs_off_a_crash_loop_and_gives_up():
    from test_faults_harness import exit_with

    from deploy.supervisor import BACKOFF_S, Supervisor

    with Supervisor(max_restarts=3) as sup:
        child = sup.add("crasher", exit_with, 3, restart=True)
        starts, dead = [time.monotonic()], []
        deadline = time.monotonic() + 30
        while not dead and time.monotonic() < deadline:
            restarts = child.restarts
            dead = sup.poll()
            if child.restarts > restarts:
                starts.append(time.monotonic())
            time.sleep(0.02)
    assert dead == [child] and child.restarts == 3 and child.exit_codes == [3] * 4
    gaps = np.diff(starts)  # 0.5 s, 1 s, 2 s after each quick death (plus start-up)
    assert all(gap >= BACKOFF_S * 2 ** i for i, gap in enumerate(gaps)), gaps


def test_first_id_auto_is_stable_per_host_and_avoids_live_ids(router):
    from deploy.commands.actors import AUTO_BLOCK, auto_first_id, claim_first_id

    first = auto_first_id("gpu-box", 8, set(), set())
    assert first == auto_first_id("gpu-box", 8, set(), set())  # same host, same ids
    assert first % AUTO_BLOCK == 0 and first != auto_first_id("cpu-box", 8, set(), set())
    assert auto_first_id("gpu-box", 8, {first + 7}, set()) != first  # an id is taken
    assert auto_first_id("gpu-box", 8, set(), {first}) != first  # the block is claimed
    cfg = fast_config("f-ids", [router])
    a, b = open_session(cfg, "actors"), open_session(cfg, "actors")
    try:
        first_a, claim_a = claim_first_id(a, cfg, 4, hostname="same-host")
        first_b, claim_b = claim_first_id(b, cfg, 4, hostname="same-host")
        assert first_a != first_b  # the second one on the host moves on
        claim_a.undeclare()
        first_c, claim_c = claim_first_id(a, cfg, 4, hostname="same-host")
        assert first_c == first_a  # a restarted machine gets its ids back
    finally:
        a.close()
        b.close()


# -- memory ---------------------------------------------------------------------------------------

def test_zenoh_shared_memory_is_off_unless_configured():
    """zenoh 1.10 sends payloads over 3 KB between processes of one host through a
    16 MiB shared-memory pool per publisher, which the router and the subscribers keep
    mapped after the publisher is gone (~17 MB each per actor restart): zenav turns it
    off unless ``zenoh.shared_memory`` is set."""
    from deploy.runtime.config import RunConfig
    from deploy.runtime.session import zenoh_config

    cfg = RunConfig()
    for role in ("router", "learner", "actor"):
        assert zenoh_config(cfg, role).get_json("transport/shared_memory/enabled") == "false"
    cfg.zenoh.shared_memory = True
    assert zenoh_config(cfg, "actor").get_json("transport/shared_memory/enabled") == "true"


def test_publisher_restarts_do_not_grow_router_and_subscriber_memory(tmp_path):
    """Publishing sessions in processes of their own, one after the other (actor
    restarts), against one router and one learner-like subscriber: their RSS stays put."""
    out = tmp_path / "churn.json"
    proc = subprocess.run(
        [sys.executable, "bench/session_churn.py", "--sessions", "8", "--batches", "30",
         "--modes", "noshm", "--json", str(out)], cwd=Path(__file__).resolve().parents[1],
        capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())["results"][0]
    for role in ("router", "subscriber"):
        r = result[role]
        assert r["shm_mb_last"] == 0.0, r
        assert r["growth_mb_after_first"] < 6.0, r  # with shared memory on: +17 MB steps
