"""``TorchPolicy``: trained actors behind the :class:`mardpg_sim.policy.Policy` protocol.

Decentralised execution: UAV ``i`` is driven by actor ``i % k`` from its own observation
only, with its own LSTM state carried between calls and cleared on :meth:`reset`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .networks import Actor


class TorchPolicy:
    """Policy protocol over a list of :class:`~mardpg_train.networks.Actor` (UAV i uses i % k)."""

    def __init__(self, actors: Sequence[Actor], name: str = "torch"):
        if not actors:
            raise ValueError("TorchPolicy needs at least one actor")
        self.actors = [a.eval() for a in actors]
        self.name = name
        self.spec = actors[0].spec
        self.recurrent = actors[0].recurrent
        self.hidden_size = actors[0].hidden_size
        self._h: torch.Tensor | None = None
        self._c: torch.Tensor | None = None
        self._n = 0

    def reset(self, sim=None, n_uavs: int | None = None) -> None:
        n = int(n_uavs if n_uavs is not None else sim.n_uavs)
        self._n = n
        self._h = torch.zeros(1, n, self.hidden_size)
        self._c = torch.zeros(1, n, self.hidden_size)

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (n_uavs, {self.spec.obs_dim}), got {obs.shape}")
        n = obs.shape[0]
        if self._h is None or n != self._n:
            self.reset(n_uavs=n)
        out = np.zeros((n, 2), np.float32)
        k = len(self.actors)
        with torch.inference_mode():
            o = torch.from_numpy(obs)
            for j in range(min(k, n)):
                idx = list(range(j, n, k))
                a, h, c = self.actors[j].step(o[idx], self._h[:, idx], self._c[:, idx])
                out[idx] = a.numpy()
                if self.recurrent:
                    self._h[:, idx] = h
                    self._c[:, idx] = c
        return out
