"""deploy/ without torch or pybullet; sensor-state checks; CLI input errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from deploy import mavlink_io as mio  # noqa: E402
from deploy.distance_sensors import MavlinkRangeSource  # noqa: E402
from deploy.sensors import SensorState  # noqa: E402
from mardpg_core.frames import ray_quaternions_frd  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.integration
def test_deploy_imports_neither_torch_nor_pybullet():
    code = (
        "import pkgutil, importlib, sys, deploy\n"
        "mods = [m.name for m in pkgutil.walk_packages(deploy.__path__, 'deploy.')]\n"
        "assert len(mods) >= 5, mods\n"
        "for m in mods: importlib.import_module(m)\n"
        "import mardpg_nav.commands.fly, mardpg_nav.commands.mock_autopilot\n"
        "bad = [m for m in ('torch', 'pybullet', 'mardpg_train', 'onnx') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "import mardpg_nav.cli; mardpg_nav.cli.build_parser()  # what `mardpg fly` loads first\n"
        "bad = [m for m in ('torch', 'pybullet', 'onnx') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "print('ok', len(mods))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout.startswith("ok"), r.stderr


class _Msg:
    def __init__(self, **kw):
        self.__dict__.update(kw)


_HEADER = _Msg(srcSystem=1, srcComponent=mio.MAV_COMP_ID_AUTOPILOT1)


def _ds(i, cm=1000, q=None, orientation=100, mn=0, mx=1000, quality=0):
    q = ray_quaternions_frd(DEFAULT_SPEC)[i] if q is None else q
    return _Msg(
        _header=_HEADER,
        id=i,
        current_distance=cm,
        min_distance=mn,
        max_distance=mx,
        orientation=orientation,
        quaternion=list(q),
        signal_quality=quality,
    )


def _full(s: SensorState, now: float):
    s.on_heartbeat(_Msg(autopilot=12, base_mode=129, custom_mode=mio.PX4_OFFBOARD), now)
    s.on_attitude(_Msg(yaw=0.3), now)
    s.on_local_position(_Msg(x=1.0, y=2.0, z=-3.0, vx=0, vy=0, vz=0), now)
    for i in range(25):
        s.ranges.on_distance_sensor(_ds(i), now)


def _strict() -> SensorState:
    return SensorState(DEFAULT_SPEC, MavlinkRangeSource(DEFAULT_SPEC, strict=True))


def test_sensor_state_faults():
    s = _strict()
    _full(s, 10.0)
    assert (
        s.ranges.ready
        and s.ranges.refusal() is None
        and s.armed
        and s.fault(10.05, 0.3, 3.0) is None
    )
    assert "stale" in s.fault(10.31, 0.3, 3.0)
    assert "link lost" in s.fault(13.1, 100.0, 3.0)
    # above max_distance: no return within range (ArduPilot: max + 1 m; PX4: also quality 1)
    for quality in (0, 1):
        s.ranges.on_distance_sensor(_ds(5, cm=1100, quality=quality), 10.1)
        assert s.fault(10.1, 0.3, 3.0) is None and s.ranges.read(10.1, 0.3).range_m[5] == 10.0
    # the 25 readings of _full at the maximum range (1000 cm) and the 2 above it: no return
    assert s.ranges.stats() == {"no_return_readings": 25 + 2}
    s.ranges.on_distance_sensor(_ds(5, cm=65535), 10.1)
    assert "id 5 reading is unknown (65535)" in s.fault(10.1, 0.3, 3.0)
    s.ranges.on_distance_sensor(_ds(5, cm=30, mn=50), 10.1)
    assert "id 5 reading 30 cm is below its minimum 50 cm" in s.fault(10.1, 0.3, 3.0)
    s.ranges.on_distance_sensor(_ds(5, cm=400, quality=1), 10.1)
    assert "invalid" in s.fault(10.1, 0.3, 3.0)
    s.ranges.on_distance_sensor(_ds(5, cm=400), 10.1)
    assert s.fault(10.1, 0.3, 3.0) is None and s.ranges.read(10.1, 0.3).range_m[5] == 4.0
    s.on_attitude(_Msg(yaw=float("nan")), 10.1)
    assert "not finite" in s.fault(10.1, 0.3, 3.0)


def test_sensor_layout_checked():
    s = _strict()
    s.ranges.on_distance_sensor(_ds(3, orientation=25), 0.0)
    assert "orientation 25" in s.ranges.refusal()
    s = _strict()
    s.ranges.on_distance_sensor(_ds(3, q=ray_quaternions_frd(DEFAULT_SPEC)[4]), 0.0)
    assert "sensor layout mismatch" in s.ranges.refusal()
    s = _strict()
    s.ranges.on_distance_sensor(_ds(3, mx=1200), 0.0)
    assert "does not match" in s.ranges.refusal()
    s = _strict()
    s.ranges.on_distance_sensor(
        _ds(3, q=-np.asarray(ray_quaternions_frd(DEFAULT_SPEC)[3])), 0.0
    )  # same rotation
    s.ranges.on_distance_sensor(_ds(30, q=[1.0, 0.0, 0.0, 0.0]), 0.0)  # not one of ours: ignored
    assert s.ranges.refusal() is None and s.ranges.ignored_ids == {"DISTANCE_SENSOR id 30"}


@pytest.mark.integration
def test_fly_bad_input_is_one_line(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "fly",
            "--model",
            str(tmp_path / "none.onnx"),
            "--goal",
            "1,2",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--goal must be three finite numbers" in r.stderr
    assert r.stderr.strip().count("\n") == 0
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "fly",
            "--model",
            str(tmp_path / "none.onnx"),
            "--goal",
            "1,2,-3",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "does not exist" in r.stderr and r.stderr.strip().count("\n") == 0
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "fly",
            "--model",
            str(tmp_path / "none.onnx"),
            "--goal",
            "1,2,-3",
            "--shield",
            "--range-sigma",
            "-1",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--range-sigma must be a noise sigma >= 0" in r.stderr
    assert r.stderr.strip().count("\n") == 0
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "fly",
            "--model",
            str(tmp_path / "none.onnx"),
            "--goal",
            "1,2,-3",
            "--range-sigma",
            "0.5",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "it needs --shield" in r.stderr


def test_step_one_is_step_bit_for_bit():
    """The runtime's one-agent path gives the batched step's actions and LSTM state exactly."""
    from deploy.policy import OnnxPolicy

    model = ROOT / "onnx_models" / "mardpg"
    a, b = OnnxPolicy(model), OnnxPolicy(model)
    a.reset_n(3)
    b.reset_n(3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs = rng.uniform(-1, 1, (1, a.spec.obs_dim)).astype(np.float32)
        for agent in (1, 2):
            assert np.array_equal(a.step(obs, np.array([agent]))[0], b.step_one(obs, agent))
    assert all(np.array_equal(x, y) for x, y in zip(a.state, b.state))
