"""The mock autopilot: protocol behaviour (in-process, fake clock) and the CLI process over UDP."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from deploy import mavlink_io as mio  # noqa: E402
from hil.mock_autopilot import MockVehicle  # noqa: E402
from mardpg_core.frames import ray_quaternions_frd  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


class Wire:
    """A MAVLink byte sink that parses what the vehicle sends."""

    def __init__(self):
        self.parser = mavlink.MAVLink(None)
        self.msgs: list = []

    def write(self, buf: bytes) -> None:
        for m in self.parser.parse_buffer(bytes(buf)) or []:
            self.msgs.append(m)

    def of(self, t: str) -> list:
        return [m for m in self.msgs if m.get_type() == t]


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make(personality="px4"):
    wire, clock = Wire(), Clock()
    mav = mavlink.MAVLink(wire, srcSystem=1, srcComponent=1)
    veh = MockVehicle(mav, sysid=1, personality=personality, clock=clock)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    return veh, wire, clock, gcs


def run_for(veh, clock, seconds, dt=0.01, each=None):
    for _ in range(int(round(seconds / dt))):
        clock.t += dt
        if each:
            each()
        veh.tick(clock.t)


def packed(gcs, msg):
    msg.pack(gcs)  # sets the header (source ids), as on the wire
    return msg


def cmd(veh, gcs, command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    veh.handle(packed(gcs, gcs.command_long_encode(1, 1, command, 0, *p)))


def vel_sp(gcs, vn, ve, vd, yaw=0.0, mask=mio.TYPE_MASK_VEL_YAW):
    return packed(
        gcs,
        gcs.set_position_target_local_ned_encode(
            0, 1, 1, 1, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0
        ),
    )


def test_heartbeat_and_streams():
    veh, wire, clock, _ = make()
    run_for(veh, clock, 2.05)
    hbs = wire.of("HEARTBEAT")
    assert len(hbs) == 3  # 1 Hz (t = 0, 1, 2)
    hb = hbs[0]
    assert hb.get_srcComponent() == 1 and hb.autopilot == 12 and hb.type == 2
    assert hb.custom_mode == mio.PX4_HOLD and not hb.base_mode & 128
    assert len(wire.of("SYS_STATUS")) == 3
    assert 38 <= len(wire.of("ATTITUDE")) <= 43 and 38 <= len(wire.of("LOCAL_POSITION_NED")) <= 43
    ds = wire.of("DISTANCE_SENSOR")
    assert {m.id for m in ds} == set(range(25))
    q = ray_quaternions_frd(DEFAULT_SPEC)
    for m in ds[:25]:
        assert m.orientation == 100 and m.max_distance == 1000 and m.min_distance == 0
        # free space: no return within range, as PX4 sends it (over max, flagged invalid)
        assert m.current_distance == 1100 and m.signal_quality == 1
        assert np.allclose(m.quaternion, q[m.id], atol=1e-6)


def test_commands_acks_and_requests():
    veh, wire, clock, gcs = make()
    cmd(veh, gcs, mio.MAV_CMD_REQUEST_MESSAGE, 148)
    cmd(veh, gcs, mio.MAV_CMD_REQUEST_MESSAGE, 242)
    cmd(veh, gcs, 31000)  # unknown
    acks = wire.of("COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(512, 0), (512, 0), (31000, 3)]
    assert all(a.target_system == 255 and a.target_component == 190 for a in acks)
    assert wire.of("AUTOPILOT_VERSION")[0].capabilities & 8192
    assert len(wire.of("HOME_POSITION")) == 1
    cmd(veh, gcs, mio.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert veh.armed and wire.of("COMMAND_ACK")[-1].result == 0
    run_for(veh, clock, 1.01)
    assert wire.of("HEARTBEAT")[-1].base_mode & 128
    # a command for another system is not ours
    n = len(wire.of("COMMAND_ACK"))
    veh.handle(
        packed(
            gcs,
            gcs.command_long_encode(7, 1, mio.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0),
        )
    )
    assert veh.armed and len(wire.of("COMMAND_ACK")) == n
    cmd(veh, gcs, mio.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert not veh.armed


def test_offboard_needs_stream_follows_velocity_and_times_out():
    veh, wire, clock, gcs = make()
    cmd(veh, gcs, mio.MAV_CMD_DO_SET_MODE, 1, mio.PX4_MAIN_OFFBOARD)
    assert wire.of("COMMAND_ACK")[-1].result != 0 and veh.mode_name == "HOLD"
    cmd(veh, gcs, mio.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # a stream of 0.9 s is not enough: PX4 takes OFFBOARD after more than 1 s of setpoints
    run_for(veh, clock, 0.9, each=lambda: veh.handle(vel_sp(gcs, 0, 0, 0)))
    cmd(veh, gcs, mio.MAV_CMD_DO_SET_MODE, 1, mio.PX4_MAIN_OFFBOARD)
    assert wire.of("COMMAND_ACK")[-1].result == mio.MAV_RESULT_TEMPORARILY_REJECTED
    assert veh.mode_name == "HOLD"
    run_for(veh, clock, 0.15, each=lambda: veh.handle(vel_sp(gcs, 0, 0, 0)))
    cmd(veh, gcs, mio.MAV_CMD_DO_SET_MODE, 1, mio.PX4_MAIN_OFFBOARD)
    assert wire.of("COMMAND_ACK")[-1].result == 0 and veh.mode_name == "OFFBOARD"
    # climb, then north at 3 m/s with yaw east; a speed above the limit is clipped
    run_for(veh, clock, 1.0, each=lambda: veh.handle(vel_sp(gcs, 0, 0, -2.0)))
    assert -2.2 < veh.pos_ned[2] < -1.7
    p0 = veh.pos_ned.copy()
    run_for(veh, clock, 2.0, each=lambda: veh.handle(vel_sp(gcs, 3.0, 0, 0, yaw=math.pi / 2)))
    d = veh.pos_ned - p0
    assert 5.5 < d[0] < 6.1 and abs(d[1]) < 1e-6 and abs(veh.yaw_rad - math.pi / 2) < 1e-3
    lp = wire.of("LOCAL_POSITION_NED")[-1]
    assert abs(lp.x - veh.pos_ned[0]) < 0.2 and abs(lp.vx - 3.0) < 0.05
    run_for(veh, clock, 1.0, each=lambda: veh.handle(vel_sp(gcs, 100.0, 0, 0)))
    assert abs(np.linalg.norm(veh.vel_ned) - DEFAULT_SPEC.speed_m_s) < 1e-6
    # setpoints stop: COM_OF_LOSS_T (1 s) later PX4 falls back to Position mode
    # (COM_OBL_RC_ACT 0) and the vehicle stops where it is
    run_for(veh, clock, 0.95)
    assert veh.mode_name == "OFFBOARD"
    run_for(veh, clock, 0.1)
    assert veh.mode_name == "POSCTL" and veh.custom_mode == mio.PX4_POSCTL
    assert any(e.startswith("POSCTL (offboard setpoints lost for 1.0 s") for _, e in veh.events)
    p_lost = veh.pos_ned.copy()
    run_for(veh, clock, 3.0)
    assert np.linalg.norm(veh.vel_ned) < 0.05 and veh.armed
    assert np.linalg.norm(veh.pos_ned - p_lost) < 5.0 * 0.5  # braked from 5 m/s, held there
    assert wire.of("HEARTBEAT")[-1].custom_mode == mio.PX4_POSCTL
    # disarm in the air is refused, land then disarms on the ground
    cmd(veh, gcs, mio.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert veh.armed and wire.of("COMMAND_ACK")[-1].result == mio.MAV_RESULT_DENIED
    cmd(veh, gcs, mio.MAV_CMD_NAV_LAND)
    run_for(veh, clock, 3.0)
    assert not veh.armed and veh.on_ground


def test_ardupilot_personality():
    veh, wire, clock, gcs = make("ardupilot")
    run_for(veh, clock, 0.05)
    assert wire.of("HEARTBEAT")[0].autopilot == 3
    cmd(veh, gcs, mio.MAV_CMD_DO_SET_MODE, 1, mio.AP_COPTER_GUIDED)  # no stream needed
    assert veh.mode_name == "GUIDED" and wire.of("HEARTBEAT") and veh.custom_mode == 4
    cmd(veh, gcs, mio.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # ArduCopter ignores guided velocity on the ground: it has to take off first
    run_for(veh, clock, 1.0, each=lambda: veh.handle(vel_sp(gcs, 1.0, 0.0, -1.0)))
    assert np.all(veh.pos_ned == 0.0) and veh.on_ground and veh.armed
    assert "GUIDED velocity ignored on the ground (take off first)" in [e for _, e in veh.events]
    cmd(veh, gcs, mio.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
    run_for(veh, clock, 4.0)
    assert abs(veh.pos_ned[2] + 3.0) < 0.15
    veh.handle(vel_sp(gcs, 0.0, 2.0, 0.0))
    run_for(veh, clock, 2.0)
    assert abs(veh.vel_ned[1] - 2.0) < 0.05  # still following: timeout is 3 s
    run_for(veh, clock, 1.2)
    assert np.linalg.norm(veh.vel_ned) < 0.3 and veh.mode_name == "GUIDED"


def test_pose_messages_at_their_own_rates_and_set_message_interval():
    wire, clock = Wire(), Clock()
    mav = mavlink.MAVLink(wire, srcSystem=1, srcComponent=1)
    veh = MockVehicle(
        mav, sysid=1, personality="ardupilot", clock=clock, message_hz={30: 2.0, 32: 1.0}
    )
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    run_for(veh, clock, 2.0)
    n_ds = len(wire.of("DISTANCE_SENSOR")) / DEFAULT_SPEC.n_rays
    assert 38 <= n_ds <= 42  # the rangefinder frame still at 20 Hz
    assert 3 <= len(wire.of("ATTITUDE")) <= 5 and 1 <= len(wire.of("LOCAL_POSITION_NED")) <= 3
    cmd(veh, gcs, mio.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50000)  # 20 Hz
    cmd(veh, gcs, mio.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1)  # off
    acks = [a for a in wire.of("COMMAND_ACK") if a.command == mio.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [a.result for a in acks] == [mio.MAV_RESULT_ACCEPTED] * 2
    wire.msgs.clear()
    run_for(veh, clock, 1.0)
    assert 19 <= len(wire.of("LOCAL_POSITION_NED")) <= 21 and not wire.of("ATTITUDE")
    cmd(veh, gcs, mio.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0)  # back to its default, 2 Hz
    wire.msgs.clear()
    run_for(veh, clock, 2.0)
    assert 3 <= len(wire.of("ATTITUDE")) <= 5
    assert veh.interval_requests == [(32, 50000.0), (30, -1.0), (30, 0.0)]
    # a vehicle without own rates acknowledges and keeps the pose in every sensor frame
    veh, wire, clock, gcs = make("px4")
    cmd(veh, gcs, mio.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 1e6)
    assert wire.of("COMMAND_ACK")[-1].result == mio.MAV_RESULT_ACCEPTED
    wire.msgs.clear()
    run_for(veh, clock, 1.0)
    assert len(wire.of("ATTITUDE")) == len(wire.of("DISTANCE_SENSOR")) / DEFAULT_SPEC.n_rays >= 19


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_process_over_udp():
    port = _free_port()
    gcs = mio.connect(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "mock-autopilot",
            "--link",
            f"udpout:127.0.0.1:{port}",
            "--sysid",
            "3",
            "--duration",
            "30",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:

        def recv(t: str, timeout: float = 5.0, cond=lambda m: True):
            t_end = time.monotonic() + timeout
            while time.monotonic() < t_end:
                mio.wait_readable([gcs], 0.05)
                for m in mio.drain(gcs):
                    if m.get_type() == t and cond(m):
                        return m
            return None

        hb = recv("HEARTBEAT")
        assert hb is not None and hb.get_srcSystem() == 3 and hb.autopilot == 12
        gcs.mav.command_long_send(3, 1, mio.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = recv("COMMAND_ACK")
        assert ack.command == 400 and ack.result == 0 and ack.target_system == 255
        assert recv("HEARTBEAT", cond=lambda m: m.base_mode & 128) is not None

        def stream(n: int, ve: float, vd: float) -> None:
            # keep draining: the mock's telemetry would otherwise overflow the socket buffer
            for _ in range(n):
                gcs.mav.set_position_target_local_ned_send(
                    0, 3, 1, 1, mio.TYPE_MASK_VEL_YAW, 0, 0, 0, 0, ve, vd, 0, 0, 0, 0, 0
                )
                t_next = time.monotonic() + 0.05
                while time.monotonic() < t_next:
                    for _m in mio.drain(gcs):
                        pass
                    time.sleep(0.005)

        stream(25, 0.0, -1.0)  # > 1 s of setpoints before OFFBOARD
        gcs.mav.command_long_send(3, 1, mio.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        assert recv("COMMAND_ACK", cond=lambda m: m.command == 176).result == 0
        stream(30, 2.0, -1.0)
        lp = recv("LOCAL_POSITION_NED", cond=lambda m: m.y > 1.5)
        assert (
            lp is not None and lp.y > 1.5 and lp.z < -1.0 and abs(lp.vy - 2.0) < 0.2
        )  # east and up, as commanded
    finally:
        proc.terminate()
        proc.wait(timeout=5)
        gcs.close()


def test_command_retransmission_is_acked_not_rerun():
    veh, wire, clock, gcs = make()
    arm = [1.0] + [0.0] * 6
    for conf in (0, 1, 2):
        veh.handle(
            packed(gcs, gcs.command_long_encode(1, 1, mio.MAV_CMD_COMPONENT_ARM_DISARM, conf, *arm))
        )
    acks = wire.of("COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(400, 0)] * 3
    assert veh.commands_executed == 1 and veh.command_retransmissions == 2
    assert [e for _, e in veh.events].count("ARMED") == 1
    # a rejected command is evaluated afresh on its retransmission: OFFBOARD once setpoints stream
    off = [1.0, float(mio.PX4_MAIN_OFFBOARD)] + [0.0] * 5
    veh.handle(packed(gcs, gcs.command_long_encode(1, 1, mio.MAV_CMD_DO_SET_MODE, 0, *off)))
    assert wire.of("COMMAND_ACK")[-1].result == mio.MAV_RESULT_TEMPORARILY_REJECTED
    run_for(veh, clock, 1.1, each=lambda: veh.handle(vel_sp(gcs, 0, 0, 0)))
    veh.handle(packed(gcs, gcs.command_long_encode(1, 1, mio.MAV_CMD_DO_SET_MODE, 1, *off)))
    assert wire.of("COMMAND_ACK")[-1].result == 0 and veh.mode_name == "OFFBOARD"
    # a new command (confirmation 0) always runs; REQUEST_MESSAGE retransmissions resend the message
    req = [148.0] + [0.0] * 6
    for conf in (0, 1):
        veh.handle(
            packed(gcs, gcs.command_long_encode(1, 1, mio.MAV_CMD_REQUEST_MESSAGE, conf, *req))
        )
    assert len(wire.of("AUTOPILOT_VERSION")) == 2


def test_setpoint_timeouts_are_the_autopilots_defaults():
    # PX4 COM_OF_LOSS_T 1 s, ArduCopter GUID_TIMEOUT 3 s, here and in HIL
    from hil.bridge import BridgeConfig
    from hil.launcher import HilConfig
    from hil.mock_autopilot import OFFBOARD_TIMEOUT_S

    assert OFFBOARD_TIMEOUT_S == {"px4": 1.0, "ardupilot": 3.0}
    assert (
        make("px4")[0].offboard_timeout_s == 1.0 and make("ardupilot")[0].offboard_timeout_s == 3.0
    )
    assert HilConfig(model="memplan").offboard_timeout_s is None
    assert BridgeConfig.__dataclass_fields__["offboard_timeout_s"].default is None


def test_brake_and_loiter_hold_position_on_ardupilot():
    veh, wire, clock, gcs = make("ardupilot")
    cmd(veh, gcs, mio.MAV_CMD_DO_SET_MODE, 1, mio.AP_COPTER_GUIDED)
    cmd(veh, gcs, mio.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    cmd(veh, gcs, mio.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
    run_for(veh, clock, 4.0)
    run_for(veh, clock, 1.0, each=lambda: veh.handle(vel_sp(gcs, 4.0, 0.0, 0.0)))
    cmd(veh, gcs, mio.MAV_CMD_DO_SET_MODE, 1 | 128, mio.AP_COPTER_BRAKE)
    assert wire.of("COMMAND_ACK")[-1].result == 0 and veh.mode_name == "BRAKE"
    p0 = veh.pos_ned.copy()
    run_for(veh, clock, 3.0, each=lambda: veh.handle(vel_sp(gcs, 4.0, 0.0, 0.0)))  # ignored now
    assert np.linalg.norm(veh.vel_ned) < 0.05 and np.linalg.norm(veh.pos_ned - p0) < 0.5
