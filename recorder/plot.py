"""Learning curves from a recording (matplotlib, Agg).

From the raw channels of a log: EpisodeStats (return, goals reached, outcome, env steps),
TransitionBatch sizes (env steps received over time, hence env steps/s) and the
learner's Metrics (``metrics/learner``: ``alpha``, ``critic_loss``, ``actor_loss``,
``updates``, ``updates_per_s``, ``buffer_size``, ...; panels whose values are absent are
left out). The x axis is total env steps (all actors), obtained from the transitions
received up to each moment; without transitions it is wall time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.codec import ProtocolError
from recorder.dedupe import SeenBatches
from recorder.reader import LogReader, ReadReport
from protocol.messages import EpisodeStats, Metrics, TransitionBatch, decode

LEARNER = "learner"


@dataclass
class Curves:
    """Time series extracted from one log. Times are the recorder's receive times (log
    time, Unix ns, int64 arrays), one clock for every series.

    ``episodes``: one row per episode (time_ns, return, goals_reached, collision 0/1);
    ``steps``: (time_ns, cumulative env steps received); ``metrics``: ``component ->
    name -> (time_ns, values)`` for numeric values."""

    read: ReadReport
    ep_time: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ep_return: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_goals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_collision: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_time: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    step_total: np.ndarray = field(default_factory=lambda: np.zeros(0))
    metrics: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)

    def x_of(self, t_ns: np.ndarray) -> np.ndarray:
        """The x coordinate of times ``t_ns``: env steps received by then, or seconds
        since the first message when the log has no transitions."""
        if len(self.step_time):
            return np.interp(t_ns, self.step_time, self.step_total)
        return (t_ns - self.t0) / 1e9

    @property
    def t0(self) -> int:
        firsts = [a[0] for a in (self.ep_time, self.step_time) if len(a)]
        firsts += [int(t.min()) for comp in self.metrics.values() for t, _ in comp.values()
                   if len(t)]
        return min(firsts) if firsts else 0

    @property
    def x_label(self) -> str:
        return "env steps (all actors)" if len(self.step_time) else "wall time (s)"


def resolve_log(path: str | Path) -> Path:
    """``path`` itself if it is a file, ``path/run.mcap`` for a run directory."""
    p = Path(path)
    if p.is_dir():
        p = p / "run.mcap"
    if not p.is_file():
        raise FileNotFoundError(f"{path}: neither an MCAP file nor a run directory with "
                                f"run.mcap")
    return p


def load_curves(path: str | Path) -> Curves:
    """Read the log at ``path`` (file or run directory) into :class:`Curves`."""
    reader = LogReader(resolve_log(path))
    episodes: list[tuple[int, float, int, int]] = []
    steps: list[tuple[int, int]] = []
    metrics: dict[str, dict[str, list[tuple[int, float]]]] = {}
    seen = SeenBatches()
    for m in reader.messages(lambda t: t.startswith("zenav/")):
        if m.channel.message_encoding != "msgpack":
            continue
        try:
            msg = decode(m.data)
        except ProtocolError:
            continue
        if isinstance(msg, TransitionBatch):
            if not seen.first(msg.actor_id, msg.stream, msg.seq):
                continue  # a resend an older recorder wrote again
            steps.append((m.log_time_ns, len(msg)))
        elif isinstance(msg, EpisodeStats):
            episodes.append((m.log_time_ns, msg.episode_return, msg.goals_reached,
                             int(msg.outcome == "collision")))
        elif isinstance(msg, Metrics):
            comp = metrics.setdefault(msg.component, {})
            for k, v in msg.values.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    comp.setdefault(k, []).append((m.log_time_ns, float(v)))
    c = Curves(reader.report)
    if episodes:
        e = sorted(episodes)
        c.ep_time = np.array([r[0] for r in e], np.int64)
        c.ep_return, c.ep_goals, c.ep_collision = (np.array([r[i] for r in e], float)
                                                   for i in (1, 2, 3))
    if steps:
        steps.sort()
        c.step_time = np.array([t for t, _ in steps], np.int64)
        c.step_total = np.cumsum([n for _, n in steps]).astype(float)
    c.metrics = {comp: {k: (np.array([t for t, _ in s], np.int64),
                            np.array([v for _, v in s])) for k, s in values.items()}
                 for comp, values in metrics.items()}
    return c


def rolling_mean(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start)."""
    if len(y) == 0:
        return y
    c = np.cumsum(np.insert(np.asarray(y, float), 0, 0.0))
    idx = np.arange(1, len(y) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def env_steps_per_s(c: Curves, bins: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """(bin-end times ns, env steps/s received in each bin) from the transitions."""
    if len(c.step_time) < 2 or c.step_time[-1] <= c.step_time[0]:
        return np.zeros(0, np.int64), np.zeros(0)
    edges = np.linspace(c.step_time[0], c.step_time[-1], bins + 1)
    total = np.interp(edges, c.step_time, c.step_total)
    rate = np.diff(total) / (np.diff(edges) / 1e9)
    return edges[1:].astype(np.int64), rate


def _rate_of(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-second rate of a cumulative counter (e.g. ``updates``)."""
    if len(t) < 2:
        return np.zeros(0, np.int64), np.zeros(0)
    dt = np.diff(t) / 1e9
    ok = dt > 0
    return t[1:][ok], (np.diff(v)[ok] / dt[ok])


Series = tuple[str, np.ndarray, np.ndarray, dict]
"""(label, x, y, matplotlib keyword arguments)."""


def panels(c: Curves, window: int = 20) -> list[tuple[str, list[Series]]]:
    """(title, series) of every panel that has data, in display order."""
    out: list[tuple[str, list[Series]]] = []
    if len(c.ep_time):
        x = c.x_of(c.ep_time)
        out.append((f"episode return (mean of {window})", [
            ("episode", x, c.ep_return, {"s": 4, "alpha": 0.3, "kind": "scatter"}),
            ("mean", x, rolling_mean(c.ep_return, window), {})]))
        out.append((f"success (mean of {window} episodes)", [
            ("goals reached / episode", x, rolling_mean(c.ep_goals, window), {}),
            ("arrival fraction", x, rolling_mean(c.ep_goals > 0, window), {})]))
        out.append((f"collision fraction (mean of {window})", [
            ("collisions", x, rolling_mean(c.ep_collision, window), {"color": "C3"})]))
    learner = c.metrics.get(LEARNER, {})

    def series(name: str, label: str | None = None) -> list[Series]:
        if name not in learner:
            return []
        t, v = learner[name]
        return [(label or name, c.x_of(t), v, {})]

    for title, names in (("alpha", ["alpha"]), ("losses", ["critic_loss", "actor_loss"]),
                         ("replay buffer size", ["buffer_size"])):
        s = [x for n in names for x in series(n)]
        if s:
            out.append((title, s))
    t, r = env_steps_per_s(c)
    if len(t):
        out.append(("env steps / s (received)", [("env steps/s", c.x_of(t), r, {})]))
    ups = series("updates_per_s", "updates/s")
    if not ups and "updates" in learner:
        t, r = _rate_of(*learner["updates"])
        ups = [("updates/s", c.x_of(t), r, {})] if len(t) else []
    if ups:
        out.append(("gradient updates / s", ups))
    return out


def plot(path: str | Path, out: str | Path, window: int = 20) -> list[str]:
    """Write the learning curves of the log at ``path`` to the PNG ``out``; returns the
    titles of the panels drawn (ValueError when the log has nothing to plot)."""
    import matplotlib  # lazy: only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: only when plotting
    from matplotlib.ticker import EngFormatter  # lazy: only when plotting

    c = load_curves(path)
    ps = panels(c, window)
    if not ps:
        raise ValueError(f"{path}: no episodes, transitions or learner metrics to plot "
                         f"({c.read.describe()})")
    ncols = min(3, len(ps))
    nrows = math.ceil(len(ps) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.6 * nrows), squeeze=False)
    for ax, (title, series) in zip(axes.flat, ps):
        for label, x, y, kw in series:
            kw = dict(kw)
            if kw.pop("kind", "") == "scatter":
                ax.scatter(x, y, label=label, **kw)
            else:
                ax.plot(x, y, label=label, **kw)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(c.x_label, fontsize=8)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 150k, not 150000 (they collide)
        ax.grid(alpha=0.3)
        if len(series) > 1:
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(ps):]:
        ax.axis("off")
    steps = int(c.step_total[-1]) if len(c.step_total) else 0
    fig.suptitle(f"{Path(c.read.path).name}: {len(c.ep_time)} episodes, {steps} env steps"
                 + ("" if not c.read.damaged else " (damaged file, partly recovered)"),
                 fontsize=11)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return [title for title, _ in ps]
