"""Trained actors behind the :class:`mardpg_sim.policy.Policy` protocol.

Decentralised execution: UAV ``i`` is driven by actor ``i % k`` from its own observation
only, with its own LSTM state carried between calls and cleared on :meth:`reset`.

- :class:`NumpyPolicy` steps every UAV at once through the collector's numpy actors
  (:mod:`mardpg_train.np_actor`): no torch at inference. It is what ``mardpg eval --policy
  RUN.pt`` and the trainer's held-out evaluations fly.
- :class:`TorchPolicy` steps the torch modules, one call per actor; it is the reference
  the numpy policy is tested against (``tests/test_np_actor.py``), agreeing to float32
  rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .networks import Actor
from .np_actor import NumpyActorGroup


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


class NumpyPolicy:
    """:class:`TorchPolicy`'s behaviour, stepped in numpy: one batched pass over all UAVs.

    The actors' weights are copied once, at construction; later changes to the modules
    are not seen (the trainer builds a new policy for each evaluation).
    """

    def __init__(self, actors: Sequence[Actor], name: str = "numpy"):
        if not actors:
            raise ValueError("NumpyPolicy needs at least one actor")
        a0 = actors[0]
        self.name = name
        self.spec = a0.spec
        self.recurrent = a0.recurrent
        self.hidden_size = a0.hidden_size
        self.actors = list(actors)  # the modules the weights were copied from
        k = len(actors)
        # k actors, UAV i -> actor i % k: a 'none' group of k agents (or 'full' for one)
        self._group = NumpyActorGroup(
            a0.spec,
            k,
            sharing="full" if k == 1 else "none",
            hidden_size=a0.hidden_size,
            recurrent=a0.recurrent,
            conv_channels=a0.encoder.conv.out_channels,
            enc_dim=a0.encoder.att.out_features,
        )
        self._group.load_state_dict(
            {f"actors.{j}.{key}": v for j, a in enumerate(actors) for key, v in a.state_dict().items()}
        )
        self._h: np.ndarray | None = None
        self._c: np.ndarray | None = None
        self._n = 0

    def reset(self, sim=None, n_uavs: int | None = None) -> None:
        n = int(n_uavs if n_uavs is not None else sim.n_uavs)
        self._n = n
        self._h = np.zeros((1, n, self.hidden_size), np.float32)
        self._c = np.zeros((1, n, self.hidden_size), np.float32)

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (n_uavs, {self.spec.obs_dim}), got {obs.shape}")
        n = obs.shape[0]
        if self._h is None or n != self._n:
            self.reset(n_uavs=n)
        a, h, c = self._group.step(obs[None], self._h, self._c)
        if self.recurrent:
            self._h, self._c = h, c
        return np.ascontiguousarray(a[0], dtype=np.float32)
