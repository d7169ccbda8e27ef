"""Fixtures shared by the runtime tests (UDP and serial)."""

from __future__ import annotations

import pytest

from mardpg_core.spec import DEFAULT_SPEC


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    torch = pytest.importorskip("torch")  # noqa: F841 - export needs torch; the runtime does not
    from fixture_models import GoalSeekingActor

    from mardpg_train.export import export_actor

    d = tmp_path_factory.mktemp("models")
    kw = dict(
        algo="crafted",
        agent_index=0,
        sharing="all",
        train_config={},
        metrics=None,
        spec=DEFAULT_SPEC,
    )
    return {
        "greedy": export_actor(GoalSeekingActor(DEFAULT_SPEC), d / "greedy.onnx", **kw),
        "nan": export_actor(GoalSeekingActor(DEFAULT_SPEC, nan_below_m=3.0), d / "nan.onnx", **kw),
    }
