"""Deterministic test policies exported through the real export path (HIL before trained models ship).

:func:`export_goal_seeker` writes a feed-forward "actor" whose action is
``clip(gain · [bearing, elevation] / max_steer)`` from the observation's goal terms: it turns
towards the goal at up to the steering limit and ignores the rangefinders. It flies
straight to the goal in free space and collides in clutter now and then, which makes it a
good parity probe (non-trivial success rate, deterministic).
"""

from __future__ import annotations

import os
from pathlib import Path

from mardpg_sim.spec import DEFAULT_SPEC, Spec


def export_goal_seeker(
    path: str | os.PathLike, spec: Spec = DEFAULT_SPEC, gain: float = 1.0
) -> Path:
    """Write ``path`` (an .onnx file) with the goal-seeking policy; returns the path."""
    from mardpg_train.export import GoalSeekingActor, export_actor

    actor = GoalSeekingActor(spec, recurrent=False, gain=gain)
    return export_actor(actor, path, algo="goal-seeker", agent_index=0, sharing="all",
                        train_config={"goal_seeker_gain": gain}, metrics=None, spec=spec)  # fmt: skip
