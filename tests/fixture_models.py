"""Crafted test policies, exported through the real export path (tests only, not shipped).

:class:`GoalSeekingActor` steers straight at the goal from the observation's goal terms and
ignores the rangefinders: it flies straight to the goal in free space and collides in clutter
now and then, which makes it a good parity probe (non-trivial success rate, deterministic).
:func:`export_goal_seeker` writes it as a feed-forward ``.onnx`` file (the HIL and demo tests).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from mardpg_core.spec import DEFAULT_SPEC, Spec


class GoalSeekingActor(nn.Module):
    """A crafted, untrained "actor" that steers straight at the goal (plumbing tests, HIL demos).

    Action = clip(gain · bearing / max_steer, gain · elevation / max_steer) from obs[-2:], so in
    free space it flies a straight line to the goal; it ignores the rangefinders. With
    ``nan_below_m`` the action is NaN whenever the centre ray reads less than that many metres
    (a fault-injection model). ``recurrent=True`` exports it like an LSTM actor (the state
    passes through unchanged); ``recurrent=False`` like a feed-forward one (no state inputs).
    """

    def __init__(
        self,
        spec: Spec,
        nan_below_m: float | None = None,
        hidden_size: int = 4,
        recurrent: bool = True,
        gain: float = 1.0,
    ):
        super().__init__()
        self.spec = spec
        self.recurrent = recurrent
        self.hidden_size = hidden_size if recurrent else 0
        self.gain = float(gain * torch.pi / spec.max_steer_rad)
        self.centre = 2 + spec.n_rays // 2
        self.nan_below = None if nan_below_m is None else nan_below_m / spec.range_max_m

    def step(self, obs: torch.Tensor, h: torch.Tensor | None = None, c: torch.Tensor | None = None):
        a = torch.clamp(obs[:, -2:] * self.gain, -1.0, 1.0)
        if self.nan_below is not None:
            close = obs[:, self.centre : self.centre + 1] < self.nan_below
            a = a + torch.where(close, torch.full_like(a, float("nan")), torch.zeros_like(a))
        if not self.recurrent:
            return a, h, c
        return a, h + 0.0, c + 0.0


def export_goal_seeker(
    path: str | os.PathLike, spec: Spec = DEFAULT_SPEC, gain: float = 1.0
) -> Path:
    """Write ``path`` (an .onnx file) with the goal-seeking policy; returns the path."""
    from mardpg_train.export import export_actor

    actor = GoalSeekingActor(spec, recurrent=False, gain=gain)
    return export_actor(
        actor,
        path,
        algo="goal-seeker",
        agent_index=0,
        sharing="all",
        train_config={"goal_seeker_gain": gain},
        metrics=None,
        spec=spec,
    )
