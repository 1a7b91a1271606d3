"""Checkpoints: everything a restarted learner needs to resume where it stopped.

A checkpoint is one ``torch.save`` file holding only tensors and plain Python values
(numpy arrays become tensors), so :func:`load_checkpoint` reads it with
``torch.load(weights_only=True)``: no arbitrary objects are unpickled. Contents:

- ``spec``: algo, obs_dim, act_dim, hidden, activation (checked on load);
- ``agent``: networks, target networks, optimiser moments, alpha, update count;
- ``replay``: the replay buffer's transitions, counters and sampling RNG (optional);
- ``counters``: the caller's counters (env steps, received transitions, ...);
- ``rng``: torch, numpy (legacy global) and Python ``random`` generator states;
- ``config`` / ``config_hash``: the run configuration as a plain dict.

Files are written atomically: a temporary file in the same folder, fsync, then
``os.replace``; a crash leaves the previous checkpoint intact, never a torn one.
Periodic checkpoints are named ``RUN_DIR/checkpoints/ckpt-<updates>.pt``. Beside them,
``rejections.json`` holds the learner's rejection counts, written far more often
(:func:`save_rejections`), so that those counted after the newest checkpoint outlive a
crash too.
"""

from __future__ import annotations

import json
import os
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deploy.runtime.config import ConfigError, RunConfig, apply_table
from learner import make_agent
from learner.agent import Agent
from learner.replay import ReplayBuffer, ReplayError
from protocol.policy import ExportedPolicy

FORMAT = "zenav-checkpoint/1"
_NAME = re.compile(r"ckpt-(\d+)\.pt")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable, or does not fit this learner."""


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: str | Path, updates: int) -> Path:
    """``RUN_DIR/checkpoints/ckpt-<updates, 10 digits>.pt``."""
    return checkpoint_dir(run_dir) / f"ckpt-{updates:010d}.pt"


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The periodic checkpoint with the most updates in ``run_dir``, or None."""
    folder = checkpoint_dir(run_dir)
    if not folder.is_dir():
        return None
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.fullmatch(p.name))]
    return max(found)[1] if found else None


REJECTIONS = "rejections.json"


def save_rejections(run_dir: str | Path, counts: dict[str, int]) -> Path:
    """Write ``counts`` (name -> int) to ``RUN_DIR/checkpoints/rejections.json``
    atomically (a temporary file, then ``os.replace``; no fsync: it has to outlive the
    process, not the machine); returns the path."""
    path = checkpoint_dir(run_dir) / REJECTIONS
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{REJECTIONS}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps({k: int(v) for k, v in counts.items()}))
    os.replace(tmp, path)
    return path


def load_rejections(run_dir: str | Path) -> dict[str, int]:
    """What :func:`save_rejections` wrote (empty when there is nothing readable)."""
    try:
        data = json.loads((checkpoint_dir(run_dir) / REJECTIONS).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {k: v for k, v in data.items()
            if isinstance(k, str) and type(v) is int and v >= 0}


def prune_checkpoints(run_dir: str | Path, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest periodic checkpoints; returns the deleted."""
    folder = checkpoint_dir(run_dir)
    if not folder.is_dir():
        return []
    found = sorted((int(m.group(1)), p) for p in folder.iterdir()
                   if (m := _NAME.fullmatch(p.name)))
    doomed = [p for _, p in found[:max(0, len(found) - keep)]]
    for p in doomed:
        p.unlink(missing_ok=True)
    return doomed


def _to_tensors(obj: Any) -> Any:
    """numpy arrays -> tensors, recursively through dicts, lists and tuples."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, dict):
        return {k: _to_tensors(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_tensors(v) for v in obj)
    return obj


def _to_numpy(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.cpu().numpy()
    if isinstance(obj, dict):
        return {k: _to_numpy(v) for k, v in obj.items()}
    return obj


def _rng_states() -> dict[str, Any]:
    _, keys, pos, has_gauss, cached = np.random.get_state()
    version, py_state, gauss_next = random.getstate()
    states = {"torch": torch.get_rng_state(),
              "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                        "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
              "python": {"version": version, "state": torch.tensor(py_state, dtype=torch.int64),
                         "gauss_next": gauss_next}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _restore_rng(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    n = states["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached_gaussian"]))
    p = states["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()),
                     p["gauss_next"]))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(path: str | Path, agent: Agent, buffer: ReplayBuffer | None,
                    counters: dict[str, int | float], config: RunConfig) -> Path:
    """Write a checkpoint to ``path`` atomically; returns ``path``.

    ``buffer=None`` leaves the replay buffer out (``learner.save_replay = false``).
    ``counters`` must map names to ints / floats.
    """
    path = Path(path)
    bad = {k: v for k, v in counters.items()
           if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, (int, float))}
    if bad:
        raise CheckpointError(f"counters must map str to int/float, got {bad}")
    payload = {"format": FORMAT, "spec": agent.spec(), "agent": agent.state_dict(),
               "replay": None if buffer is None else _to_tensors(buffer.state_dict()),
               "counters": dict(counters), "rng": _rng_states(),
               "config": config.to_dict(), "config_hash": config.hash()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # make the rename itself durable
    finally:
        os.close(dir_fd)
    return path


def _read(path: Path, device: str, mmap: bool = False) -> dict[str, Any]:
    """The checkpoint's contents; ``mmap``: tensors mapped, read only when used."""
    try:
        state = torch.load(path, map_location=device, weights_only=True, mmap=mmap)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: checkpoint not found") from None
    except Exception as exc:  # torch raises several types for a torn / foreign file
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a zenav checkpoint (format "
                              f"{state.get('format') if isinstance(state, dict) else None!r})")
    return state


def checkpoint_counters(path: str | Path) -> dict[str, int]:
    """The learner counters saved in a checkpoint (``updates`` among them), e.g. the
    accounting a resumed run starts from; raises :class:`CheckpointError` as
    :func:`load_checkpoint`."""
    state = _read(Path(path), "cpu", mmap=True)  # the networks and the replay stay unread
    return {**state["counters"], "updates": int(state["agent"]["updates"])}


def load_checkpoint(path: str | Path, agent: Agent, buffer: ReplayBuffer | None = None,
                    restore_rng: bool = True) -> dict[str, Any]:
    """Restore ``agent`` (and ``buffer``, if given and the file has one) from ``path``.

    Returns ``{"counters", "config", "config_hash", "replay_restored", "path"}``.
    Raises :class:`CheckpointError` when the file is missing or unreadable, or when its
    observation / action spec or network shape differs from ``agent``'s.
    """
    path = Path(path)
    return _restore(path, _read(path, agent.device), agent, buffer, restore_rng)


def _restore(path: Path, state: dict[str, Any], agent: Agent, buffer: ReplayBuffer | None,
             restore_rng: bool) -> dict[str, Any]:
    """:func:`load_checkpoint` on a checkpoint already read."""
    _check_spec(path, state["spec"], agent.spec())
    agent.load_state_dict(state["agent"])
    replay_restored = False
    if buffer is not None and state["replay"] is not None:
        try:
            buffer.load_state_dict(_to_numpy(state["replay"]))
        except ReplayError as exc:
            raise CheckpointError(f"{path}: replay buffer does not fit: {exc}") from None
        replay_restored = True
    if restore_rng:
        _restore_rng(state["rng"])
    return {"counters": state["counters"], "config": state["config"],
            "config_hash": state["config_hash"], "replay_restored": replay_restored,
            "path": path}


def _check_spec(path: Path, theirs: dict[str, Any], mine: dict[str, Any]) -> None:
    io = ("obs_dim", "act_dim")
    if any(theirs[k] != mine[k] for k in io):
        raise CheckpointError(
            f"{path}: observation / action spec mismatch: the checkpoint has obs_dim="
            f"{theirs['obs_dim']}, act_dim={theirs['act_dim']}; this learner has obs_dim="
            f"{mine['obs_dim']}, act_dim={mine['act_dim']} (check env.n_beams / env.obs)")
    diff = {k: (theirs[k], mine[k]) for k in ("algo", "hidden", "activation")
            if theirs[k] != mine[k]}
    if diff:
        detail = ", ".join(f"{k}: checkpoint {a!r} vs learner {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(f"{path}: network mismatch: {detail}")
    # checkpoints from before learner.backend existed hold the layout of the hand-written
    # backward pass (since removed) and say nothing about it
    layout = theirs.get("layout", "stacked")
    if layout != mine["layout"]:
        raise CheckpointError(
            f"{path}: parameter layout mismatch: the checkpoint holds {_LAYOUTS[layout]} "
            f"(learner.backend = {theirs.get('backend', 'handwritten')}); this learner "
            f"(learner.backend = {mine['backend']}) holds {_LAYOUTS[mine['layout']]}, and "
            "they do not convert: resume or export it with the zenav that wrote it")


_LAYOUTS = {"stacked": "flat stacked parameters and FusedAdam moments",
            "linear": "nn.Linear parameters and torch.optim.Adam state"}


def policy_from_checkpoint(path: str | Path) -> tuple[ExportedPolicy, RunConfig]:
    """The deterministic-acting policy stored in a checkpoint, exported as the learner
    would at that point (``ExportedPolicy``, version = its update count, the spec of its
    stored configuration), and the run configuration it was trained with. Evaluates
    intermediate checkpoints of a run."""
    path = Path(path)
    state = _read(path, "cpu")
    cfg = RunConfig()
    try:
        apply_table(cfg, state["config"], f"{path} (stored config)")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from None
    spec = state["spec"]
    agent = make_agent(cfg, int(spec["obs_dim"]), int(spec["act_dim"]), device="cpu")
    _restore(path, state, agent, None, restore_rng=False)
    # the hash of the run as it was trained (today's defaults may have new keys)
    return agent.export_for(cfg, version=agent.updates, config_hash=state["config_hash"]), cfg
