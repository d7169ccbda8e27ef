"""Non-learned controllers evaluated next to the learned policies.

``greedy``: steer straight at the goal (ignores obstacles) — a floor for the metrics.
``orca3d``: ORCA-3D through the real RVO2-3D library (``jt-pyrvo23d``), see :mod:`.orca`.
``gap``: a reactive ray-gap planner on the actors' own observation, see :mod:`.gap`; also
the scripted expert of demonstration-guided training (``mardpg train --bc-weight``).
``oracle``: a privileged planner on the true map (not deployable), see :mod:`.oracle`; an
upper reference ("can these worlds be flown at all?").
``memplan``: motion primitives against the UAV's own remembered ray hits (deployable: own
sensing, own position, no map), see :mod:`mardpg_core.planner` (it flies on the aircraft too,
so it lives in the bottom layer).
"""

from __future__ import annotations

from .gap import GapPolicy
from .greedy import GreedyPolicy

__all__ = ["GapPolicy", "GreedyPolicy", "Orca3DPolicy", "make_baseline", "BASELINES"]

BASELINES = ("greedy", "orca3d", "gap", "memplan", "oracle")


def make_baseline(name: str, **kwargs):
    """Construct a baseline by name (picklable entry point for worker processes)."""
    if name == "greedy":
        return GreedyPolicy(**kwargs)
    if name == "gap":
        return GapPolicy(**kwargs)
    if name == "memplan":
        from mardpg_core.planner import MemoryPlannerPolicy

        return MemoryPlannerPolicy(**kwargs)
    if name == "oracle":
        from .oracle import OraclePolicy

        return OraclePolicy(**kwargs)
    if name == "orca3d":
        from .orca import Orca3DPolicy

        return Orca3DPolicy(**kwargs)
    raise ValueError(f"unknown baseline {name!r} (expected one of {', '.join(BASELINES)})")


def __getattr__(name: str):
    if name == "Orca3DPolicy":
        from .orca import Orca3DPolicy

        return Orca3DPolicy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
