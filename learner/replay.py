"""Uniform replay buffer: a preallocated numpy ring of transitions.

The float fields of one transition live in one row of a single float32 matrix
``[obs | action | reward | next_obs | terminated]``, so sampling a minibatch is one
row gather (and one ``torch.from_numpy``), not one gather per field. ``terminated`` is
the MDP's termination (a collision), never a time-out: a truncated step bootstraps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class ReplayError(ValueError):
    """A batch offered to the buffer (or a state to restore) is malformed."""


_FLOAT_FIELDS = ("obs", "action", "reward", "next_obs")
_ACTION_LIMIT = 1.0 + 1e-6  # |action| <= 1, with float32 rounding slack
_INT64 = np.dtype(np.int64)


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions with ``obs_dim`` / ``act_dim`` floats.

    ``seed`` seeds the buffer's own generator, used by :meth:`sample_torch` (and by
    :meth:`sample` when no ``rng`` is passed); its state is part of :meth:`state_dict`.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int,
                 seed: int | None = None) -> None:
        if capacity < 1 or obs_dim < 1 or act_dim < 1:
            raise ReplayError(f"capacity, obs_dim and act_dim must be positive, got "
                              f"{capacity}, {obs_dim}, {act_dim}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        o, a = self.obs_dim, self.act_dim
        # Column slices of each field in the row matrix.
        self._cols = {"obs": slice(0, o), "action": slice(o, o + a),
                      "reward": slice(o + a, o + a + 1),
                      "next_obs": slice(o + a + 1, 2 * o + a + 1),
                      "terminated": slice(2 * o + a + 1, 2 * o + a + 2)}
        self.row_width = 2 * o + a + 2
        self._rows = np.zeros((self.capacity, self.row_width), np.float32)
        # Views of the fields' columns over the whole ring, for the insert hot path (one
        # slice per field and batch, no index tuple); reward and terminated are 1-D.
        c = self._cols
        self._ring_cols = (self._rows[:, c["obs"]], self._rows[:, c["action"]],
                           self._rows[:, o + a], self._rows[:, c["next_obs"]],
                           self._rows[:, 2 * o + a + 1])
        self._actor_id = np.zeros(self.capacity, np.int64)
        self._policy_version = np.zeros(self.capacity, np.int64)
        self._pos = 0
        self.size = 0
        self.total_added = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    # -- insertion ----------------------------------------------------------------------

    def add_batch(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
                  next_obs: np.ndarray, terminated: np.ndarray,
                  actor_id: int | np.ndarray, policy_version: int | np.ndarray,
                  checked: bool = False) -> int:
        """Append ``N`` transitions; returns ``N``.

        ``obs, next_obs``: float32 ``(N, obs_dim)``; ``action``: float32 ``(N, act_dim)``
        in ``[-1, 1]``; ``reward``: float32 ``(N,)``; ``terminated``: bool ``(N,)``;
        ``actor_id`` / ``policy_version``: an int or an integer ``(N,)`` array.
        Everything is checked before anything is written: on a :class:`ReplayError`
        (naming the field) the buffer is unchanged. If ``N > capacity`` only the last
        ``capacity`` transitions are kept.

        ``checked=True``: the arrays come from a decoded :class:`protocol.messages.
        TransitionBatch`, whose codec already guarantees dtypes, consistent shapes and
        finite values; only the sizes against this buffer and the action range are
        checked then (the learner's ingest hot path).
        """
        if checked:  # the hot path, inline: a decoded batch
            n = reward.shape[0]
            if (obs.shape[1] != self.obs_dim or action.shape[1] != self.act_dim
                    or (n and np.abs(action).max() > _ACTION_LIMIT)):
                self._validate_decoded(obs, action, reward)  # raises, naming the field
        else:
            n = self._validate(obs, action, reward, next_obs, terminated)
        ids = (actor_id if actor_id.__class__ is int and 0 <= actor_id < 2**63
               else self._int_column("actor_id", actor_id, n))
        versions = (policy_version if policy_version.__class__ is np.ndarray
                    and policy_version.dtype == _INT64 and policy_version.shape == (n,)
                    else self._int_column("policy_version", policy_version, n))
        if n == 0:
            return 0
        start = self._pos
        if start + n <= self.capacity:  # the common case: one contiguous block, no wrap
            stop = start + n
            c_obs, c_action, c_reward, c_next, c_term = self._ring_cols
            c_obs[start:stop] = obs
            c_action[start:stop] = action
            c_reward[start:stop] = reward
            c_next[start:stop] = next_obs
            c_term[start:stop] = terminated
            self._actor_id[start:stop] = ids
            self._policy_version[start:stop] = versions
            self._pos = (start + n) % self.capacity
            self.size = min(self.size + n, self.capacity)
            self.total_added += n
            return n
        ids, versions = np.broadcast_to(ids, (n,)), np.broadcast_to(versions, (n,))
        skip = max(0, n - self.capacity)  # only the newest `capacity` survive
        fields = {"obs": obs, "action": action, "reward": reward[:, None],
                  "next_obs": next_obs, "terminated": terminated[:, None]}
        start, count = self._pos, n - skip
        first = min(count, self.capacity - start)  # rows before the ring wraps
        for dst, src in ((slice(start, start + first), slice(skip, skip + first)),
                         (slice(0, count - first), slice(skip + first, n))):
            if dst.stop <= dst.start:
                continue
            for name, value in fields.items():
                self._rows[dst, self._cols[name]] = value[src]
            self._actor_id[dst] = ids[src]
            self._policy_version[dst] = versions[src]
        self._pos = (start + count) % self.capacity
        self.size = min(self.size + count, self.capacity)
        self.total_added += n
        return n

    def _validate(self, obs, action, reward, next_obs, terminated) -> int:
        arrays = {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs,
                  "terminated": terminated}
        for name, value in arrays.items():
            if not isinstance(value, np.ndarray):
                raise ReplayError(f"{name}: expected a numpy array, got {type(value).__name__}")
        n = reward.shape[0] if reward.ndim == 1 else -1  # reward defines N: check it first
        expected = {"reward": (n,), "obs": (n, self.obs_dim), "action": (n, self.act_dim),
                    "next_obs": (n, self.obs_dim), "terminated": (n,)}
        for name, shape in expected.items():
            value = arrays[name]
            dtype = np.bool_ if name == "terminated" else np.float32
            if value.dtype != dtype or value.shape != shape or n < 0:
                dims = ["N" if d == -1 else str(d) for d in shape]
                shape = f"({dims[0]},)" if len(dims) == 1 else f"({', '.join(dims)})"
                raise ReplayError(f"{name}: expected {np.dtype(dtype).name} shape {shape} "
                                  f"(N = len(reward)), got {value.dtype} {value.shape}")
        for name in _FLOAT_FIELDS:
            if not np.isfinite(arrays[name]).all():
                bad = int(np.flatnonzero(~np.isfinite(arrays[name]).reshape(n, -1).all(1))[0])
                raise ReplayError(f"{name}: non-finite value in transition {bad}")
        if n and np.abs(action).max() > _ACTION_LIMIT:
            raise ReplayError(f"action: values must lie in [-1, 1], got max |a| = "
                              f"{float(np.abs(action).max()):.4g}")
        return n

    def check_decoded(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray) -> int:
        """Raise ReplayError when a decoded batch does not fit this buffer (widths) or has
        an action outside [-1, 1]; returns its rows. ``add_batch(checked=True)`` checks
        the same (call this to judge a batch before anything else is done with it)."""
        return self._validate_decoded(obs, action, reward)

    def _validate_decoded(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray) -> int:
        n = reward.shape[0]
        if obs.shape[1] != self.obs_dim or action.shape[1] != self.act_dim:
            raise ReplayError(f"obs / action: expected {self.obs_dim} / {self.act_dim} "
                              f"columns, got {obs.shape[1]} / {action.shape[1]}")
        if n and np.abs(action).max() > _ACTION_LIMIT:
            raise ReplayError(f"action: values must lie in [-1, 1], got max |a| = "
                              f"{float(np.abs(action).max()):.4g}")
        return n

    @staticmethod
    def _int_column(name: str, value: int | np.ndarray, n: int) -> np.ndarray | int:
        """An int64 ``(n,)`` column, or a plain int (one value for every row)."""
        if value.__class__ is np.ndarray and value.dtype == np.int64 and value.shape == (n,):
            return value  # the common case (decoded batches): no checks beyond these
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            value = int(value)
            if not -2**63 <= value < 2**63:
                raise ReplayError(f"{name}: {value} does not fit in int64")
            return value
        if (isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.integer)
                and value.shape == (n,)):
            return value.astype(np.int64, copy=False)
        got = (f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray)
               else type(value).__name__)
        raise ReplayError(f"{name}: expected an int or an integer array of shape ({n},), "
                          f"got {got}")

    # -- sampling -----------------------------------------------------------------------

    def _indices(self, batch_size: int, rng: np.random.Generator | None) -> np.ndarray:
        if self.size == 0:
            raise ReplayError("cannot sample from an empty replay buffer")
        if batch_size < 1:
            raise ReplayError(f"batch_size must be positive, got {batch_size}")
        return (rng or self.rng).integers(0, self.size, size=batch_size)

    def sample(self, batch_size: int,
               rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """``batch_size`` transitions drawn uniformly with replacement.

        Returns ``obs, next_obs (B, obs_dim)``, ``action (B, act_dim)``, ``reward (B,)``
        float32, ``terminated (B,)`` bool, ``actor_id, policy_version (B,)`` int64.
        """
        idx = self._indices(batch_size, rng)
        rows = self._rows[idx]
        out = {name: rows[:, self._cols[name]] for name in _FLOAT_FIELDS}
        out["reward"] = out["reward"][:, 0]
        out["terminated"] = rows[:, self._cols["terminated"]][:, 0] > 0.5
        out["actor_id"] = self._actor_id[idx]
        out["policy_version"] = self._policy_version[idx]
        return out

    def sample_torch(self, batch_size: int, device: str | torch.device = "cpu",
                     rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """A minibatch as float32 tensors on ``device``, ready for ``Agent.update``.

        ``obs, next_obs (B, obs_dim)``, ``action (B, act_dim)``, ``reward (B,)``,
        ``terminated (B,)`` as 0.0 / 1.0. One gather into a fresh array, wrapped without a
        copy on CPU; on CUDA it is gathered into pinned memory and copied asynchronously.
        """
        idx = self._indices(batch_size, rng)
        device = torch.device(device)
        if device.type == "cuda":
            staging = torch.empty((batch_size, self.row_width), dtype=torch.float32,
                                  pin_memory=True)
            np.take(self._rows, idx, axis=0, out=staging.numpy())
            rows = staging.to(device, non_blocking=True)
        else:
            rows = torch.from_numpy(np.take(self._rows, idx, axis=0)).to(device)
        c = self._cols
        return {"obs": rows[:, c["obs"]], "action": rows[:, c["action"]],
                "reward": rows[:, c["reward"]].squeeze(1),
                "next_obs": rows[:, c["next_obs"]],
                "terminated": rows[:, c["terminated"]].squeeze(1)}

    # -- persistence --------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions (numpy, storage order), counters and generator state."""
        return {"capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "size": self.size, "pos": self._pos, "total_added": self.total_added,
                "rows": self._rows[:self.size].copy(),
                "actor_id": self._actor_id[:self.size].copy(),
                "policy_version": self._policy_version[:self.size].copy(),
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output. The same capacity restores the exact layout
        (so later samples are identical); another capacity keeps the newest transitions."""
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ReplayError(f"replay state has obs_dim={state['obs_dim']}, act_dim="
                              f"{state['act_dim']}; this buffer has obs_dim={self.obs_dim}, "
                              f"act_dim={self.act_dim}")
        size, pos = int(state["size"]), int(state["pos"])
        rows = np.asarray(state["rows"], np.float32)
        ids = np.asarray(state["actor_id"], np.int64)
        versions = np.asarray(state["policy_version"], np.int64)
        if rows.shape != (size, self.row_width) or ids.shape != versions.shape or \
                ids.shape != (size,):
            raise ReplayError(f"replay state arrays do not match size={size}: rows "
                              f"{rows.shape}, actor_id {ids.shape}")
        if int(state["capacity"]) == self.capacity:
            keep = size
        else:
            if size == int(state["capacity"]):  # a full ring: its oldest row sits at pos
                order = np.r_[pos:size, 0:pos]
                rows, ids, versions = rows[order], ids[order], versions[order]
            keep = min(size, self.capacity)
            rows, ids, versions = rows[size - keep:], ids[size - keep:], versions[size - keep:]
            pos = keep % self.capacity
        self._rows[:keep], self._actor_id[:keep], self._policy_version[:keep] = rows, ids, versions
        self._pos = pos
        self.size = keep
        self.total_added = int(state["total_added"])
        self.rng.bit_generator.state = state["rng"]
