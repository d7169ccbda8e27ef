"""Curriculum over team size and density (``--curriculum 1:0.0,3:0.05,5:0.2``).

A schedule is a list of stages ``UAVS:DENSITY`` or ``UAVS:DENSITY:COLLISION``; the last stage
is the run's target (``--uavs``, ``--density``). ``COLLISION`` (<= 0) is that stage's terminal
collision extra in place of ``--collision-penalty``, which is always the target's: with
``--collision-penalty -50 --curriculum 1:0.0:-10,5:0.1,5:0.3`` the one-UAV stage pays -10 for a
crash and the five-UAV stages -50. Training starts at the first stage and advances one stage when a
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
    collision_penalty: float | None = None  # None: the run's --collision-penalty

    def __str__(self) -> str:
        extra = "" if self.collision_penalty is None else f":{self.collision_penalty:g}"
        return f"{self.uavs}:{self.density:g}{extra}"


def parse_schedule(spec: str, uavs: int, density: float, scale: str = "paper") -> list[Stage]:
    """Stages of ``spec`` (empty = no curriculum: the target alone); one-line ValueError on bad
    input. The last stage must be the target ``(uavs, density)``."""
    if not spec.strip():
        return [Stage(uavs, density)]
    stages = []
    for k, part in enumerate(spec.split(","), start=1):
        bits = part.strip().split(":")
        try:
            if len(bits) not in (2, 3):
                raise ValueError
            st = Stage(int(bits[0]), float(bits[1]), float(bits[2]) if len(bits) == 3 else None)
        except ValueError:
            raise ValueError(
                f"--curriculum {spec!r}: stage {k} {part.strip()!r} is not UAVS:DENSITY "
                f"or UAVS:DENSITY:COLLISION (e.g. {EXAMPLE})"
            ) from None
        if st.collision_penalty is not None and not st.collision_penalty <= 0:  # NaN too
            raise ValueError(
                f"--curriculum {spec!r}: stage {k} collision extra {bits[2]} must be <= 0"
            )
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
    last = stages[-1]
    if last.collision_penalty is not None and (last.uavs, last.density) == (uavs, density):
        raise ValueError(
            f"--curriculum {spec!r}: the last stage is the target, whose collision extra is "
            f"--collision-penalty; drop its third field {last.collision_penalty:g}"
        )
    if last != Stage(uavs, density):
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
