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


class _ActorPolicy:
    """What both policies share: the actors' spec, the per-UAV state and the input check."""

    def __init__(self, actors: Sequence[Actor], name: str):
        if not actors:
            raise ValueError(f"{type(self).__name__} needs at least one actor")
        self.actors = list(actors)
        self.name = name
        self.spec = actors[0].spec
        self.recurrent = actors[0].recurrent
        self.hidden_size = actors[0].hidden_size
        self._h = self._c = None
        self._n = 0

    def _zeros(self, n: int):
        raise NotImplementedError

    def reset(self, sim=None, n_uavs: int | None = None) -> None:
        n = int(n_uavs if n_uavs is not None else sim.n_uavs)
        self._n = n
        self._h, self._c = self._zeros(n), self._zeros(n)

    def _checked(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` as float32 (n_uavs, obs_dim); a new team size resets the state."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (n_uavs, {self.spec.obs_dim}), got {obs.shape}")
        if self._h is None or obs.shape[0] != self._n:
            self.reset(n_uavs=obs.shape[0])
        return obs


class TorchPolicy(_ActorPolicy):
    """Policy protocol over a list of :class:`~mardpg_train.networks.Actor` (UAV i uses i % k)."""

    def __init__(self, actors: Sequence[Actor], name: str = "torch"):
        super().__init__(actors, name)
        self.actors = [a.eval() for a in actors]

    def _zeros(self, n: int) -> torch.Tensor:
        return torch.zeros(1, n, self.hidden_size)

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        obs = self._checked(obs)
        n = obs.shape[0]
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


class NumpyPolicy(_ActorPolicy):
    """:class:`TorchPolicy`'s behaviour, stepped in numpy: one batched pass over all UAVs.

    The actors' weights are copied once, at construction (``actors`` keeps the modules they
    came from); later changes to the modules are not seen (the trainer builds a new policy for
    each evaluation).
    """

    def __init__(self, actors: Sequence[Actor], name: str = "numpy"):
        super().__init__(actors, name)
        a0, k = actors[0], len(actors)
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
            {
                f"actors.{j}.{key}": v
                for j, a in enumerate(actors)
                for key, v in a.state_dict().items()
            }
        )

    def _zeros(self, n: int) -> np.ndarray:
        return np.zeros((1, n, self.hidden_size), np.float32)

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        obs = self._checked(obs)
        a, h, c = self._group.step(obs[None], self._h, self._c)
        if self.recurrent:
            self._h, self._c = h, c
        return np.ascontiguousarray(a[0], dtype=np.float32)
