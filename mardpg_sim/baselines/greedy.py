"""Greedy baseline: turn toward the goal as fast as the steering limit allows; never avoids."""

from __future__ import annotations

import numpy as np

from mardpg_core.spec import DEFAULT_SPEC, Spec


class GreedyPolicy:
    """Action = clip(goal bearing / max_steer, goal elevation / max_steer) from the observation.

    Uses only ``obs`` (``obs[:, -2]`` = bearing/π, ``obs[:, -1]`` = elevation/π), so it is a
    decentralised policy exactly like the learned actors.
    """

    name = "greedy"

    def __init__(self, spec: Spec = DEFAULT_SPEC) -> None:
        self.spec = spec

    def reset(self, sim) -> None:  # stateless
        pass

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64)
        angles = o[:, -2:] * np.pi  # (n, 2) bearing, elevation, rad
        return np.clip(angles / self.spec.max_steer_rad, -1.0, 1.0)
