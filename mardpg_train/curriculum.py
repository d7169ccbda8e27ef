"""Curriculum over team size and density (``--curriculum 1:0.0,3:0.05,5:0.2``).

A schedule is a list of stages ``UAVS:DENSITY``; the last stage is the run's target
(``--uavs``, ``--density``). Training starts at the first stage and advances one stage when a
held-out evaluation *on the current stage's worlds* reaches ``--curriculum-threshold``
success (:func:`next_stage`). The networks are always built for the target team: a stage with
``m`` < ``n`` UAVs flies ``m`` of the ``n`` agent slots and leaves the others empty (no
observation, never active), and the slots it uses rotate from episode to episode so every
per-agent actor is trained (:func:`stage_slots`). The centralized critic sees empty slots as it
sees UAVs that have finished: zero actions.

The stage index is part of the checkpoint; the schedule is part of the config, so a resume
with another schedule is refused like any other changed setting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mardpg_sim.density import DENSITY_RANGES

EXAMPLE = "1:0.0,3:0.05,5:0.2"


@dataclass(frozen=True)
class Stage:
    uavs: int
    density: float

    def __str__(self) -> str:
        return f"{self.uavs}:{self.density:g}"


def parse_schedule(spec: str, uavs: int, density: float, scale: str = "paper") -> list[Stage]:
    """Stages of ``spec`` (empty = no curriculum: the target alone); one-line ValueError on bad
    input. The last stage must be the target ``(uavs, density)``."""
    if not spec.strip():
        return [Stage(uavs, density)]
    stages = []
    for k, part in enumerate(spec.split(","), start=1):
        bits = part.strip().split(":")
        try:
            if len(bits) != 2:
                raise ValueError
            st = Stage(int(bits[0]), float(bits[1]))
        except ValueError:
            raise ValueError(
                f"--curriculum {spec!r}: stage {k} {part.strip()!r} is not UAVS:DENSITY "
                f"(e.g. {EXAMPLE})"
            ) from None
        if not 1 <= st.uavs <= uavs:
            raise ValueError(
                f"--curriculum {spec!r}: stage {k} has {st.uavs} UAVs; expected 1 to --uavs {uavs}"
            )
        lo, hi = DENSITY_RANGES[scale]  # the densities of the run's scale (mardpg_sim.density)
        if not lo <= st.density <= hi:
            raise ValueError(
                f"--curriculum {spec!r}: stage {k} density {st.density:g} is outside "
                f"[{lo:g}, {hi:g}] ({scale} scale)"
            )
        stages.append(st)
    if stages[-1] != Stage(uavs, density):
        raise ValueError(
            f"--curriculum {spec!r}: the last stage must be the run's target "
            f"{Stage(uavs, density)} (--uavs {uavs} --density {density:g}), got {stages[-1]}"
        )
    return stages


def next_stage(stage: int, n_stages: int, success: float | None, threshold: float) -> int:
    """The stage after an evaluation of ``stage`` that scored ``success``: one stage on when it
    reaches ``threshold``, never past the last."""
    if success is not None and success >= threshold and stage < n_stages - 1:
        return stage + 1
    return stage


def stage_slots(m: int, n: int, episode: int) -> np.ndarray:
    """The ``m`` of ``n`` agent slots that episode ``episode`` of a stage flies: consecutive,
    starting at ``episode % n`` (all slots when ``m == n``)."""
    if m == n:
        return np.arange(n)
    return (episode + np.arange(m)) % n
