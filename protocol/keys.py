"""Every Zenoh key expression of a run, built in one place from the run name.

All keys live under ``zenav/<run>/`` (``protocol/MESSAGES.md`` section 4)::

    keys = Keys("exp1")
    keys.transitions(3)      # 'zenav/exp1/transitions/3'
    keys.transitions_all     # 'zenav/exp1/transitions/*'
    keys.parse("zenav/exp1/alive/actor/3")   # ('alive', ('actor', 3))

Names (run, role, component, liveliness id) are single key-expression chunks matching
:data:`protocol.codec.NAME_PATTERN`: letters, digits, ``_``, ``.``, ``-`` (no ``/``,
wildcards ``*``, ``$``, or the ``?`` / ``#`` that Zenoh reserves for selectors).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.codec import INT64_MAX, NAME_PATTERN, ProtocolError, short

ROOT = "zenav"
_NAME_RE = re.compile(NAME_PATTERN)

KINDS = ("transitions", "weights", "weights_latest", "depth_infer", "episodes",
         "camera", "receipts", "metrics", "alive")
"""What :meth:`Keys.parse` can return as ``kind``."""


def check_name(what: str, name: str) -> str:
    """``name`` if it is one safe key chunk, else a ValueError that says why."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ValueError(f"{what} {short(name)} is not a valid name: use 1-128 of "
                         f"A-Z a-z 0-9 _ . - (not starting with . or -), no / * $ ? # "
                         f"or spaces")
    return name


def _actor(actor_id: int) -> str:
    if isinstance(actor_id, bool) or not isinstance(actor_id, int) or not (
            0 <= actor_id <= INT64_MAX):
        raise ValueError(f"actor id must be a non-negative int, got {short(actor_id)}")
    return str(actor_id)


@dataclass(frozen=True)
class Keys:
    """Key expressions of run ``run`` (a :data:`NAME_PATTERN` name, e.g. ``cfg.run.name``)."""

    run: str

    def __post_init__(self) -> None:
        check_name("run name", self.run)

    @property
    def prefix(self) -> str:
        """``zenav/<run>``, without a trailing slash."""
        return f"{ROOT}/{self.run}"

    def transitions(self, actor_id: int) -> str:
        """Where actor ``actor_id`` puts its TransitionBatch messages."""
        return f"{self.prefix}/transitions/{_actor(actor_id)}"

    @property
    def transitions_all(self) -> str:
        """The learner's subscription: every actor's transitions."""
        return f"{self.prefix}/transitions/*"

    @property
    def weights(self) -> str:
        """Where the learner puts each PolicyWeights broadcast."""
        return f"{self.prefix}/weights"

    @property
    def weights_latest(self) -> str:
        """The learner's queryable answering with its newest PolicyWeights."""
        return f"{self.prefix}/weights/latest"

    @property
    def depth_infer(self) -> str:
        """The depth service's queryable: DepthRequest in, DepthReply out."""
        return f"{self.prefix}/depth/infer"

    def episodes(self, actor_id: int) -> str:
        """Where actor ``actor_id`` puts its EpisodeStats."""
        return f"{self.prefix}/episodes/{_actor(actor_id)}"

    @property
    def episodes_all(self) -> str:
        return f"{self.prefix}/episodes/*"

    def camera(self, actor_id: int) -> str:
        """Where actor ``actor_id`` puts sampled camera frames (DepthRequest) for the
        recorder; no other role reads them."""
        return f"{self.prefix}/camera/{_actor(actor_id)}"

    @property
    def receipts(self) -> str:
        """Where the learner puts its Receipts (delivery receipts, rate-limiter credit)."""
        return f"{self.prefix}/receipts"

    def metrics(self, component: str) -> str:
        """Where ``component`` (``learner``, ``depth``, ``actor-3``) puts its Metrics."""
        return f"{self.prefix}/metrics/{check_name('metrics component', component)}"

    @property
    def metrics_all(self) -> str:
        return f"{self.prefix}/metrics/*"

    def alive(self, role: str, ident: int | str) -> str:
        """Liveliness token of process ``ident`` of ``role`` (``actor``, ``learner``...)."""
        ident = _actor(ident) if isinstance(ident, int) else check_name("liveliness id",
                                                                        ident)
        return f"{self.prefix}/alive/{check_name('role', role)}/{ident}"

    def alive_all(self, role: str | None = None) -> str:
        """Every liveliness token of the run, or of one role."""
        if role is None:
            return f"{self.prefix}/alive/**"
        return f"{self.prefix}/alive/{check_name('role', role)}/*"

    @property
    def root_all(self) -> str:
        """Everything the run publishes (the recorder's subscription)."""
        return f"{self.prefix}/**"

    def parse(self, key: str) -> tuple[str, int | str | tuple[str, int | str] | None]:
        """``(kind, id)`` of a concrete key of this run; ``kind`` is one of :data:`KINDS`.

        ``id`` is the actor id (int) for transitions / episodes / camera, the component (str) for
        metrics, ``(role, id)`` for alive (id an int when it is all digits), None for
        the singletons. Anything else raises ProtocolError (a ValueError).
        """
        key = str(key)
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ProtocolError(f"key {short(key)}: not under {head}")
        parts = key[len(head):].split("/")
        match parts:
            case ["weights"]:
                return "weights", None
            case ["weights", "latest"]:
                return "weights_latest", None
            case ["depth", "infer"]:
                return "depth_infer", None
            case ["receipts"]:
                return "receipts", None
            case ["transitions" | "episodes" | "camera" as kind, ident] if _is_id(ident):
                return kind, int(ident)
            case ["metrics", component] if _NAME_RE.fullmatch(component):
                return "metrics", component
            case ["alive", role, ident] if _NAME_RE.fullmatch(role) and _NAME_RE.fullmatch(
                    ident):
                return "alive", (role, int(ident) if _is_id(ident) else ident)
        raise ProtocolError(f"key {short(key)}: not a zenav key (known kinds: "
                            f"{', '.join(KINDS)})")


def _is_id(text: str) -> bool:
    """A canonical non-negative int: digits only, no leading zeros, fits in int64."""
    return (text.isascii() and text.isdigit() and len(text) <= 19
            and str(int(text)) == text and int(text) <= INT64_MAX)
