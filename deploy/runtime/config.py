"""The run configuration: one TOML file that every zenav process reads.

Each section is a dataclass whose defaults are the paper's values (Tran & Ly) or, where
the paper is silent, a documented choice. A field's
``metadata`` may carry ``min`` / ``max`` (inclusive), ``choices`` and ``check`` (a
function returning what is wrong with a value, or None); loading checks types and ranges
and names the offending key and file in the error. Every integer is within int64 (the
wire's integers), whatever its own range; the run name is a key-expression chunk and
Zenoh endpoints are ``<scheme>/<host>:<port>``, so a bad value fails here, once, instead
of in every process that uses it.

Usage::

    cfg = load_config("deploy/default.toml", ["actors.count=4", "env.obs=camera"])
    cfg.actors.count  # 4
"""

from __future__ import annotations

import dataclasses
import hashlib
import ipaddress
import json
import re
import tomllib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.codec import INT64_MAX, NAME_PATTERN


class ConfigError(ValueError):
    """A configuration file or override is wrong; the message names key and source."""


def _f(default: Any, doc: str, *, min: float | None = None, max: float | None = None,
       choices: tuple | None = None, check: Callable[[Any], str | None] | None = None
       ) -> Any:
    """A dataclass field with a docstring and optional range / choice / ``check``
    constraints (``check(value)`` says what is wrong, None when nothing is)."""
    meta = {"doc": doc, "min": min, "max": max, "choices": choices, "check": check}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


_NAME_RE = re.compile(NAME_PATTERN)


def check_run_name(value: str) -> str | None:
    """Why ``value`` is no key-expression chunk (:data:`protocol.codec.NAME_PATTERN`)."""
    if _NAME_RE.fullmatch(value):
        return None
    return (f"{value!r} is not a valid name: use 1-128 of A-Z a-z 0-9 _ . - (not starting "
            f"with . or -), no / * $ ? # or spaces")


HOST_PORT_SCHEMES = ("tcp", "udp", "tls", "quic", "ws")
"""Zenoh link schemes whose address is ``host:port``."""
PATH_SCHEMES = ("unixsock-stream",)
"""Zenoh link schemes whose address is a path."""
_HOST_RE = re.compile(r"[A-Za-z0-9_]([A-Za-z0-9_.-]{0,252})")


def check_endpoint(value: str) -> str | None:
    """Why ``value`` is not a Zenoh endpoint ``<scheme>/<host>:<port>[?meta][#config]``
    (port 1-65535, host a name, an IPv4 or a bracketed IPv6 address), or None."""
    form = (f"{value!r} is not an endpoint: expected <scheme>/<host>:<port>, e.g. "
            f"tcp/10.0.0.1:7447 (schemes: {', '.join(HOST_PORT_SCHEMES + PATH_SCHEMES)})")
    scheme, slash, rest = value.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not slash or not address:
        return form
    if scheme in PATH_SCHEMES:
        return None
    if scheme not in HOST_PORT_SCHEMES:
        return form
    host, colon, port = address.rpartition(":")
    if not colon or not host:
        return form
    if not (port.isascii() and port.isdigit() and 1 <= int(port) <= 65535):
        return f"{value!r}: port {port!r} is not a number from 1 to 65535"
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{value!r}: {host} is not an IPv6 address"
    elif not _HOST_RE.fullmatch(host):
        return f"{value!r}: {host!r} is not a host name or address"
    return None


@dataclass
class RunSection:
    name: str = _f("zenav", "run name; every key expression lives under zenav/<name>/ "
                   "(1-128 of A-Z a-z 0-9 _ . -)", check=check_run_name)
    seed: int = _f(0, "base random seed; actor i uses seed + i", min=0)
    run_dir: str = _f("runs/latest", "where checkpoints, run.mcap and summary.json go")


@dataclass
class ZenohSection:
    mode: str = _f("peer", "zenoh session mode of non-router processes",
                   choices=("peer", "client"))
    connect: list[str] = _f([], "endpoints to connect to, e.g. tcp/10.0.0.1:7447",
                            check=check_endpoint)
    listen: list[str] = _f([], "endpoints the router listens on (zenav up: loopback)",
                           check=check_endpoint)
    multicast_scouting: bool = _f(False, "multicast discovery; off so nothing leaves the host")
    config_file: str = _f("", "optional zenoh JSON5 config merged first (TLS, ACL)")
    shared_memory: bool = _f(False, "Zenoh shared memory between processes of one host; "
                             "off: zenoh 1.10 keeps each gone publisher's 16 MiB pool "
                             "mapped in its subscribers (bench/session_churn.py)")


@dataclass
class EnvSection:
    world: str = _f("env2", "built-in world (env1, env2, eval1, eval2) or scenario file")
    obs: str = _f("laser", "range source of the observation", choices=("laser", "camera"))
    n_beams: int = _f(10, "ranges in the observation, laser or pseudo-laser (paper: 10)",
                      min=1, max=360)
    max_episode_steps: int = _f(1000, "time limit (truncation) in control steps", min=1)
    goal_tolerance_m: float = _f(0.2, "c_d: goal reached when distance <= this", min=0.01)


@dataclass
class RobotSection:
    v_min: float = _f(0.0, "linear speed at action -1, m/s")
    v_max: float = _f(0.22, "linear speed at action +1, m/s (Burger max)", min=0.0)
    w_max: float = _f(2.0, "angular speed at action +-1, rad/s", min=0.0)
    control_dt_s: float = _f(0.1, "seconds between actions", min=0.005, max=2.0)
    physics_dt_s: float = _f(0.02, "fixed physics step, seconds", min=0.0005, max=0.1)


@dataclass
class LaserSection:
    fov_deg: float = _f(180.0, "laser field of view, degrees (Tai et al.: -90..+90); also "
                        "the span of the camera's scan memory", min=1.0, max=360.0)
    rays_per_beam: int = _f(1, "rays per laser beam, spread over its sector; each range is "
                            "their minimum (sees thin obstacles between beams); paper: 1",
                            min=1, max=32)
    range_min_m: float = _f(0.12, "minimum range (LDS-01), laser and pseudo-laser", min=0.0)
    range_max_m: float = _f(3.5, "maximum range (LDS-01), laser and pseudo-laser",
                            min=0.1, max=100.0)
    noise_std_m: float = _f(0.0, "Gaussian noise added to each range (also the raycast "
                            "camera backend's)", min=0.0)


@dataclass
class CameraSection:
    width: int = _f(128, "camera image width, pixels", min=8, max=4096)
    height: int = _f(96, "camera image height, pixels", min=8, max=4096)
    hfov_deg: float = _f(80.0, "camera horizontal field of view, degrees",
                         min=10.0, max=170.0)
    columns_per_beam: int = _f(1, "image columns per pseudo-laser beam, spread over its "
                               "sector; each range is their minimum (the camera's "
                               "laser.rays_per_beam); paper: 1", min=1, max=64)
    memory_s: float = _f(0.0, "remember the camera's hits for this long (odometry frame) "
                         "and observe a laser-like scan over laser.fov_deg, each beam the "
                         "nearest point in its sector (actors/scan_memory.py); 0 = the "
                         "camera's own beams (paper)", min=0.0, max=60.0)
    depth_backend: str = _f("oracle", "range source in camera mode: the depth service over "
                            "Zenoh, the ground-truth 'oracle' depth row, or 'raycast': the "
                            "oracle's ranges cast as rays along the camera beams, no image "
                            "rendered (about 4x faster training; no camera frames recorded)",
                            choices=("service", "oracle", "raycast"))


@dataclass
class RewardSection:
    r_arrive: float = _f(150.0, "reward on reaching a goal (paper)")
    r_collision: float = _f(-200.0, "reward on a collision (paper)")
    c_r: float = _f(500.0, "progress reward factor, per metre of goal distance (paper)")


@dataclass
class RandomisationSection:
    start_jitter_m: float = _f(0.0, "uniform jitter of the start position, m", min=0.0)
    random_layouts: float = _f(0.0, "share of training episodes played in a fresh random "
                               "office-like layout (rooms, doors, furniture; "
                               "actors.layouts.room_layout) instead of env.world; 0 = never",
                               min=0.0, max=1.0)


RENAMED = {
    **{f"env.{k}": f"robot.{k}" for k in ("v_min", "v_max", "w_max", "control_dt_s",
                                          "physics_dt_s")},
    "env.fov_deg": "laser.fov_deg", "env.laser_rays_per_beam": "laser.rays_per_beam",
    "env.range_min_m": "laser.range_min_m", "env.range_max_m": "laser.range_max_m",
    "env.laser_noise_std_m": "laser.noise_std_m",
    "env.camera_width": "camera.width", "env.camera_height": "camera.height",
    "env.camera_hfov_deg": "camera.hfov_deg",
    "env.camera_columns_per_beam": "camera.columns_per_beam",
    "env.camera_memory_s": "camera.memory_s", "env.depth_backend": "camera.depth_backend",
    **{f"env.{k}": f"reward.{k}" for k in ("r_arrive", "r_collision", "c_r")},
    **{f"env.{k}": f"randomisation.{k}" for k in ("start_jitter_m", "random_layouts")},
}
"""Old key -> new key: an old name fails with a message that names the new one."""

REMOVED = {k: "not adopted by any shipped policy and removed (RESULTS.md cites the "
              "commit that had it)"
           for k in ("env.c_near", "env.near_m", "env.bumper_margin_m",
                     "env.camera_clear_min_m", "env.narrow_gaps")}


@dataclass
class ActorsSection:
    count: int = _f(2, "number of actor processes", min=1, max=1024)
    first_id: int = _f(0, "id of the first actor; ids never collide across machines", min=0)
    batch_size: int = _f(64, "transitions per published batch", min=1, max=65536)
    max_delay_s: float = _f(0.25, "publish a partial batch after this long", min=0.0)
    random_steps: int = _f(0, "act uniformly at random for at least this many steps "
                           "(always until the first weights arrive)", min=0)
    max_in_flight: int = _f(1024, "pause while more transitions than this are sent but "
                            "not yet confirmed by the learner (bounds policy lag); 0 = "
                            "never pause", min=0)
    restart: bool = _f(True, "zenav up restarts an actor that died")
    threads: int = _f(1, "torch / BLAS threads per actor", min=1, max=1024)
    resend_buffer: int = _f(25_000, "transitions an actor keeps until the learner's "
                            "checkpoint holds them, to send again to a restarted learner "
                            "(about 200 bytes each); the actor pauses while it is full",
                            min=1024)
    finish_wait_s: float = _f(30.0, "at stop, wait this long for a learner (one that is "
                              "down may come back) to receive and checkpoint what this "
                              "actor sent; what it did not is reported as unconfirmed",
                              min=0.0)


@dataclass
class LearnerSection:
    algo: str = _f("sac", "learning algorithm", choices=("sac", "ddpg"))
    device: str = _f("cpu", "torch device", choices=("cpu", "cuda"))
    backend: str = _f("compiled", "how SAC / DDPG compute an update, the same math "
                      "(learner/README.md): compiled = losses, gradients, Adam and Polyak as "
                      "one torch.compile graph, compiled at the first update (tens of "
                      "seconds, once); autograd = eager PyTorch, readable top to bottom",
                      choices=("compiled", "autograd"))
    threads: int = _f(1, "torch intra-op threads of the learner", min=1, max=1024)
    replay_capacity: int = _f(100_000, "replay buffer size (paper); it is allocated at "
                              "start", min=1, max=10_000_000)
    batch_size: int = _f(128, "minibatch size (paper); at most replay_capacity", min=1,
                         max=65_536)
    warmup_steps: int = _f(1000, "transitions in the buffer before the first update "
                           "(above replay_capacity: never)", min=0, max=10**12)
    utd_ratio: float = _f(1.0, "gradient updates per received transition", min=0.0)
    max_behind: int = _f(500, "rate limiter: actors pause while the learner owes more "
                         "updates than this (to keep utd_ratio); 0 = never (updates "
                         "decoupled from data)", min=0, max=1_000_000_000)
    broadcast_every: int = _f(200, "broadcast weights every K updates", min=1)
    checkpoint_every_s: float = _f(120.0, "periodic checkpoint interval", min=1.0)
    save_replay: bool = _f(True, "store the replay buffer in checkpoints")
    keep_checkpoints: int = _f(3, "periodic checkpoints kept in RUN_DIR/checkpoints", min=1)
    warm_start: str = _f("", "MCAP file whose transitions fill the buffer first")
    seq_window: int = _f(1024, "an actor's batch more than this many sequence numbers "
                         "ahead of the one expected is rejected (seq_out_of_window) and "
                         "moves nothing", min=1)
    reward_limit: float = _f(1000.0, "transitions with |reward| above this are rejected "
                             "(out_of_bounds); at least the largest |reward| of [reward]",
                             min=0.0)


@dataclass
class SACSection:
    hidden: list[int] = _f([256, 256], "hidden layer widths of actor and critics", min=1,
                           max=65_536)
    activation: str = _f("relu", "hidden activation", choices=("relu", "elu", "tanh"))
    lr_actor: float = _f(1e-4, "Adam learning rate (paper)", min=0.0)
    lr_critic: float = _f(1e-4, "Adam learning rate (paper)", min=0.0)
    lr_alpha: float = _f(1e-4, "Adam learning rate of log alpha", min=0.0)
    gamma: float = _f(0.99, "discount (Haarnoja et al.)", min=0.0, max=1.0)
    tau: float = _f(0.005, "Polyak factor of target networks (Haarnoja et al.)",
                    min=0.0, max=1.0)
    alpha: float = _f(0.2, "initial / fixed entropy temperature", min=0.0)
    autotune_alpha: bool = _f(True, "tune alpha toward target_entropy")
    target_entropy: float = _f(-2.0, "target entropy, -|A| (Haarnoja et al.)")


@dataclass
class DDPGSection:
    hidden: list[int] = _f([512, 512, 512], "hidden widths (Tai et al.: 3 x 512)", min=1,
                           max=65_536)
    activation: str = _f("relu", "hidden activation", choices=("relu", "elu", "tanh"))
    lr_actor: float = _f(1e-4, "Adam learning rate (paper / Tai et al.)", min=0.0)
    lr_critic: float = _f(1e-4, "Adam learning rate (paper)", min=0.0)
    gamma: float = _f(0.99, "discount", min=0.0, max=1.0)
    tau: float = _f(0.005, "Polyak factor of target networks", min=0.0, max=1.0)
    noise: str = _f("gaussian", "exploration noise", choices=("gaussian", "ou"))
    noise_std: float = _f(0.2, "noise scale in action units [-1, 1]", min=0.0)
    ou_theta: float = _f(0.15, "Ornstein-Uhlenbeck mean reversion", min=0.0)


@dataclass
class DepthSection:
    model: str = _f("small", "network variant", choices=("small", "resnet18"))
    weights: str = _f("", "checkpoint file or monodepth2 folder; empty = shipped default")
    device: str = _f("cpu", "torch device of the depth service", choices=("cpu", "cuda"))
    threads: int = _f(1, "torch threads of the depth service", min=1, max=1024)
    max_batch: int = _f(8, "frames per forward pass", min=1, max=1024)
    max_wait_ms: float = _f(5.0, "wait this long to fill a batch", min=0.0)
    timeout_s: float = _f(5.0, "actor's query timeout before it retries", min=0.01)
    row_band: int = _f(1, "rows sampled around the middle row (1 = the paper)", min=1,
                       max=4096)
    min_depth_m: float = _f(0.1, "disp_to_depth minimum depth", min=0.0)
    max_depth_m: float = _f(100.0, "disp_to_depth maximum depth", min=0.0)


@dataclass
class RecorderSection:
    enabled: bool = _f(True, "zenav up records zenav/<run>/** to run.mcap")
    path: str = _f("", "output file; empty = RUN_DIR/run.mcap")
    chunk_size: int = _f(262_144, "MCAP chunk size in bytes", min=1024, max=2**30)
    flush_interval_s: float = _f(1.0, "close a chunk at least this often", min=0.01)
    camera_every: int = _f(10, "record every k-th camera frame as CompressedImage", min=1)
    foxglove: bool = _f(True, "also write Foxglove channels (pose, scan, tf, camera, "
                        "episodes, metrics) next to the raw ones")
    viz_hz: float = _f(30.0, "Foxglove pose / scan / tf per actor at most this often "
                       "(wall-clock Hz of the rows; 0 = every env step)", min=0.0)
    image_format: str = _f("jpeg", "encoding of recorded camera frames",
                           choices=("jpeg", "png"))


@dataclass
class RunConfig:
    run: RunSection = field(default_factory=RunSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    env: EnvSection = field(default_factory=EnvSection)
    robot: RobotSection = field(default_factory=RobotSection)
    laser: LaserSection = field(default_factory=LaserSection)
    camera: CameraSection = field(default_factory=CameraSection)
    reward: RewardSection = field(default_factory=RewardSection)
    randomisation: RandomisationSection = field(default_factory=RandomisationSection)
    actors: ActorsSection = field(default_factory=ActorsSection)
    learner: LearnerSection = field(default_factory=LearnerSection)
    sac: SACSection = field(default_factory=SACSection)
    ddpg: DDPGSection = field(default_factory=DDPGSection)
    depth: DepthSection = field(default_factory=DepthSection)
    recorder: RecorderSection = field(default_factory=RecorderSection)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)

    def hash(self) -> str:
        """Short stable hash of the whole configuration (stamped on exported policies)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def to_toml(self) -> str:
        """The configuration as TOML text that :func:`load_config` reads back."""
        lines: list[str] = []
        for section, values in self.to_dict().items():
            lines.append(f"[{section}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
            lines.append("")
        return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _check_value(value: Any, hint: Any, fld: dataclasses.Field, where: str) -> Any:
    """Check one value against its type hint and constraints; return it (coerced)."""
    origin = typing.get_origin(hint)
    if origin is list:
        (item_hint,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        return [_check_scalar(v, item_hint, fld, f"{where}[{i}]") for i, v in enumerate(value)]
    return _check_scalar(value, hint, fld, where)


def _check_scalar(value: Any, hint: Any, fld: dataclasses.Field, where: str) -> Any:
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        str: isinstance(value, str),
    }[hint]
    if not ok:
        raise ConfigError(f"{where}: expected {hint.__name__}, got "
                          f"{type(value).__name__} {value!r}")
    if hint is int and not -INT64_MAX - 1 <= value <= INT64_MAX:
        raise ConfigError(f"{where}: {value} does not fit in a 64-bit integer")
    if hint is float:
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
    meta = fld.metadata
    if meta.get("choices") and value not in meta["choices"]:
        raise ConfigError(f"{where}: {value!r} is not one of {list(meta['choices'])}")
    if meta.get("min") is not None and value < meta["min"]:
        raise ConfigError(f"{where}: {value!r} is below the minimum {meta['min']}")
    if meta.get("max") is not None and value > meta["max"]:
        raise ConfigError(f"{where}: {value!r} is above the maximum {meta['max']}")
    if meta.get("check") is not None and (problem := meta["check"](value)) is not None:
        raise ConfigError(f"{where}: {problem}")
    return value


def _apply(cfg: RunConfig, data: dict[str, Any], source: str, cross: bool = True) -> None:
    """Overlay a parsed TOML mapping onto ``cfg`` in place, validating every key, then
    (``cross``) the constraints between keys."""
    sections = {f.name: f for f in dataclasses.fields(cfg)}
    for sname, svalues in data.items():
        if sname not in sections:
            raise ConfigError(f"{source}: unknown section [{sname}]; known: {sorted(sections)}")
        if not isinstance(svalues, dict):
            raise ConfigError(f"{source}: [{sname}] must be a table")
        section = getattr(cfg, sname)
        hints = typing.get_type_hints(type(section))
        fields = {f.name: f for f in dataclasses.fields(section)}
        for key, value in svalues.items():
            where = f"{source}: {sname}.{key}"
            if f"{sname}.{key}" in RENAMED:
                raise ConfigError(f"{where}: renamed to {RENAMED[f'{sname}.{key}']}")
            if f"{sname}.{key}" in REMOVED:
                raise ConfigError(f"{where}: {REMOVED[f'{sname}.{key}']}")
            if key not in fields:
                raise ConfigError(f"{where}: unknown key; known keys of [{sname}]: "
                                  f"{sorted(fields)}")
            setattr(section, key, _check_value(value, hints[key], fields[key], where))
    if cross:
        _check_cross(cfg, source)


def _check_cross(cfg: RunConfig, source: str) -> None:
    if cfg.laser.range_min_m >= cfg.laser.range_max_m:
        raise ConfigError(f"{source}: laser.range_min_m must be below laser.range_max_m")
    if cfg.robot.v_min > cfg.robot.v_max:
        raise ConfigError(f"{source}: robot.v_min must not exceed robot.v_max")
    if cfg.robot.physics_dt_s > cfg.robot.control_dt_s:
        raise ConfigError(f"{source}: robot.physics_dt_s must not exceed robot.control_dt_s")
    for name in ("sac", "ddpg"):
        if not getattr(cfg, name).hidden or min(getattr(cfg, name).hidden) < 1:
            raise ConfigError(f"{source}: {name}.hidden needs at least one positive width")
    lc = cfg.learner
    if lc.batch_size > lc.replay_capacity:  # else the learner never updates
        raise ConfigError(f"{source}: learner.batch_size ({lc.batch_size}) must not exceed "
                          f"learner.replay_capacity ({lc.replay_capacity})")
    if cfg.actors.first_id + cfg.actors.count - 1 > INT64_MAX:  # ids are int64 on the wire
        raise ConfigError(f"{source}: actors.first_id + actors.count - 1 does not fit in a "
                          f"64-bit integer")


def parse_override(text: str) -> tuple[str, str, Any]:
    """Parse ``section.key=value``; the value is TOML (``4``, ``true``, ``[1, 2]``,
    ``"x"``) or, failing that, a bare string (``env.world=env1``)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    lhs, raw = text.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def keys_set(overrides: typing.Sequence[str] | None) -> set[str]:
    """The ``section.key`` names that ``--set`` overrides name (``["env.obs=camera"]`` ->
    ``{"env.obs"}``): the user's own, which settings taken from elsewhere (a policy
    file's spec) must not replace."""
    return {f"{sec}.{key}" for sec, key, _ in map(parse_override, overrides or ())}


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """The TOML table in the file at ``path``; a one-line ConfigError naming ``what`` and
    the path when it is missing, not a file, unreadable, not UTF-8 text or not TOML."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: {what} is a folder, not a file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: {what} is not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def set_key(cfg: RunConfig, key: str, value: Any, source: str) -> None:
    """Set ``section.key`` of ``cfg`` to ``value``, validated like a file's (a command's
    own flag, e.g. ``zenav actors --first-id``; ``source`` names it in the error)."""
    section, name = key.split(".", 1)
    _apply(cfg, {section: {name: value}}, source)


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = ()) -> RunConfig:
    """Defaults, then the TOML file at ``path`` (if any), then ``--set`` overrides."""
    cfg = RunConfig()
    sources = []
    if path is not None:
        p = Path(path)
        _apply(cfg, read_toml(p, "config file"), str(p), cross=False)
        sources.append(str(p))
    for text in overrides:
        section, key, value = parse_override(text)
        _apply(cfg, {section: {key: value}}, f"--set {text}", cross=False)
    if overrides:
        sources.append("--set")
    # Between keys once all are in: --set a=1 --set b=2 must not fail on a alone.
    _check_cross(cfg, " + ".join(sources) or "defaults")
    return cfg


def describe() -> str:
    """Every key with its default and documentation, as commented TOML."""
    lines: list[str] = []
    for sf in dataclasses.fields(RunConfig):
        lines.append(f"[{sf.name}]")
        section = sf.default_factory()  # type: ignore[misc]
        for f in dataclasses.fields(section):
            lines.append(f"# {f.metadata['doc']}")
            lines.append(f"{f.name} = {_toml_value(getattr(section, f.name))}")
        lines.append("")
    return "\n".join(lines)


__all__ = ["ConfigError", "RunConfig", "load_config", "parse_override", "keys_set",
           "describe", "read_toml", "set_key", "check_endpoint", "check_run_name"] + [
    n for n, v in dict(globals()).items() if isinstance(v, type) and n.endswith("Section")
]


apply_table = _apply
"""Public name of the table overlay: ``apply_table(cfg, {"env": {...}}, source)``."""


def config_from_toml(text: str, source: str = "run config") -> RunConfig:
    """A RunConfig from TOML text (how spawned children receive their configuration)."""
    cfg = RunConfig()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    _apply(cfg, data, source)
    return cfg
