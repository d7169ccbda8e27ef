"""mardpg_sim: PyBullet multi-UAV worlds, rangefinders, kinematics, reward and the PettingZoo env.

Importing the package does not import pybullet. The spec, frames, motion primitives and the
memplan planner/shield it evaluates live one layer down, in :mod:`mardpg_core`, which the
onboard runtime (``deploy/``) imports too.
"""

from __future__ import annotations

from mardpg_core.spec import DEFAULT_SPEC, Spec, build_observation

__all__ = ["DEFAULT_SPEC", "Spec", "build_observation", "make_env", "SCENES"]

SCENES = ("pillars", "cylinders", "forest", "rings")


def __getattr__(name: str):
    if name == "make_env":
        from .env import make_env

        return make_env
    raise AttributeError(f"module 'mardpg_sim' has no attribute {name!r}")
