"""``zenav certs --out DIR --hosts HOST[,HOST...]``: a private CA and one certificate per
role for Zenoh TLS with mutual authentication, plus the role's Zenoh config files.

Written to ``DIR``:

- ``ca.pem`` (the CA certificate every process trusts) and ``ca-key.pem`` (the CA's
  private key: it signs new certificates; keep it off the deployment machines);
- ``<role>.pem`` / ``<role>-key.pem`` for each role (router, learner, actor, depth,
  recorder): common name = the role, which is what the router's access control matches
  (``cert_common_names``); the router's certificate also names every ``--hosts`` entry
  (DNS name or IP address) as a subject alternative name, because clients check the
  router's name against the endpoint they dial (``tls/HOST:7447``);
- with ``--actor-ids 0-7,8-15``, instead of the one ``actor`` certificate (which may
  write as any actor id), one per range, ``actor-0-7.pem`` (CN ``actor-0-7``; a single
  id: ``actor-3``), whose holder the router lets write only as those ids: put on
  ``transitions/<id>``, ``episodes/<id>``, ``camera/<id>``, ``metrics/actor-<id>`` and
  hold the liveliness token ``alive/actor/<id>`` (a rule per certificate in
  ``router.json5``; key expressions cannot say "0 to 7", so each id is listed);
- ``router.json5`` and ``<role>.json5``: the templates of ``deploy/tls/`` with
  ``${CERTS_DIR}`` (the absolute path of ``DIR``, or ``--install-dir``) and ``${ROLE}``
  filled in; a role reads its file through ``--set zenoh.config_file=...``.

Keys are ECDSA P-256 (PKCS#8 PEM, mode 0600); certificates are X.509 v3 with both
server and client authentication usages. Made with the ``openssl`` command line tool
(OpenSSL 1.1.1 or newer must be on PATH).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path

ROLES = ("router", "learner", "actor", "depth", "recorder")
"""Certificate common names; the access-control templates grant rights by these."""

TEMPLATES = Path(__file__).resolve().parents[1] / "tls"
"""``deploy/tls/``: ``router.json5`` and ``client.json5``."""

CA_NAME = "zenav-ca"
MAX_DAYS = 36_500  # 100 years; beyond, some X.509 libraries reject the dates

MAX_IDS_PER_CERT = 1024
"""Most actor ids one certificate may write as (each is listed in the router's rules)."""

ACTOR_RULES = ("actor-subscribe", "actor-in", "actor-ask", "actor-answers", "actor-claims",
               "watch-alive", "see-alive", "see-subscribers")
"""The rules of ``deploy/tls/router.json5`` every actor certificate has."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write")
    parser.add_argument("--hosts", required=True, metavar="HOST[,HOST...]",
                        help="names and addresses clients use to reach the router "
                             "(comma separated, e.g. gpu-box,10.0.0.1)")
    parser.add_argument("--days", type=int, default=825,
                        help=f"certificate lifetime, 1..{MAX_DAYS} days")
    parser.add_argument("--roles", default=",".join(ROLES),
                        help=f"roles to make certificates for (default: {','.join(ROLES)})")
    parser.add_argument("--install-dir", metavar="DIR",
                        help="where the files will live on the machines (written into the "
                             "JSON5 configs; default: --out as an absolute path)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an existing CA (else it is reused to sign)")
    parser.add_argument("--actor-ids", metavar="RANGES",
                        help="instead of one actor certificate for any id, one per id range "
                             "(e.g. 0-7,8-15: actor-0-7.pem may write only as actors 0..7)")


def san_entries(hosts: list[str]) -> list[str]:
    """``subjectAltName`` entries of ``hosts``: ``IP:`` for addresses, ``DNS:`` else."""
    out = []
    for host in hosts:
        try:
            out.append(f"IP:{ipaddress.ip_address(host.strip('[]'))}")
        except ValueError:
            out.append(f"DNS:{host}")
    return out


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise SystemExit("zenav certs: the openssl command line tool is not on PATH")
    done = subprocess.run([exe, *args], capture_output=True, text=True)
    if done.returncode != 0:
        detail = " ".join(done.stderr.split())  # openssl's lines, as one
        raise SystemExit(f"zenav certs: openssl {args[0]} failed: {detail}")


def _key(path: Path) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-out", str(path))
    path.chmod(0o600)


def make_ca(out: Path, days: int) -> None:
    """``ca.pem`` + ``ca-key.pem``: a self-signed CA that may only sign certificates."""
    _key(out / "ca-key.pem")
    _openssl("req", "-x509", "-new", "-key", str(out / "ca-key.pem"), "-subj",
             f"/CN={CA_NAME}", "-days", str(days), "-sha256", "-out", str(out / "ca.pem"),
             "-addext", "basicConstraints=critical,CA:TRUE,pathlen:0",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")


def make_leaf(out: Path, role: str, sans: list[str], days: int) -> None:
    """``<role>.pem`` + ``<role>-key.pem`` signed by the CA in ``out``, CN = ``role``."""
    key, cert = out / f"{role}-key.pem", out / f"{role}.pem"
    _key(key)
    ext = ("basicConstraints=critical,CA:FALSE\n"
           "keyUsage=critical,digitalSignature\n"
           "extendedKeyUsage=serverAuth,clientAuth\n"
           f"subjectAltName={','.join([f'DNS:{role}', *sans])}\n")
    with tempfile.TemporaryDirectory() as tmp:
        csr, extfile = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        extfile.write_text(ext)
        _openssl("req", "-new", "-key", str(key), "-subj", f"/CN={role}", "-out", str(csr))
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(out / "ca.pem"), "-CAkey",
                 str(out / "ca-key.pem"), "-set_serial", str(_serial()), "-days", str(days),
                 "-sha256", "-extfile", str(extfile), "-out", str(cert))


def _serial() -> int:
    return secrets.randbits(63) | 1


def parse_actor_ids(spec: str) -> list[tuple[int, int]]:
    """``"0-7,8-15,100"`` -> ``[(0, 7), (8, 15), (100, 100)]``: inclusive id ranges, one
    certificate each (at most MAX_IDS_PER_CERT ids; no id in two ranges)."""
    ranges: list[tuple[int, int]] = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        lo, _, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise SystemExit(f"zenav certs: --actor-ids {part!r}: expected ID or FIRST-LAST"
                             ) from None
        if not 0 <= first <= last or last - first + 1 > MAX_IDS_PER_CERT:
            raise SystemExit(f"zenav certs: --actor-ids {part!r}: need 0 <= FIRST <= LAST "
                             f"and at most {MAX_IDS_PER_CERT} ids")
        ranges.append((first, last))
    ranges.sort()
    if not ranges or any(a[1] >= b[0] for a, b in zip(ranges, ranges[1:])):
        raise SystemExit(f"zenav certs: --actor-ids {spec!r}: give disjoint id ranges")
    return ranges


def actor_name(first: int, last: int) -> str:
    """The common name (and file name) of the certificate of actor ids first..last."""
    return f"actor-{first}" if first == last else f"actor-{first}-{last}"


def _rule(rule_id: str, messages: list[str], key_exprs: list[str]) -> str:
    return (f'      {{ id: {json.dumps(rule_id)}, permission: "allow", flows: ["ingress"], '
            f'messages: {json.dumps(messages)},\n        key_exprs: '
            f'{json.dumps(key_exprs)} }},')


def actor_acl(ranges: list[tuple[int, int]] | None) -> dict[str, str]:
    """``${ACTOR_RULES}``, ``${ACTOR_SUBJECTS}`` and ``${ACTOR_POLICIES}`` of
    ``router.json5``: for ``ranges``, a subject, its own rules and a policy per
    certificate (its ids' keys and tokens); for None the one ``actor`` certificate that
    may use any id."""
    certs = ([(actor_name(a, b), [str(i) for i in range(a, b + 1)]) for a, b in ranges]
             if ranges else [("actor", None)])
    rules, subjects, policies = [], [], []
    for name, ids in certs:
        puts = ([f"zenav/*/{kind}/{i}" for i in ids for kind in ("transitions", "episodes",
                                                                "camera")]
                + [f"zenav/*/metrics/actor-{i}" for i in ids]) if ids else [
            "zenav/*/transitions/*", "zenav/*/episodes/*", "zenav/*/camera/*",
            "zenav/*/metrics/actor-$*"]
        tokens = [f"zenav/*/alive/actor/{i}" for i in ids] if ids else [
            "zenav/*/alive/actor/*"]
        rules += [_rule(f"{name}-put", ["put"], puts),
                  _rule(f"{name}-alive", ["liveliness_token"], tokens)]
        subjects.append(f"      {{ id: {json.dumps(name)}, cert_common_names: "
                        f"[{json.dumps(name)}] }},")
        own = json.dumps([f"{name}-put", f"{name}-alive", *ACTOR_RULES])
        policies.append(f"      {{ id: {json.dumps(name)}, subjects: [{json.dumps(name)}],"
                        f"\n        rules: {own} }},")
    return {"${ACTOR_RULES}": "\n".join(rules), "${ACTOR_SUBJECTS}": "\n".join(subjects),
            "${ACTOR_POLICIES}": "\n".join(policies)}


def render(template: str, certs_dir: str, role: str,
           fills: dict[str, str] | None = None) -> str:
    """A ``deploy/tls`` template with ``${CERTS_DIR}``, ``${ROLE}`` and ``fills``
    (placeholder -> text) filled in."""
    for key, text in (fills or {}).items():
        template = template.replace(key, text)
    return template.replace("${CERTS_DIR}", certs_dir).replace("${ROLE}", role)


def write_configs(out: Path, roles: list[str], certs_dir: str,
                  actor_ranges: list[tuple[int, int]] | None = None) -> list[Path]:
    """``router.json5`` and one ``<role>.json5`` per client role (an actor
    certificate's name among them), from the templates."""
    written = []
    client = (TEMPLATES / "client.json5").read_text()
    for role in roles:
        if role == "router":
            text = render((TEMPLATES / "router.json5").read_text(), certs_dir, role,
                          actor_acl(actor_ranges))
        else:
            text = render(client, certs_dir, role)
        path = out / f"{role}.json5"
        path.write_text(text)
        written.append(path)
    return written


def make_certs(out: str | Path, hosts: list[str], roles: list[str] = list(ROLES),
               days: int = 825, install_dir: str | None = None,
               force: bool = False, actor_ids: str | None = None) -> list[Path]:
    """Everything :mod:`this command <deploy.commands.certs>` writes; returns the files.
    ``actor_ids`` (``"0-7,8-15"``): the actor certificates per id range
    (:func:`parse_actor_ids`) instead of one for any id."""
    out = Path(out).resolve()
    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise SystemExit(f"zenav certs: unknown role(s) {unknown}; known: {list(ROLES)}")
    if not hosts or not all(hosts):
        raise SystemExit("zenav certs: --hosts needs at least one name or address")
    if not 1 <= days <= MAX_DAYS:
        raise SystemExit(f"zenav certs: --days must be 1..{MAX_DAYS}, got {days}")
    if out.exists() and not out.is_dir():
        raise SystemExit(f"zenav certs: --out {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(f"zenav certs: cannot make --out {out}: {exc.strerror}") from None
    if force or not (out / "ca.pem").exists() or not (out / "ca-key.pem").exists():
        make_ca(out, days)
    sans = san_entries(hosts)
    ranges = parse_actor_ids(actor_ids) if actor_ids else None
    if ranges and "actor" in roles:  # the per-range certificates replace the one
        at = roles.index("actor")
        roles = [*roles[:at], *(actor_name(a, b) for a, b in ranges), *roles[at + 1:]]
    for role in roles:
        make_leaf(out, role, sans if role == "router" else [], days)
    configs = write_configs(out, roles, install_dir or str(out), ranges)
    return [out / "ca.pem", *(out / f"{r}.pem" for r in roles), *configs]


def run(args: argparse.Namespace) -> int:
    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    roles = [r.strip() for r in args.roles.split(",") if r.strip()]
    files = make_certs(args.out, hosts, roles, args.days, args.install_dir, args.force,
                       args.actor_ids)
    print(f"zenav certs: CA and certificates for {', '.join(roles)} in {Path(args.out)}; "
          f"router names: {', '.join(hosts)}")
    for path in files:
        print(f"  {path.name}")
    print("Copy ca.pem, <role>.pem, <role>-key.pem and <role>.json5 to each machine; keep "
          "ca-key.pem elsewhere.")
    return 0
