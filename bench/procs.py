"""Process helpers shared by the benchmarks that run zenav roles as child processes."""

from __future__ import annotations

import re
import signal
import subprocess
from pathlib import Path


def rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` in MB (``VmRSS``), None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) / 1024 if m else None


def terminate(proc: subprocess.Popen, grace_s: float) -> int:
    """SIGTERM ``proc`` (if still running), wait up to ``grace_s`` for it to shut down
    cleanly, then SIGKILL it; returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
