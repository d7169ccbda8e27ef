"""The runtime's parts in isolation: transition table, command retries, the range-source seam."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from deploy import mavlink_io as mio  # noqa: E402
from deploy.commands import RETRY_S, TRIES, CommandSender  # noqa: E402
from deploy.distance_sensors import MavlinkRangeSource  # noqa: E402
from deploy.ranges import HOLD_KEYS, RangeSource  # noqa: E402
from deploy.states import (  # noqa: E402
    TERMINAL,
    TRANSITIONS,
    IllegalTransition,
    State,
    StateMachine,
)
from mardpg_core.frames import ray_quaternions_frd  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def test_every_state_is_reachable_and_only_table_transitions_happen(caplog):
    seen, todo = {State.WAIT_LINK}, [State.WAIT_LINK]
    while todo:
        for nxt in TRANSITIONS[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    assert seen == set(State)
    assert TERMINAL == {State.FAILED, State.LANDED}
    log = []
    sm = StateMachine(10.0, lambda t, *a: log.append((round(t, 6), *a)))
    with caplog.at_level(logging.INFO, logger="mardpg.fly"):
        sm.to(State.PREFLIGHT, "ready", 10.5)
        sm.to(State.PREFLIGHT, "ready", 10.6)  # same state and reason: nothing
        sm.to(State.SET_MODE, "OFFBOARD", 11.0)
        sm.to(State.SET_MODE, "again", 11.2)  # a new reason is logged
        with pytest.raises(IllegalTransition, match="SET_MODE -> POLICY"):
            sm.to(State.POLICY, "skip arming", 12.0)
    assert log == [
        (0.5, "WAIT_LINK", "PREFLIGHT", "ready"),
        (1.0, "PREFLIGHT", "SET_MODE", "OFFBOARD"),
        (1.2, "SET_MODE", "SET_MODE", "again"),
    ]
    assert (
        sm.state is State.SET_MODE
        and sm.since == 11.2
        and "state PREFLIGHT -> SET_MODE" in caplog.text
    )


class FakeMav:
    def __init__(self):
        self.sent = []

    def command_long_send(self, tsys, tcomp, cmd, confirmation, *p):
        self.sent.append((tsys, tcomp, cmd, confirmation, p))


class Ack:
    def __init__(self, command, result=0, target_system=1):
        self.command, self.result, self.target_system = command, result, target_system


def test_command_sender_retries_three_times_half_a_second_apart():
    mav = FakeMav()
    cs = CommandSender(mav, target_system=1)
    cs.send(mio.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=0.0)
    for t in (0.2, 0.4, RETRY_S, 0.7, 2 * RETRY_S, 1.4, 3 * RETRY_S, 3.0):
        cs.retry(t)
    assert [(s[2], s[3]) for s in mav.sent] == [(400, 0), (400, 1), (400, 2)] and TRIES == 3
    assert mav.sent[0][:2] == (1, mio.MAV_COMP_ID_AUTOPILOT1) and mav.sent[0][4][0] == 1.0
    assert not cs.in_flight(400) and cs.retries == 2
    # an ACK ends the retries; an ACK for another requester does not
    cs.send(mio.MAV_CMD_DO_SET_MODE, 1, 6, now=5.0)
    cs.on_ack(Ack(mio.MAV_CMD_DO_SET_MODE, target_system=7), 5.1)
    assert cs.in_flight(mio.MAV_CMD_DO_SET_MODE)
    cs.on_ack(Ack(mio.MAV_CMD_DO_SET_MODE), 5.2)
    cs.retry(6.0)
    assert not cs.in_flight(mio.MAV_CMD_DO_SET_MODE) and len(mav.sent) == 4
    assert cs.results[mio.MAV_CMD_DO_SET_MODE] == mio.MAV_RESULT_ACCEPTED
    # send_every: not while in flight, and not again within every_s
    cs.send_every(mio.MAV_CMD_NAV_TAKEOFF, now=10.0, every_s=1.5)
    cs.send_every(mio.MAV_CMD_NAV_TAKEOFF, now=10.1, every_s=1.5)
    cs.on_ack(Ack(mio.MAV_CMD_NAV_TAKEOFF, result=mio.MAV_RESULT_DENIED), 10.2)
    cs.send_every(mio.MAV_CMD_NAV_TAKEOFF, now=11.0, every_s=1.5)
    cs.send_every(mio.MAV_CMD_NAV_TAKEOFF, now=11.6, every_s=1.5)
    assert [s[2] for s in mav.sent[4:]] == [22, 22]


class Ds:
    _header = NS(srcSystem=1, srcComponent=mio.MAV_COMP_ID_AUTOPILOT1)

    def __init__(self, i, cm=500, quality=100, q=None):
        self.id, self.current_distance, self.min_distance, self.max_distance = i, cm, 0, 1000
        self.orientation = mio.MAV_SENSOR_ROTATION_CUSTOM
        self.quaternion = list(ray_quaternions_frd(DEFAULT_SPEC)[i] if q is None else q)
        self.signal_quality = quality


def test_strict_distance_sensor_source_frames_and_counted_reasons():
    src = MavlinkRangeSource(DEFAULT_SPEC, strict=True)
    assert isinstance(src, RangeSource) and src.n_rays == 25
    assert set(src.handlers()) == {"DISTANCE_SENSOR"}
    assert src.missing() == "DISTANCE_SENSOR for rays [0, 1, 2, 3, 4, 5, 6, 7]…"
    f = src.read(0.0, 0.3)
    assert not f.valid and f.key == "not_ready" and f.reason.startswith("no DISTANCE_SENSOR")
    for i in range(25):
        src.on_distance_sensor(Ds(i, cm=300 + i), 1.0)
    assert src.missing() is None and src.refusal() is None
    f = src.read(1.1, 0.3)
    assert f.valid and f.key == "" and np.allclose(f.range_m, (300 + np.arange(25)) / 100)
    src.on_distance_sensor(Ds(4, cm=1100, quality=1), 1.1)  # over max: no return = 10 m
    assert src.read(1.1, 0.3).valid and src.read(1.1, 0.3).range_m[4] == 10.0
    assert src.stats() == {"no_return_readings": 1}
    for cm, quality, key in ((65535, 100, "unknown"), (400, 1, "invalid")):
        src.on_distance_sensor(Ds(4, cm=cm, quality=quality), 1.2)
        f = src.read(1.2, 0.3)
        assert not f.valid and f.key == key and "id 4" in f.reason and key in HOLD_KEYS
    assert src.read(1.35, 0.3).key == "stale"  # every other ray is 0.35 s old now
    src.on_distance_sensor(Ds(30, q=[1.0, 0.0, 0.0, 0.0]), 1.3)  # not one of ours: ignored
    assert src.ignored_ids == {"DISTANCE_SENSOR id 30"}
    src = MavlinkRangeSource(DEFAULT_SPEC, strict=True)  # pointing along another ray: refused
    src.on_distance_sensor(Ds(3, q=ray_quaternions_frd(DEFAULT_SPEC)[4]), 1.3)
    assert "sensor layout mismatch" in src.refusal() and src.read(1.3, 0.3).key == "layout"


def test_one_range_seam_every_source_and_the_default():
    from deploy.pointcloud import PointCloudSource
    from deploy.ranges import make_range_source

    src = make_range_source(NS(sensors="mavlink"), DEFAULT_SPEC)  # FlyConfig's default
    assert type(src) is MavlinkRangeSource and isinstance(src, RangeSource)
    assert set(src.handlers()) == {"DISTANCE_SENSOR"} and src.missing().startswith(
        "DISTANCE_SENSOR for rays"
    )
    t = [0.0]
    cloud = PointCloudSource(DEFAULT_SPEC, clock=lambda: t[0])
    assert isinstance(cloud, RangeSource) and cloud.handlers() == {} and cloud.refusal() is None
    for f in (
        src.read(0.0, 0.3),
        cloud.read(0.0, 0.3),
        cloud.push_points(np.full((1, 3), np.nan), 0.0),
    ):
        assert not f.valid and f.key in HOLD_KEYS and np.isnan(f.range_m).all()
    assert cloud.push_points(np.array([[4.0, 0.0, 0.0]]), 0.0).valid and cloud.missing() is None
    t[0] = 0.5
    assert cloud.read(0.5, 0.3).key == "stale"
    with pytest.raises(
        ValueError, match="--sensors must be one of mavlink, pointcloud, got 'lidar'"
    ):
        make_range_source(NS(sensors="lidar"), DEFAULT_SPEC)


def test_hil_imports_neither_the_cli_nor_torch():
    code = (
        "import sys, hil.lockstep_runtime, hil.launcher, hil.bridge, hil.mock_autopilot; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'mardpg_nav', 'torch', "
        "'mardpg_train'}))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


# ------------------------------------------------------------------ the runtime on a stepped clock
class Vehicle:
    """MAVLink messages from a PX4-like autopilot (sysid 1, component 1), packed as on the wire."""

    def __init__(self):
        from pymavlink.dialects.v20 import common as mavlink

        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.quats = ray_quaternions_frd(DEFAULT_SPEC)

    def _p(self, msg):
        msg.pack(self.mav)
        return msg

    def frame(self, yaw=0.0, pitch=0.0, pos=(0.0, 0.0, -2.0), cm=1000):
        m = self.mav
        out = [
            self._p(m.heartbeat_encode(2, 12, 129, mio.PX4_OFFBOARD, 4, 3)),
            self._p(m.attitude_encode(0, 0.0, pitch, yaw, 0.0, 0.0, 0.0)),
            self._p(m.local_position_ned_encode(0, *pos, 0.0, 0.0, 0.0)),
            self._p(m.home_position_encode(0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0, 0, 0], 0, 0, 0, 0)),
        ]
        for i in range(DEFAULT_SPEC.n_rays):
            out.append(
                self._p(
                    m.distance_sensor_encode(
                        0, 20, 1000, cm, 0, i, 100, 255, 0.0, 0.0, list(self.quats[i]), 100
                    )
                )
            )
        return out


def test_runtime_observes_the_measured_attitude_and_holds_on_a_large_yaw_error(models, tmp_path):
    """One Runtime class on a stepped clock, no subclass: the commanded heading and climb are the
    ATTITUDE yaw/pitch plus one steering step, never the runtime's own integral; a vehicle that
    lags its command by more than the ray spacing (30 deg) is held, and the reason counted."""
    import math
    import socket

    from deploy.runtime import FlyConfig, Runtime
    from hil.lockstep_runtime import SteppedClock
    from mardpg_core.frames import yaw_ned_to_heading
    from mardpg_core.spec import wrap_angle

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    clock = SteppedClock(0.0)
    # goal due east, vehicle facing north: the goal seeker steers right at full rate
    cfg = FlyConfig(
        connect=f"udpout:127.0.0.1:{port}",
        model=str(models["greedy"]),
        goal_ned_m=(0.0, 500.0, -2.0),
        start_alt_m=2.0,
        log_dir=str(tmp_path),
        log_stem="u",
    )
    rt = Runtime(cfg, clock=clock)
    veh = Vehicle()
    step = DEFAULT_SPEC.max_steer_rad
    try:
        t = 0.0
        while rt.state is not State.POLICY and t < 5.0:
            t = round(t + 0.1, 6)
            clock.t_s = t
            for m in veh.frame(yaw=0.0):
                rt.handle(m, t)
            rt.tick(t)
        assert rt.state is State.POLICY and rt.altitude_m() == 2.0, rt.reason
        yaw0 = 0.0
        assert math.isclose(rt.heading, float(yaw_ned_to_heading(yaw0)) + rt._last_action[0] * step)
        # the vehicle has not turned (yaw still 0) and pitches 0.2 rad up: the command is one
        # step from the measured attitude, not two steps from the last command
        for pitch in (0.2, -0.1):
            t = round(t + 0.1, 6)
            for m in veh.frame(yaw=yaw0, pitch=pitch):
                rt.handle(m, t)
            rt.tick(t)
            a0, a1 = rt._last_action
            assert rt.state is State.POLICY and abs(a0) > 0.5
            assert math.isclose(rt.heading, float(wrap_angle(yaw_ned_to_heading(yaw0) + a0 * step)))
            assert math.isclose(
                rt.climb, float(np.clip(pitch + a1 * step, -math.pi / 4, math.pi / 4))
            )
        # a gust turns it 15 deg the wrong way: 45 deg behind its command -> hold, counted
        t = round(t + 0.1, 6)
        for m in veh.frame(yaw=math.radians(15.0) * np.sign(rt._last_action[0])):  # NED yaw: CW
            rt.handle(m, t)
        rt.tick(t)
        assert (
            rt.state is State.HOLD
            and rt.reason.startswith("yaw error")
            and "exceeds 30 deg" in rt.reason
        )
        assert rt.hold_reasons == {"yaw_error": 1}
        t = round(t + 0.1, 6)
        for m in veh.frame(yaw=0.0):
            rt.handle(m, t)
        rt.tick(t)
        assert rt.state is State.POLICY  # resumed from the measured attitude
    finally:
        rt.close()
    import json

    summary = json.loads((tmp_path / "u.json").read_text())
    assert summary["counts"]["hold_reasons"] == {"yaw_error": 1}


def test_drain_yields_every_message_of_each_read_in_order_and_skips_bad_data():
    """``mio.drain`` on a real UDP link: several messages in one datagram, a message split over
    two datagrams, and corrupt bytes between messages (BAD_DATA, skipped)."""
    import socket
    import time

    rx = mio.connect("udpin:127.0.0.1:0", source_system=255, source_component=190)
    port = rx.port.getsockname()[1]
    tx = mio.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [tx.attitude_encode(k, 0.1 * k, 0, 0, 0, 0, 0).pack(tx) for k in range(5)]
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        out.sendto(msgs[0] + msgs[1] + b"\x00\x11garbage" + msgs[2], ("127.0.0.1", port))
        out.sendto(msgs[3][:7], ("127.0.0.1", port))
        out.sendto(msgs[3][7:] + msgs[4], ("127.0.0.1", port))
        mio.wait_readable([rx], 1.0)
        time.sleep(0.05)  # all three datagrams queued
        got = [m.time_boot_ms for m in mio.drain(rx) if m.get_type() == "ATTITUDE"]
        assert got == [0, 1, 2, 3, 4]
        assert list(mio.drain(rx)) == []  # nothing left, no blocking
    finally:
        out.close()
        rx.close()
