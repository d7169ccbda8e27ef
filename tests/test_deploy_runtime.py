"""The onboard runtime (``mardpg fly`` subprocess) against the mock autopilot over real UDP sockets.

The mock runs in this process (``hil.mock_autopilot.MockThread``) so faults can be
injected into its outgoing telemetry; the runtime is a separate process.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from procs import default_sigint  # noqa: E402

from deploy import mavlink_io as mio  # noqa: E402
from hil.mock_autopilot import MockThread  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC, Spec  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SPEED = DEFAULT_SPEC.speed_m_s


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout_s: float, poll_s: float = 0.01):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    return pred()


class Fly:
    """A ``mardpg fly`` subprocess and its log files."""

    def __init__(
        self, tmp: Path, port: int, model: Path, goal: str, *extra: str, connect: str | None = None
    ):
        self.log_dir = tmp / "flight"
        self.stderr_path = tmp / f"fly_{port}.stderr"
        cmd = [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "fly",
            "--connect",
            connect or f"udpin:127.0.0.1:{port}",
            "--model",
            str(model),
            "--goal",
            goal,
            "--start-alt",
            "2",
            "--climb-speed",
            "3",
            "--log-dir",
            str(self.log_dir),
            "--log-name",
            "f",
            "--duration",
            "90",
            "--setup-timeout",
            "15",
            *extra,
        ]
        self._err = open(self.stderr_path, "w")  # noqa: SIM115
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            stdout=self._err,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=default_sigint,
        )

    @property
    def output(self) -> str:
        return self.stderr_path.read_text()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._err.close()

    def summary(self) -> dict:
        return json.loads((self.log_dir / "f.json").read_text())


def _speed(sp) -> float:
    return float(np.linalg.norm(sp[2]))


def flying(mock: MockThread, n: int = 3) -> bool:
    sps = mock.setpoints[-n:]
    return len(sps) == n and all(
        sp[1] == mio.TYPE_MASK_VEL_YAW and abs(_speed(sp) - SPEED) < 1e-3 for sp in sps
    )


def first_hold_after(mock: MockThread, t0: float):
    """The first hold setpoint since ``t0``: a position hold (position + yaw), not zero velocity."""
    for sp in list(mock.setpoints):
        if sp[0] >= t0 and sp[1] == mio.TYPE_MASK_POS_YAW:
            return sp
    return None


def first_flying_after(mock: MockThread, t0: float):
    for sp in list(mock.setpoints):
        if sp[0] >= t0 and sp[1] == mio.TYPE_MASK_VEL_YAW and abs(_speed(sp) - SPEED) < 1e-3:
            return sp
    return None


# --------------------------------------------------------------------------- straight flight
def test_flies_straight_to_goal_and_holds(models, tmp_path):
    port = free_udp_port()
    goal = np.array([14.0, 5.0, -3.0])
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        fly = Fly(tmp_path, port, models["greedy"], "14,5,-3")
        try:
            veh = mock.vehicle
            assert wait_until(lambda: np.linalg.norm(veh.pos_ned - goal) < 2.3, 25.0), fly.output
            t_arr = time.monotonic()
            time.sleep(1.5)
            assert fly.proc.poll() is None, fly.output
            # holding at arrival: position setpoints, vehicle still, close to the goal
            late = [sp for sp in mock.setpoints if sp[0] > t_arr + 0.5]
            assert late and all(sp[1] == mio.TYPE_MASK_POS_YAW for sp in late)
            assert np.linalg.norm(veh.vel_ned) < 0.2
            assert np.linalg.norm(veh.pos_ned - goal) < 2.3
            assert veh.armed and veh.mode_name == "OFFBOARD"
            events = [e for _, e in veh.events]
            # PX4 order: setpoints stream first, then OFFBOARD, then arm
            assert events.index("mode OFFBOARD") < events.index("ARMED")
            first_sp = mock.setpoints[0][0]
            t_offboard = next(t for t, e in veh.events if e == "mode OFFBOARD") + veh.t0
            assert t_offboard - first_sp >= 1.0
            # no gap in the setpoint stream while offboard (10 Hz)
            ts = np.array([sp[0] for sp in mock.setpoints])
            assert np.diff(ts).max() < 0.3
            # policy setpoints: full speed, pointing at the goal from where the climb ended
            pol = [sp for sp in mock.setpoints if abs(_speed(sp) - SPEED) < 1e-3]
            assert len(pol) >= 10
            v = np.array([sp[2] for sp in pol[3:-1]])
            want = (goal - np.array([0.0, 0.0, -2.0])) / np.linalg.norm(
                goal - np.array([0.0, 0.0, -2.0])
            )
            cosang = (v / SPEED) @ want
            assert cosang.min() > 0.95
            yaw = np.array([sp[3] for sp in pol[3:-1]])
            assert np.allclose(np.cos(yaw), v[:, 0] / np.hypot(v[:, 0], v[:, 1]), atol=1e-3)
        finally:
            fly.stop()
    s = fly.summary()
    states = [tr["to"] for tr in s["transitions"]]
    assert states[:6] == ["PREFLIGHT", "SET_MODE", "ARMING", "CLIMB", "POLICY", "ARRIVED"], states
    # a timing figure (measured by `mardpg bench deploy`); a loaded test machine may slip a few
    assert 0 <= s["counts"]["missed_periods"] <= 5
    rows = (fly.log_dir / "f.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,state,reason") and len(rows) > 30
    assert "state CLIMB -> POLICY" in fly.output and "state POLICY -> ARRIVED" in fly.output


def test_asks_a_slow_autopilot_for_its_pose_at_twice_the_decision_rate(models, tmp_path):
    # ArduPilot-like per-port defaults: ATTITUDE 2 Hz, LOCAL_POSITION_NED 1 Hz. At those rates the
    # pose is always older than 3 periods (0.3 s), so the runtime could never leave WAIT_LINK;
    # it asks for 20 Hz with MAV_CMD_SET_MESSAGE_INTERVAL and flies
    port = free_udp_port()
    goal = np.array([10.0, 3.0, -3.0])
    with MockThread(
        f"udpout:127.0.0.1:{port}", ardupilot=True, message_hz={30: 2.0, 32: 1.0}
    ) as mock:
        fly = Fly(tmp_path, port, models["greedy"], "10,3,-3")
        try:
            veh = mock.vehicle
            assert wait_until(lambda: np.linalg.norm(veh.pos_ned - goal) < 2.3, 25.0), fly.output
            assert veh.mode_name == "GUIDED"
        finally:
            fly.stop()
    assert veh.interval_requests[:2] == [(30, 50000.0), (32, 50000.0)]
    assert veh.msg_period_s == {30: 0.05, 32: 0.05}
    states = [tr["to"] for tr in fly.summary()["transitions"]]
    assert "POLICY" in states and "FAILED" not in states, states


# --------------------------------------------------------------------------- faults
class Faults:
    def __init__(self):
        self.clear()

    def clear(self):
        self.drop_ids: set[int] = set()
        self.range_cm: dict[int, int] = {}
        self.yaw = None
        self.pos_x = None
        self.drop_heartbeat = False

    def hook(self, msg):
        t = msg.get_type()
        if t == "DISTANCE_SENSOR":
            if msg.id in self.drop_ids:
                return None
            if msg.id in self.range_cm:  # a return at this distance (a good reading)
                msg.current_distance = self.range_cm[msg.id]
                msg.signal_quality = 100
        elif t == "ATTITUDE" and self.yaw is not None:
            msg.yaw = self.yaw
        elif t == "LOCAL_POSITION_NED" and self.pos_x is not None:
            msg.x = self.pos_x
        elif t == "HEARTBEAT" and self.drop_heartbeat:
            return None
        return msg


@pytest.fixture(scope="module")
def flight(models, tmp_path_factory):
    """A runtime flying the NaN-trigger goal seeker towards a far goal, with fault injection."""
    tmp = tmp_path_factory.mktemp("faults")
    port = free_udp_port()
    faults = Faults()
    mock = MockThread(f"udpout:127.0.0.1:{port}")
    mock.vehicle.outgoing_hook = faults.hook
    mock.start()
    fly = Fly(tmp, port, models["nan"], "2000,0,-2", "--reengage")
    try:
        assert wait_until(lambda: flying(mock), 20.0), fly.output
        yield mock, fly, faults, port
    finally:
        fly.stop()
        mock.stop()


def assert_no_hold_since(mock, fly, t0: float, out0: int) -> None:
    """No hold since ``t0`` except for sensor staleness (a CPU-starved CI box may really delay
    data)."""
    holds = [ln for ln in fly.output[out0:].splitlines() if "-> HOLD" in ln or "-> LINK_LOST" in ln]
    assert all("stale" in ln for ln in holds), holds
    if not holds:
        assert first_hold_after(mock, t0) is None
    assert wait_until(lambda: flying(mock), 3.0) and fly.proc.poll() is None


def _cycle(flight, inject, reason: str, hold_within_s: float, min_hold_s: float = 0.0):
    mock, fly, faults, _ = flight
    assert wait_until(lambda: flying(mock), 5.0), "runtime not flying before the fault"
    t0 = time.monotonic()
    inject(faults)
    hold = wait_until(lambda: first_hold_after(mock, t0), hold_within_s + 2.0)
    assert hold is not None, fly.output[-2000:]
    assert min_hold_s <= hold[0] - t0 <= hold_within_s, hold[0] - t0
    time.sleep(0.5)  # fault persists: nothing but hold, at the one position where it began
    during = [sp for sp in mock.setpoints if hold[0] <= sp[0]]
    assert during and all(sp[1] == mio.TYPE_MASK_POS_YAW for sp in during)
    assert all(sp[4] == during[0][4] for sp in during)
    assert (
        np.linalg.norm(np.array(during[0][4]) - mock.vehicle.pos_ned) < 1.5 * SPEED * PERIOD + 0.5
    )
    t1 = time.monotonic()
    faults.clear()
    back = wait_until(lambda: first_flying_after(mock, t1), 3.0)
    assert back is not None, fly.output[-2000:]
    assert fly.proc.poll() is None
    assert reason in fly.output, fly.output[-2000:]
    return hold[0] - t0


PERIOD = DEFAULT_SPEC.step_dt_s
SLACK = 0.2  # mock stream phase (50 ms) + scheduling on a loaded CI machine


def test_stale_sensor_holds(flight):
    dt = _cycle(
        flight,
        lambda f: f.drop_ids.add(7),
        "DISTANCE_SENSOR id 7 stale",
        3 * PERIOD + PERIOD + SLACK,
    )
    assert dt >= 3 * PERIOD - 0.06


def test_nan_attitude_holds(flight):
    _cycle(
        flight, lambda f: setattr(f, "yaw", math.nan), "ATTITUDE yaw is not finite", PERIOD + SLACK
    )


def test_inf_position_holds(flight):
    _cycle(
        flight,
        lambda f: setattr(f, "pos_x", math.inf),
        "LOCAL_POSITION_NED position is not finite",
        PERIOD + SLACK,
    )


def test_unknown_reading_holds(flight):
    _cycle(
        flight,
        lambda f: f.range_cm.update({4: 65535}),
        "DISTANCE_SENSOR id 4 reading is unknown (65535)",
        PERIOD + SLACK,
    )


def test_no_return_reading_flies_on(flight):
    # above max_distance = nothing within range (the mock already sends free rays so; here
    # one ray reads 15 m): no hold (fed as 15 m it would fail the spec range check)
    mock, fly, faults, _ = flight
    assert wait_until(lambda: flying(mock), 5.0)
    t0, out0 = time.monotonic(), len(fly.output)
    faults.range_cm.update({4: 1500})
    try:
        time.sleep(1.0)
    finally:
        faults.clear()
    assert_no_hold_since(mock, fly, t0, out0)


def test_nan_policy_output_holds(flight):
    # a valid 2 m reading on the centre ray makes the crafted model output NaN
    _cycle(flight, lambda f: f.range_cm.update({12: 200}), "is not a finite action", PERIOD + SLACK)


def test_heartbeat_loss_holds(flight):
    dt = _cycle(
        flight, lambda f: setattr(f, "drop_heartbeat", True), "link lost", 3.0 + PERIOD + SLACK, 1.9
    )
    assert dt >= 1.9


def test_foreign_sysid_ignored(flight):
    mock, fly, _, port = flight
    assert wait_until(lambda: flying(mock), 5.0)
    other = mio.connect(f"udpout:127.0.0.1:{port}", source_system=42, source_component=1)
    t0, out0 = time.monotonic(), len(fly.output)
    try:
        q = [1.0, 0.0, 0.0, 0.0]
        while time.monotonic() - t0 < 1.0:
            other.mav.heartbeat_send(2, 12, 0, 0, 3)
            other.mav.attitude_send(0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0)
            other.mav.local_position_ned_send(0, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0)
            other.mav.distance_sensor_send(0, 0, 1000, 2000, 0, 3, 100, 255, 0.0, 0.0, q, 0)
            time.sleep(0.02)
        time.sleep(0.2)
    finally:
        other.close()
    assert_no_hold_since(mock, fly, t0, out0)


def test_random_bytes_ignored(flight):
    mock, fly, _, port = flight
    assert wait_until(lambda: flying(mock), 5.0)
    rng = np.random.default_rng(0)
    t0, out0 = time.monotonic(), len(fly.output)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(300):
            n = int(rng.integers(1, 280))
            data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            if i % 3 == 0:
                data = b"\xfd" + data  # looks like the start of a MAVLink 2 frame
            s.sendto(data, ("127.0.0.1", port))
            time.sleep(0.004)
    time.sleep(0.3)
    assert_no_hold_since(mock, fly, t0, out0)


# --------------------------------------------------------------------------- layout, signing
def test_mismatching_sensor_layout_refused(models, tmp_path):
    port = free_udp_port()
    other = Spec(ray_yaw_deg=(-80.0, -40.0, 0.0, 40.0, 80.0))
    with MockThread(f"udpout:127.0.0.1:{port}", spec=other):
        fly = Fly(tmp_path, port, models["greedy"], "10,0,-2")
        try:
            code = fly.proc.wait(timeout=20)
        finally:
            fly.stop()
    assert code == 2
    out = fly.output
    assert "sensor layout mismatch" in out and "DISTANCE_SENSOR id" in out
    assert "ARMING" not in out


def test_signing_rejects_unsigned(models, tmp_path):
    key = bytes(range(32))
    key_file = tmp_path / "key.hex"
    key_file.write_text(key.hex())
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}", signing_key=key) as mock:
        fly = Fly(tmp_path, port, models["greedy"], "2000,0,-2", "--signing-key", str(key_file))
        try:
            assert wait_until(lambda: flying(mock), 20.0), fly.output  # signed traffic both ways
            veh = mock.vehicle
            # an unsigned setpoint straight to the mock is rejected
            gcs_unsigned = mio.connect(
                f"udpout:127.0.0.1:{mock.local_port}", source_system=1, source_component=191
            )
            gcs_signed = mio.connect(
                f"udpout:127.0.0.1:{mock.local_port}",
                source_system=1,
                source_component=190,
                signing_key=key,
            )
            try:
                n0 = veh.setpoints_received
                for _ in range(5):
                    gcs_unsigned.mav.set_position_target_local_ned_send(
                        0, 1, 1, 1, mio.TYPE_MASK_VEL_YAW, 0, 0, 0, 0.0, 1.234, 0.0, 0, 0, 0, 0.0, 0
                    )
                    time.sleep(0.02)
                time.sleep(0.2)
                assert all(abs(sp[2][1] - 1.234) > 1e-3 for sp in mock.setpoints)
                gcs_signed.mav.set_position_target_local_ned_send(
                    0, 1, 1, 1, mio.TYPE_MASK_VEL_YAW, 0, 0, 0, 0.0, 1.234, 0.0, 0, 0, 0, 0.0, 0
                )
                assert wait_until(
                    lambda: any(abs(sp[2][1] - 1.234) < 1e-3 for sp in mock.setpoints), 2.0
                )
                assert veh.setpoints_received > n0
                # unsigned NaN attitude straight to the runtime is rejected too: it keeps flying
                t0 = time.monotonic()
                rogue = mio.connect(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
                for _ in range(20):
                    rogue.mav.attitude_send(0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0)
                    time.sleep(0.02)
                rogue.close()
                time.sleep(0.2)
                assert first_hold_after(mock, t0) is None and flying(mock)
            finally:
                gcs_unsigned.close()
                gcs_signed.close()
        finally:
            fly.stop()


# ----------------------------------------------------------------------- mode changes, lossy links
def test_pilot_mode_change_stands_by(flight):
    """A mode change while the link is sound is a pilot's: STANDBY, no OFFBOARD request, until
    handed back."""
    mock, fly, _, _ = flight
    assert wait_until(lambda: flying(mock), 5.0)
    time.sleep(1.5)  # a HEARTBEAT has confirmed OFFBOARD on a sound link
    veh = mock.vehicle
    out0, t0 = len(fly.output), time.monotonic()
    veh.hold_pos_ned = veh.pos_ned.copy()
    veh._set_mode(mio.px4_custom_mode(mio.PX4_MAIN_POSCTL), 0)  # the pilot's RC switch
    assert wait_until(lambda: "-> STANDBY" in fly.output[out0:], 3.0), fly.output[out0:]
    time.sleep(2.0)
    assert veh.mode_name != "OFFBOARD" and "REENGAGE" not in fly.output[out0:]
    assert not [r for r in mock.received if r[0] >= t0 and r[1] == "COMMAND_LONG"]
    assert mock.setpoints[-1][0] > time.monotonic() - 0.5  # hold setpoints keep streaming
    veh._set_mode(mio.PX4_OFFBOARD, 0)  # the pilot hands control back
    assert wait_until(lambda: flying(mock), 5.0), fly.output[out0:]


def test_px4_outage_failsafe_reengages_and_arrives(models, tmp_path):
    """2 s link outage: PX4 leaves OFFBOARD (setpoint loss); the runtime re-streams, asks again,
    arrives."""
    port = free_udp_port()
    goal = np.array([20.0, 0.0, -2.0])
    outage = {"on": False}
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        veh = mock.vehicle
        inner = veh.handle
        veh.handle = lambda msg: None if outage["on"] else inner(msg)  # uplink lost
        veh.outgoing_hook = lambda msg: None if outage["on"] else msg  # downlink lost
        fly = Fly(tmp_path, port, models["greedy"], "20,0,-2", "--reengage")
        try:
            assert wait_until(lambda: flying(mock), 20.0), fly.output
            time.sleep(0.5)
            t_out = veh.now_s()
            outage["on"] = True
            time.sleep(2.0)
            outage["on"] = False
            t_back = time.monotonic()
            assert wait_until(lambda: np.linalg.norm(veh.pos_ned - goal) < 2.3, 20.0), fly.output
            time.sleep(0.3)
        finally:
            fly.stop()
    ev = veh.events
    lost = [t for t, e in ev if e.startswith("POSCTL (offboard setpoints lost") and t > t_out]
    assert lost and lost[0] < t_out + 1.5, ev
    back = [t for t, e in ev if e == "mode OFFBOARD" and t > lost[0]]
    assert back, ev
    first_sp = next(sp[0] for sp in mock.setpoints if sp[0] >= t_back)
    assert back[0] + veh.t0 - first_sp >= 1.0  # setpoints streamed >= 1 s before OFFBOARD again
    s = fly.summary()
    states = [tr["to"] for tr in s["transitions"]]
    assert s["final_state"] == "ARRIVED" and "REENGAGE" in states and "STANDBY" not in states
    assert "OFFBOARD re-engaged" in fly.output


def test_setup_survives_lost_commands_and_acks(models, tmp_path):
    """Every first COMMAND_LONG and every first COMMAND_ACK lost: retries (confirmation 1, 2) arm
    and fly."""
    port = free_udp_port()
    confirmations: list[tuple[int, int]] = []
    acked: set[int] = set()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        veh = mock.vehicle
        inner = veh.handle

        def uplink(msg):
            if msg.get_type() == "COMMAND_LONG":
                confirmations.append((msg.command, msg.confirmation))
                if msg.confirmation == 0:
                    return None
            return inner(msg)

        def downlink(msg):
            if msg.get_type() == "COMMAND_ACK" and msg.command not in acked:
                acked.add(msg.command)
                return None
            return msg

        veh.handle = uplink
        veh.outgoing_hook = downlink
        fly = Fly(tmp_path, port, models["greedy"], "2000,0,-2")
        try:
            assert wait_until(lambda: flying(mock), 20.0), fly.output
        finally:
            fly.stop()
    for c in (mio.MAV_CMD_DO_SET_MODE, mio.MAV_CMD_COMPONENT_ARM_DISARM):
        assert [k for cmd, k in confirmations if cmd == c][:3] == [0, 1, 2], confirmations
    assert [e for _, e in veh.events].count("ARMED") == 1
    assert veh.command_retransmissions >= 2  # the retry after a lost ACK is answered, not re-run


def test_dead_rangefinder_hold_then_pilot_is_not_fought(flight):
    """--reengage is on, but a hold for one dead rangefinder is no link gap: a pilot's mode change
    then is a pilot's (STANDBY), never answered by a request for OFFBOARD."""
    mock, fly, faults, _ = flight
    assert wait_until(lambda: flying(mock), 5.0)
    time.sleep(1.2)  # a HEARTBEAT confirms OFFBOARD after whatever the earlier tests did
    veh = mock.vehicle
    t0 = time.monotonic()
    faults.drop_ids.add(7)
    try:
        assert wait_until(lambda: first_hold_after(mock, t0), 2.0), fly.output[-2000:]
        out0 = len(fly.output)
        veh.hold_pos_ned = veh.pos_ned.copy()
        veh._set_mode(mio.PX4_POSCTL, 0)  # the pilot takes over during the hold
        assert wait_until(lambda: "-> STANDBY" in fly.output[out0:], 3.0), fly.output[out0:]
        time.sleep(2.0)
        assert "REENGAGE" not in fly.output[out0:] and veh.mode_name == "POSCTL"
        assert not [c for c in mock.commands if c[0] >= t0]
    finally:
        faults.clear()
    veh._set_mode(mio.PX4_OFFBOARD, 0)
    assert wait_until(lambda: flying(mock), 5.0), fly.output[-2000:]


# ------------------------------------------------------------------------ exits, references, fence
def _hold_commands(mock, t0: float, px4: bool = True):
    want = (mio.PX4_MAIN_AUTO, mio.PX4_SUB_LOITER) if px4 else (mio.AP_COPTER_BRAKE, 0)
    return [
        c
        for c in mock.commands
        if c[0] >= t0 and c[1] == mio.MAV_CMD_DO_SET_MODE and (c[2][1], c[2][2]) == want
    ]


@pytest.mark.parametrize("how", ["sigint", "sigterm", "duration"])
def test_exit_in_flight_commands_px4_hold_before_closing(models, tmp_path, how):
    port = free_udp_port()
    extra = ("--duration", "9") if how == "duration" else ()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        fly = Fly(tmp_path, port, models["greedy"], "2000,0,-2", *extra)
        try:
            assert wait_until(lambda: flying(mock), 20.0), fly.output
            t0 = time.monotonic()
            if how == "sigint":
                fly.proc.send_signal(signal.SIGINT)
            elif how == "sigterm":
                fly.proc.send_signal(signal.SIGTERM)
            code = fly.proc.wait(timeout=15)
            veh = mock.vehicle
            time.sleep(0.1)
            mode = veh.mode_name
        finally:
            fly.stop()
    assert code == (130 if how == "sigint" else 0), fly.output[-2000:]
    t_from = 0.0 if how == "duration" else t0
    holds = _hold_commands(mock, t_from)
    assert holds, (mock.commands[-3:], fly.output[-2000:])
    assert holds[0][2][0] == mio.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mio.MAV_MODE_FLAG_SAFETY_ARMED
    assert mode == "HOLD" and veh.armed  # PX4 Hold (AUTO.LOITER): holds where it is
    # the position hold streamed while the command went out, not the last velocity
    assert (
        mock.setpoints[-1][1] == mio.TYPE_MASK_POS_YAW
        and mock.setpoints[-1][0] >= holds[0][0] - 0.2
    )
    s = fly.summary()
    assert s["counts"]["exit_hold"] == 1 and s["final_state"] == "POLICY"
    assert [tr["to"] for tr in s["transitions"]][-1] == "EXIT_HOLD"


def test_exit_in_flight_commands_ardupilot_brake(models, tmp_path):
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}", ardupilot=True) as mock:
        fly = Fly(tmp_path, port, models["greedy"], "2000,0,-2")
        try:
            assert wait_until(lambda: flying(mock), 20.0), fly.output
            t0 = time.monotonic()
            fly.proc.send_signal(signal.SIGTERM)
            assert fly.proc.wait(timeout=15) == 0, fly.output[-2000:]
            time.sleep(0.1)
            veh = mock.vehicle
            assert veh.mode_name == "BRAKE" and veh.armed
        finally:
            fly.stop()
    assert _hold_commands(mock, t0, px4=False), mock.commands[-3:]


def test_no_exit_hold_when_not_flying(models, tmp_path):
    # a runtime that never armed leaves the autopilot's mode alone
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        fly = Fly(tmp_path, port, models["greedy"], "2000,0,-2", "--duration", "0.8")
        try:
            assert fly.proc.wait(timeout=15) == 0, fly.output
        finally:
            fly.stop()
    assert not _hold_commands(mock, 0.0) and "exit_hold" not in fly.summary()["counts"]


def test_start_altitude_is_above_home_not_the_ekf_origin(models, tmp_path):
    """Home 5 m above the EKF origin (LOCAL_POSITION_NED D = -5 on the ground): --start-alt 2 is D
    -7."""
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}", start_ned=(0.0, 0.0, -5.0)) as mock:
        veh = mock.vehicle
        assert np.allclose(veh.home_ned, [0.0, 0.0, -5.0])
        fly = Fly(tmp_path, port, models["greedy"], "2000,0,-7")
        try:
            assert wait_until(lambda: flying(mock), 20.0), fly.output
            d_at_policy = veh.pos_ned[2]
        finally:
            fly.stop()
    assert abs(d_at_policy + 7.0) < 0.4, d_at_policy
    assert any(
        c[1] == mio.MAV_CMD_REQUEST_MESSAGE and c[2][0] == mio.MSG_ID_HOME_POSITION
        for c in mock.commands
    )
    assert "at start altitude 2.0 m" in fly.output


def test_geofence_stops_any_policy(models, tmp_path):
    """The goal seeker (no planner, no shield) flies north at a fence 10 m ahead: the runtime
    commands Hold before the vehicle could cross it and stands by."""
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        veh = mock.vehicle
        fly = Fly(tmp_path, port, models["greedy"], "40,0,-2", "--fence=-20,-20,-10,10,20,0")
        try:
            assert wait_until(lambda: "geofence" in fly.output, 25.0), fly.output
            time.sleep(2.0)
            assert fly.proc.poll() is None
            n_max = veh.pos_ned[0]
            mode = veh.mode_name
        finally:
            fly.stop()
    assert mode == "HOLD" and veh.armed and 3.0 < n_max < 10.0, (mode, n_max)
    assert _hold_commands(mock, 0.0)
    assert "-> STANDBY: geofence: the vehicle would stop outside the fence" in fly.output


# --------------------------------------------------------------------------- real-time priority
def _fifo_permitted() -> bool:
    from deploy.flyargs import probe_rt_priority

    try:
        probe_rt_priority(1)
    except ValueError:
        return False
    return True


def test_rt_priority_flies_under_sched_fifo(models, tmp_path):
    """`--rt-priority 10`: the runtime process flies under SCHED_FIFO 10; where the system does
    not permit it, it refuses in one line before it connects."""
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        fly = Fly(tmp_path, port, models["greedy"], "40,0,-3", "--rt-priority", "10")
        try:
            if not _fifo_permitted():
                assert fly.proc.wait(timeout=20) == 2
                (line,) = fly.output.strip().splitlines()
                assert "--rt-priority 10: SCHED_FIFO is not permitted" in line
                return
            assert wait_until(lambda: flying(mock), 25.0), fly.output
            assert os.sched_getscheduler(fly.proc.pid) == os.SCHED_FIFO
            assert os.sched_getparam(fly.proc.pid).sched_priority == 10
        finally:
            fly.stop()
    assert "POLICY" in [tr["to"] for tr in fly.summary()["transitions"]]


def test_rt_priority_bad_values_are_one_line_errors(tmp_path, capsys, monkeypatch):
    from deploy.flyargs import apply_rt_priority
    from mardpg_nav.cli import main

    rc = main(
        [
            "fly",
            "--connect",
            "udpin:127.0.0.1:1",
            "--model",
            str(tmp_path / "a.onnx"),
            "--goal",
            "1,0,-3",
            "--rt-priority",
            "100",
        ]
    )
    assert rc == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--rt-priority must be 0 (off) or a SCHED_FIFO priority 1..99, got 100" in line

    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(ValueError, match=r"--rt-priority 5: SCHED_FIFO is not permitted here"):
        apply_rt_priority(5)
    apply_rt_priority(0)  # off: the scheduler is left alone
