"""Test tiers, and fixtures shared by the runtime tests (UDP and serial).

Every test is ``unit`` or ``integration``; ``slow`` ones (> ~20 s: learning thresholds,
long sweeps) carry that marker too and are left out unless asked for (``-m slow``).

- ``unit``: one process, no network, no wall clock; deterministic.
- ``integration``: subprocesses (the CLI, worker pools, Ray), UDP/serial MAVLink links, or
  real-time flight against the mock autopilot.

A whole file is integration when it is listed in :data:`INTEGRATION_FILES`; in the other files
a test that spawns processes says so with ``@pytest.mark.integration``; the rest are unit.
"""

from __future__ import annotations

import pytest

from mardpg_core.spec import DEFAULT_SPEC

INTEGRATION_FILES = {
    "test_deploy_runtime.py",  # `mardpg fly` against the mock autopilot over UDP, real time
    "test_demo.py",  # `mardpg demo` through the HIL launcher (UDP)
    "test_hil_e2e.py",  # the HIL launcher: bridge, autopilots and runtimes over sockets
    "test_mavsdk.py",  # MAVSDK's mavsdk_server against the mock autopilot
    "test_mock_autopilot.py",  # the mock autopilot over UDP
    "test_serial_link.py",  # MAVLink over a pseudo-terminal
    "test_train_run.py",  # collector worker processes, SIGINT to a training subprocess
}
TIERS = ("unit", "integration")


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(config, items):
    for item in items:
        if any(item.get_closest_marker(t) for t in TIERS):
            continue
        tier = "integration" if item.path.name in INTEGRATION_FILES else "unit"
        item.add_marker(getattr(pytest.mark, tier))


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
