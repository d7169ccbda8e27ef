"""Moved to :mod:`mardpg_core.spec` (the bottom layer that ``deploy/`` shares); this name stays
for the modules that still import it from the simulator package."""

from mardpg_core.spec import *  # noqa: F403
