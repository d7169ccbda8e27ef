"""A real MAVLink ground station (MAVSDK 4.x, C++ core) flies the mock autopilot process."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavsdk_arm_offboard_velocity_and_stop():
    port = _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "mock-autopilot",
            "--link",
            f"udpout:127.0.0.1:{port}",
            "--duration",
            "60",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = m.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not discover the mock autopilot"
        action, offboard, telem = Action(system), Offboard(system), Telemetry(system)
        action.arm()
        # PX4 takes OFFBOARD from a setpoint stream that has run > 1 s (the mock too): stream first
        for _ in range(24):
            offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, -1.0, 0.0))
            time.sleep(0.05)
        offboard.start()
        time.sleep(0.5)
        p0 = telem.position_velocity_ned().position
        time.sleep(2.0)
        pv = telem.position_velocity_ned()
        assert telem.armed()
        assert telem.flight_mode().name == "OFFBOARD"
        dn, de, dd = (
            pv.position.north_m - p0.north_m,
            pv.position.east_m - p0.east_m,
            pv.position.down_m - p0.down_m,
        )
        assert (
            3.0 < dn < 5.0 and -2.5 < de < -1.5 and -2.5 < dd < -1.5
        )  # north, west, up: as commanded
        assert abs(pv.velocity.north_m_s - 2.0) < 0.2
        offboard.stop()
        time.sleep(1.5)
        assert telem.flight_mode().name == "HOLD"
        pv = telem.position_velocity_ned()
        assert abs(pv.velocity.north_m_s) < 0.2 and abs(pv.velocity.down_m_s) < 0.2
    finally:
        proc.terminate()
        proc.wait(timeout=5)
        m.destroy()
