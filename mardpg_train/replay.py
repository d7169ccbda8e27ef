"""Episode replay: preallocated ``(slots, T, n_agents, ...)`` storage with validity masks.

One slot holds one finished episode of a world (all its UAVs). Capacity is counted
in env steps as in the paper (10^5): ``slots = capacity // max_steps``, so a buffer
of short early episodes holds fewer transitions than the capacity — it never holds more.

Sampling draws transitions uniformly (episodes with probability ∝ length), and for
each a window of ``burn_in + window`` steps: the first ``burn_in`` steps only warm up
the LSTM state, starting from the actor hidden state stored at collection time
(R2D2-style); a window that starts at the episode start trains on every step, since
its initial state (zero) is exact.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np
import torch


class Episode(NamedTuple):
    """One finished episode of one world, L steps, n agents."""

    obs: np.ndarray  # (L+1, n, obs_dim) float32; obs[t] before step t, obs[L] unused if all done
    act: np.ndarray  # (L, n, 2) float32, 0 for agents not flying
    rew: np.ndarray  # (L, n) float32
    term: np.ndarray  # (L, n) bool, the agent ended at step t (no bootstrap past it)
    active: np.ndarray  # (L, n) bool, the agent was flying before step t (valid transition)
    h: np.ndarray | None  # (L, n, H) actor LSTM state before step t (None: feed-forward)
    c: np.ndarray | None


class Batch(NamedTuple):
    """A minibatch of B windows of W = burn_in + window steps (torch tensors)."""

    obs: torch.Tensor  # (B, W+1, n, obs_dim)
    act: torch.Tensor  # (B, W, n, 2)
    prev_act: torch.Tensor  # (B, W+1, n, 2): action before each obs (0 at episode start)
    rew: torch.Tensor  # (B, W, n)
    term: torch.Tensor  # (B, W, n) float 1 = terminal
    valid: torch.Tensor  # (B, W, n) float 1 = real transition of a flying agent
    next_active: torch.Tensor  # (B, W, n) float 1 = agent still flying at t+1
    loss_mask: torch.Tensor  # (B, W) float 1 = trained step (0 = burn-in)
    h0: torch.Tensor | None  # (B, n, H) stored actor state at the window start
    c0: torch.Tensor | None


class EpisodeReplay:
    """Preallocated ring of episode slots."""

    def __init__(
        self,
        capacity_steps: int,
        max_steps: int,
        n_agents: int,
        obs_dim: int,
        act_dim: int = 2,
        hidden_size: int = 0,
    ):
        if capacity_steps < max_steps:
            raise ValueError(f"replay capacity {capacity_steps} < one episode ({max_steps})")
        s, t, n = capacity_steps // max_steps, max_steps, n_agents
        self.n_slots, self.max_steps, self.n_agents = s, t, n
        self.obs_dim, self.act_dim, self.hidden_size = obs_dim, act_dim, hidden_size
        self.obs = np.zeros((s, t + 1, n, obs_dim), np.float32)
        self.act = np.zeros((s, t, n, act_dim), np.float32)
        self.rew = np.zeros((s, t, n), np.float32)
        self.term = np.zeros((s, t, n), bool)
        self.active = np.zeros((s, t + 1, n), bool)
        # float16 halves the largest arrays; the state only seeds the burn-in
        self.h = np.zeros((s, t, n, hidden_size), np.float16) if hidden_size else None
        self.c = np.zeros((s, t, n, hidden_size), np.float16) if hidden_size else None
        self.length = np.zeros(s, np.int64)
        self.ptr = 0
        self.size = 0
        self.episodes_added = 0

    def __len__(self) -> int:
        return self.size

    @property
    def n_transitions(self) -> int:
        return int(self.length[: self.size].sum())

    def add(self, ep: Episode) -> None:
        length = ep.act.shape[0]
        if not 1 <= length <= self.max_steps:
            raise ValueError(f"episode length {length} outside [1, {self.max_steps}]")
        if ep.obs.shape != (length + 1, self.n_agents, self.obs_dim):
            raise ValueError(f"episode obs shape {ep.obs.shape} does not match the replay")
        i = self.ptr
        self.obs[i, : length + 1] = ep.obs
        self.obs[i, length + 1 :] = 0.0
        self.act[i, :length] = ep.act
        self.act[i, length:] = 0.0
        self.rew[i, :length] = ep.rew
        self.rew[i, length:] = 0.0
        self.term[i, :length] = ep.term
        self.term[i, length:] = False
        self.active[i, :length] = ep.active
        self.active[i, length:] = False
        if self.h is not None:
            self.h[i, :length] = ep.h
            self.c[i, :length] = ep.c
            self.h[i, length:] = 0.0
            self.c[i, length:] = 0.0
        self.length[i] = length
        self.ptr = (i + 1) % self.n_slots
        self.size = min(self.size + 1, self.n_slots)
        self.episodes_added += 1

    def sample(self, batch_size: int, window: int, burn_in: int, rng: np.random.Generator) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay")
        lengths = self.length[: self.size]
        ep = rng.choice(self.size, size=batch_size, p=lengths / lengths.sum())
        ln = lengths[ep]
        s = (rng.random(batch_size) * (np.maximum(ln - window, 0) + 1)).astype(np.int64)
        b = np.maximum(s - burn_in, 0)
        w = burn_in + window
        t_abs = b[:, None] + np.arange(w + 1)[None, :]  # (B, W+1)
        in_ep = t_abs < ln[:, None]
        t_obs = np.minimum(t_abs, self.max_steps)
        t_act = np.minimum(t_abs[:, :w], self.max_steps - 1)
        e1 = ep[:, None]
        obs = self.obs[e1, t_obs]
        act = self.act[e1, t_act] * in_ep[:, :w, None, None]
        t_prev = t_abs - 1
        prev = self.act[e1, np.clip(t_prev, 0, self.max_steps - 1)]
        prev = prev * ((t_prev >= 0) & (t_prev < ln[:, None]))[:, :, None, None]
        rew = self.rew[e1, t_act]
        term = self.term[e1, t_act]
        active = self.active[e1, t_obs] & in_ep[:, :, None]
        valid = active[:, :w]
        next_active = active[:, 1 : w + 1]
        loss_mask = (t_abs[:, :w] >= s[:, None]) | (b[:, None] == 0)  # b = 0: exact zero state
        h0 = c0 = None
        if self.h is not None:
            h0 = torch.from_numpy(self.h[ep, b].astype(np.float32))
            c0 = torch.from_numpy(self.c[ep, b].astype(np.float32))

        def f(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))

        return Batch(
            f(obs),
            f(act),
            f(prev),
            f(rew * valid),
            f(term),
            f(valid),
            f(next_active),
            f(loss_mask),
            h0,
            c0,
        )

    # ------------------------------------------------------------------ persistence
    _ARRAYS = ("obs", "act", "rew", "term", "active", "h", "c", "length")

    def save(self, path: str) -> None:
        """Write the filled slots to ``path`` (.npz) atomically (temp file + rename)."""
        n = self.size
        arrays = {k: getattr(self, k)[:n] for k in self._ARRAYS if getattr(self, k) is not None}
        meta = np.array([self.ptr, self.size, self.episodes_added, self.n_slots], np.int64)
        tmp = f"{path}.tmp"
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=meta, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)

    def load(self, path: str) -> None:
        with np.load(path) as z:
            ptr, size, added, n_slots = (int(x) for x in z["meta"])
            if n_slots != self.n_slots or z["obs"].shape[1:] != self.obs.shape[1:]:
                raise ValueError(f"replay file {path} does not match this run's replay shape")
            for k in self._ARRAYS:
                if getattr(self, k) is not None:
                    if k not in z:
                        raise ValueError(f"replay file {path} has no {k!r} array (other settings)")
                    getattr(self, k)[:size] = z[k]
        self.ptr, self.size, self.episodes_added = ptr, size, added
