"""TLS with mutual authentication and access control, with the shipped templates
(``deploy/tls/``) and certificates made by ``zenav certs``: a real router process, real
sessions. Without a certificate of our CA nobody connects; with an actor certificate
nobody can pose as the learner; with per-id actor certificates (``--actor-ids``) no
actor can write as another; the roles train with exactly the rights they are given.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.commands import certs
from deploy.runtime.session import free_tcp_endpoint, open_session, wait_for, wait_for_router
from test_faults_harness import Observer, Roles, fast_config

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="zenav certs needs the openssl command line tool")


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A CA and every role's certificate and config, through the command's own entry."""
    out = tmp_path_factory.mktemp("pki")
    parser = argparse.ArgumentParser()
    certs.add_arguments(parser)
    assert certs.run(parser.parse_args(["--out", str(out), "--hosts",
                                        "localhost,127.0.0.1"])) == 0
    return out


@pytest.fixture(scope="module")
def pki_ids(tmp_path_factory) -> Path:
    """As ``pki``, with actor certificates per id range: ``actor-0-1`` and ``actor-5``."""
    out = tmp_path_factory.mktemp("pki-ids")
    parser = argparse.ArgumentParser()
    certs.add_arguments(parser)
    assert certs.run(parser.parse_args(["--out", str(out), "--hosts", "localhost,127.0.0.1",
                                        "--actor-ids", "0-1,5"])) == 0
    return out


def _serve(pki: Path):
    """A router process with ``pki``'s ``router.json5`` (TLS, mTLS, ACL) on a free port."""
    endpoint = "tls/127.0.0.1:" + free_tcp_endpoint().rsplit(":", 1)[1]
    cfg = fast_config("tls", [endpoint], f"zenoh.config_file={json.dumps(str(pki / 'router.json5'))}")
    with Roles() as roles:
        roles.router(cfg, [endpoint])
        client = config(pki, "recorder", endpoint)
        assert wait_for(lambda: _can_open(client), 30), "the TLS router did not come up"
        yield endpoint, roles


@pytest.fixture
def tls_router(pki):
    yield from _serve(pki)


@pytest.fixture
def tls_router_ids(pki_ids):
    yield from _serve(pki_ids)


def config(pki: Path, role: str | None, endpoint: str, *extra: str):
    """A client config of ``role`` (its certificate) or, for None, no config file."""
    sets = [f"zenoh.config_file={json.dumps(str(pki / f'{role}.json5'))}"] if role else []
    return fast_config("tls", [endpoint], *sets, *extra)


def _can_open(cfg) -> bool:
    try:
        open_session(cfg, "probe").close()
        return True
    except ConnectionError:
        return False


def test_certificates_name_their_role_and_the_router_hosts(pki):
    import subprocess

    for role in certs.ROLES:
        text = subprocess.run(["openssl", "x509", "-in", str(pki / f"{role}.pem"), "-noout",
                               "-subject", "-ext", "subjectAltName"], capture_output=True,
                              text=True, check=True).stdout
        assert f"CN = {role}" in text or f"CN={role}" in text
        if role == "router":
            assert "DNS:localhost" in text and "IP Address:127.0.0.1" in text
        assert (pki / f"{role}-key.pem").stat().st_mode & 0o077 == 0  # private key: 0600
        assert (pki / f"{role}.json5").exists()
    assert "${" not in (pki / "actor.json5").read_text()  # every placeholder filled
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(pki / "ca.pem"),
                             str(pki / "actor.pem")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


def test_a_client_without_our_certificate_cannot_connect(pki, tls_router, tmp_path):
    endpoint, _ = tls_router
    plain = config(pki, None, endpoint)  # no TLS settings at all
    with pytest.raises(ConnectionError):
        open_session(plain, "intruder")
    ca_only = tmp_path / "ca-only.json5"  # trusts the router, shows no certificate
    ca_only.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(pki / "ca.pem")}}}}))
    with pytest.raises(ConnectionError):
        open_session(fast_config("tls", [endpoint],
                                 f"zenoh.config_file={json.dumps(str(ca_only))}"), "intruder")
    other = tmp_path / "other"  # a certificate named "learner", from another CA
    certs.make_certs(other, ["localhost", "127.0.0.1"], ["learner"])
    forged = json.loads(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(pki / "ca.pem"), "enable_mtls": True,
        "connect_certificate": str(other / "learner.pem"),
        "connect_private_key": str(other / "learner-key.pem")}}}}))
    (other / "client.json5").write_text(json.dumps(forged))
    with pytest.raises(ConnectionError):
        open_session(fast_config("tls", [endpoint], "zenoh.config_file=" + json.dumps(
            str(other / "client.json5"))), "intruder")
    # The same kind of client with a certificate of our CA gets in.
    session = open_session(config(pki, "actor", endpoint), "actor")
    assert wait_for_router(session, 5)
    session.close()


@contextlib.contextmanager
def sessions_of(pki: Path, endpoint: str, roles: dict[str, str]) -> Iterator[dict]:
    """A session per name, each with its role's certificate; all closed afterwards."""
    sessions = {name: open_session(config(pki, role, endpoint), role)
                for name, role in roles.items()}
    try:
        yield sessions
    finally:
        for s in sessions.values():
            s.close()


def test_an_actor_certificate_cannot_pose_as_the_learner(pki, tls_router):
    endpoint, _ = tls_router
    run = "zenav/tls"
    heard: dict[str, list[bytes]] = {"learner": [], "other_actor": [], "recorder": []}

    def listen(name: str, key: str) -> None:
        sessions[name].declare_subscriber(f"{run}/{key}", lambda s: heard[name].append(
            s.payload.to_bytes()))

    with sessions_of(pki, endpoint, {"learner": "learner", "real": "learner",
                                     "actor": "actor", "other_actor": "actor",
                                     "recorder": "recorder"}) as sessions:
        listen("learner", "weights")
        listen("learner", "transitions/*")
        listen("other_actor", "weights")
        listen("other_actor", "metrics/learner")
        listen("recorder", "**")
        time.sleep(1.0)  # declarations reach the router
        actor, real = sessions["actor"], sessions["real"]
        actor.put(f"{run}/weights", b"forged weights")
        actor.put(f"{run}/metrics/learner", b"forged receipts")
        actor.put(f"{run}/transitions/3", b"actor data")  # allowed
        real.put(f"{run}/weights", b"real weights")  # allowed: a learner certificate
        real.put(f"{run}/metrics/learner", b"learner metrics")
        real.put(f"{run}/transitions/4", b"learner data")  # a learner publishes no data
        assert wait_for(lambda: len(heard["recorder"]) >= 3 and len(heard["other_actor"]) >= 2
                        and heard["learner"], 10), heard
        time.sleep(0.5)  # anything forged would have arrived by now
        assert heard["learner"] == [b"actor data"]  # no weights for a learner at all
        assert sorted(heard["other_actor"]) == [b"learner metrics", b"real weights"]
        assert sorted(heard["recorder"]) == [b"actor data", b"learner metrics",
                                             b"real weights"]
        # Nor can an actor answer weights/latest in the learner's place.
        actor.declare_queryable(f"{run}/weights/latest",
                                lambda q: q.reply(q.key_expr, b"forged"))
        time.sleep(0.5)
        replies = list(sessions["other_actor"].get(f"{run}/weights/latest", timeout=1.0))
        assert [r.ok for r in replies if r.ok is not None] == []


def test_the_roles_train_over_tls_with_access_control(pki, tls_router, tmp_path):
    endpoint, roles = tls_router
    roles.learner(config(pki, "learner", endpoint), tmp_path / "run")
    roles.actor(config(pki, "actor", endpoint), 0)
    with Observer(config(pki, "recorder", endpoint)) as obs:  # the recorder hears all
        trains(obs, 0, "transitions in, weights out, liveliness through the ACL",
               lambda: obs.get("actor-0", "learner_alive") is True)
        assert obs.get("actor-0", "weights_received") >= 1


def trains(obs: Observer, actor_id: int, what: str, also=lambda: True) -> None:
    """The learner takes over 200 of ``actor_id``'s transitions, rejects none, and the
    actor acts with its weights (and ``also()`` holds)."""
    obs.wait(lambda: obs.get("learner", f"actor{actor_id}_received", 0) > 200
             and obs.get(f"actor-{actor_id}", "policy_version", -1) > 0 and also(), 90, what)
    m = obs.latest["learner"]
    assert m["transitions_rejected"] == 0 and m["actors_alive"] == 1


def test_an_actor_certificate_writes_only_as_its_own_actor_ids(pki_ids, tls_router_ids):
    """``actor-0-1`` may put transitions, episodes, metrics and hold tokens as actors 0
    and 1 only; as actor 5 (``actor-5``'s) or 2 (nobody's) it reaches nobody."""
    endpoint, _ = tls_router_ids
    run = "zenav/tls"
    assert sorted(p.name for p in pki_ids.glob("actor*.pem")) == [
        "actor-0-1-key.pem", "actor-0-1.pem", "actor-5-key.pem", "actor-5.pem"]
    heard: list[str] = []
    tokens: list[str] = []
    roles = ("learner", "actor-0-1", "actor-5", "recorder")
    with sessions_of(pki_ids, endpoint, {r: r for r in roles}) as sessions:
        sessions["recorder"].declare_subscriber(f"{run}/**", lambda s: heard.append(
            str(s.key_expr)))
        sessions["learner"].liveliness().declare_subscriber(
            f"{run}/alive/actor/*", lambda s: tokens.append(str(s.key_expr)), history=True)
        time.sleep(1.0)  # declarations reach the router
        mine, other = sessions["actor-0-1"], sessions["actor-5"]
        for kind in ("transitions", "episodes", "camera"):
            for i in (0, 1, 2, 5):
                mine.put(f"{run}/{kind}/{i}", b"x")
        for i in (0, 1, 2, 5):
            mine.put(f"{run}/metrics/actor-{i}", b"x")
        other.put(f"{run}/transitions/5", b"x")
        kept = [mine.liveliness().declare_token(f"{run}/alive/actor/{i}") for i in (1, 5)]
        expected = sorted([f"{run}/{kind}/{i}" for kind in ("transitions", "episodes",
                                                              "camera") for i in (0, 1)]
                          + [f"{run}/metrics/actor-{i}" for i in (0, 1)]
                          + [f"{run}/transitions/5"])
        assert wait_for(lambda: len(heard) >= len(expected) and tokens, 10), heard
        time.sleep(0.5)  # anything forged would have arrived by now
        assert sorted(heard) == expected
        assert tokens == [f"{run}/alive/actor/1"]
        assert len(kept) == 2


def test_actors_train_over_tls_with_per_id_certificates(pki_ids, tls_router_ids, tmp_path):
    endpoint, roles = tls_router_ids
    roles.learner(config(pki_ids, "learner", endpoint), tmp_path / "run")
    roles.actor(config(pki_ids, "actor-0-1", endpoint), 1)
    with Observer(config(pki_ids, "recorder", endpoint)) as obs:
        trains(obs, 1, "actor 1 training through the per-id ACL")
