"""Moved to :mod:`mardpg_core.primitives` (the bottom layer that ``deploy/`` shares); this name
stays
for the modules that still import it from the simulator package."""

from mardpg_core.primitives import *  # noqa: F403
