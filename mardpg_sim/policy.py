"""The policy protocol every evaluated controller implements (ONNX, torch, ORCA-3D, greedy).

mardpg_sim never imports the concrete policies; the CLI wires them in.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from .core import MultiUAVSim


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, sim: MultiUAVSim) -> None:
        """Called after ``sim.reset``: clear memory (LSTM state) for ``sim.n_uavs`` agents."""

    def act(self, obs: np.ndarray, sim: MultiUAVSim) -> np.ndarray:
        """obs (n_uavs, obs_dim) float32 -> actions (n_uavs, 2) in [-1, 1].

        ``sim.active`` (n_uavs,) tells which agents still fly; rows of inactive agents are ignored.
        Decentralised policies must use only ``obs``; ground-truth baselines (ORCA-3D) may read
        ``sim.pos``, ``sim.heading``, ``sim.climb``, ``sim.goal`` and ``sim.world.obstacles``.
        """
