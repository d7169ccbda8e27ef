"""``mardpg bench train --profile``: every phase of an update is measured."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402
from mardpg_nav.commands.bench_train import PHASES, _synthetic_replay, profile_update  # noqa: E402
from mardpg_train.config import TrainConfig  # noqa: E402
from mardpg_train.learner import Learner  # noqa: E402

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("algo", ["mardpg", "maddpg"])
def test_profile_times_every_phase_of_an_update(algo):
    cfg = TrainConfig(
        algo=algo, uavs=2, batch_size=4, window=6, burn_in=2, actor_hidden=8, critic_hidden=8
    )
    learner = Learner(cfg, DEFAULT_SPEC)
    rp = _synthetic_replay(cfg, DEFAULT_SPEC, np.random.default_rng(0))
    prof = profile_update(learner, rp, cfg, n=2)
    assert set(prof) == {"ms_per_update", *PHASES}
    assert all(prof[k] > 0 for k in PHASES), prof
    assert learner.n_updates == 3  # one warm-up + two profiled
