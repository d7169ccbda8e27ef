"""Deterministic test policies exported through the real export path (HIL before trained models ship).

:func:`export_goal_seeker` writes a feed-forward "actor" whose action is
``clip(gain · [bearing, elevation] / max_steer)`` from the observation's goal terms: it turns
towards the goal at up to the steering limit and ignores the rangefinders. It flies
straight to the goal in free space and collides in clutter now and then, which makes it a
good parity probe (non-trivial success rate, deterministic).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from mardpg_sim.spec import DEFAULT_SPEC, Spec


def export_goal_seeker(
    path: str | os.PathLike, spec: Spec = DEFAULT_SPEC, gain: float = 1.0
) -> Path:
    """Write ``path`` (an .onnx file) with the goal-seeking policy; returns the path."""
    import torch
    from torch import nn

    from mardpg_train.export import export_actor

    class GoalSeeker(nn.Module):
        recurrent = False
        hidden_size = 0

        def __init__(self) -> None:
            super().__init__()
            self.spec = spec
            self.register_buffer("k", torch.tensor(gain * math.pi / spec.max_steer_rad))

        def step(self, obs, h=None, c=None):
            return torch.clamp(obs[:, -2:] * self.k, -1.0, 1.0), h, c

    return export_actor(GoalSeeker(), path, algo="goal-seeker", agent_index=0, sharing="all",
                        train_config={"goal_seeker_gain": gain}, metrics=None, spec=spec)  # fmt: skip
