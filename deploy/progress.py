"""The live display of ``zenav up``: env steps, updates, rates, success, buffer size.

On a terminal it is a rich progress bar plus a small table refreshed in place; when
output goes to a file or CI log it prints one plain line every few seconds instead.
"""

from __future__ import annotations

import time
from typing import Any, Self

from rich.console import Console, Group
from rich.live import Live
from rich.progress import (
    BarColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

PLAIN_PERIOD_S = 5.0


class ProgressDisplay:
    """Renders a :class:`deploy.up.RunTotals` (duck-typed to keep this module small)."""

    def __init__(self, totals: Any, steps: int | None, quiet: bool = False) -> None:
        self.totals, self.steps, self.quiet = totals, steps, quiet
        self.console = Console(stderr=True)
        self.started = time.monotonic()
        self._last_plain = 0.0
        self._live: Live | None = None
        self._bar = Progress(TextColumn("env steps"), BarColumn(), TextColumn("{task.completed:,}"
                             "/{task.total:,}" if steps else "{task.completed:,}"),
                             TimeElapsedColumn(), TimeRemainingColumn(), console=self.console)
        self._task = self._bar.add_task("steps", total=steps)

    def figures(self) -> dict[str, float]:
        t, learner = self.totals, self.totals.learner
        elapsed = max(time.monotonic() - self.started, 1e-9)
        steps = t.total("env_steps")
        return {"env_steps": steps, "env_steps_per_s": steps / elapsed,
                "updates": learner.get("updates", 0),
                "updates_per_s": learner.get("updates_per_s", 0.0),
                "buffer": learner.get("buffer_size", 0), "episodes": t.episodes,
                "success": t.arrivals / t.episodes if t.episodes else 0.0,
                "goals": t.total("goals_reached"), "collisions": t.total("collisions"),
                "lost": learner.get("transitions_lost", 0),
                "rejected": learner.get("transitions_rejected", 0),
                "weights": learner.get("weight_versions", 0),
                "owed": learner.get("owed_updates", 0),
                "owed_max": learner.get("owed_updates_max", 0),
                "actors": len(t.actors)}

    def _table(self, f: dict[str, float]) -> Table:
        table = Table(show_header=False, box=None, padding=(0, 2))
        table.add_row("updates", f"{f['updates']:,}", "updates/s", f"{f['updates_per_s']:.0f}")
        table.add_row("env steps/s", f"{f['env_steps_per_s']:.0f}", "actors", f"{f['actors']}")
        table.add_row("episodes", f"{f['episodes']}", "success", f"{f['success']:.0%}")
        table.add_row("goals", f"{f['goals']}", "collisions", f"{f['collisions']}")
        table.add_row("buffer", f"{f['buffer']:,}", "weights", f"{f['weights']}")
        table.add_row("lost", f"{f['lost']}", "rejected", f"{f['rejected']}")
        table.add_row("owed updates", f"{f['owed']}", "owed max", f"{f['owed_max']}")
        return table

    def update(self) -> None:
        if self.quiet:
            return
        f = self.figures()
        if self._live is not None:
            self._bar.update(self._task, completed=f["env_steps"])
            self._live.update(Group(self._bar, self._table(f)))
        elif time.monotonic() - self._last_plain >= PLAIN_PERIOD_S:
            self._last_plain = time.monotonic()
            total = f"/{self.steps}" if self.steps else ""
            self.console.print(
                f"env steps {f['env_steps']}{total} ({f['env_steps_per_s']:.0f}/s)  "
                f"updates {f['updates']} ({f['updates_per_s']:.0f}/s)  "
                f"episodes {f['episodes']}  success {f['success']:.0%}  "
                f"buffer {f['buffer']}  lost {f['lost']}", highlight=False, soft_wrap=True)

    def __enter__(self) -> Self:
        if not self.quiet and self.console.is_terminal:
            self._live = Live(console=self.console, refresh_per_second=4, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self.update()
            self._live.__exit__(None, None, None)
            self._live = None
