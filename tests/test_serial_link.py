"""The runtime over a serial port, as on a companion computer wired to the autopilot's TELEM2.

Two pseudo-terminals joined by a relay thread make a null-modem cable: the mock autopilot
opens one end and the ``mardpg fly`` subprocess the other, both through pyserial (the same
code path as ``/dev/ttyAMA0,921600`` on a Raspberry Pi).
"""

from __future__ import annotations

import logging
import os
import pty
import select
import threading
import time
import tty

import numpy as np
import pytest
from test_deploy_runtime import Fly, wait_until

from deploy import mavlink_io as mio
from hil.mock_autopilot import MockThread

pytest.importorskip("serial")


class NullModem:
    """Two ptys whose master ends a thread joins: bytes written to one slave come out of the
    other."""

    def __init__(self) -> None:
        self.ma, self.sa = pty.openpty()
        self.mb, self.sb = pty.openpty()
        for fd in (self.sa, self.sb):
            tty.setraw(fd)  # keep the slaves open: a master reads EIO once no slave is open
        self.path_a, self.path_b = os.ttyname(self.sa), os.ttyname(self.sb)
        self.bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        peer = {self.ma: self.mb, self.mb: self.ma}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                os.write(peer[fd], data)
                self.bytes += len(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.ma, self.mb, self.sa, self.sb):
            os.close(fd)


def test_parse_serial_forms_and_errors():
    assert mio.parse_serial("/dev/ttyAMA0") == ("/dev/ttyAMA0", mio.DEFAULT_SERIAL_BAUD)
    assert mio.parse_serial("/dev/ttyAMA0,57600") == ("/dev/ttyAMA0", 57600)
    assert mio.parse_serial("serial:/dev/ttyUSB0:115200") == ("/dev/ttyUSB0", 115200)
    assert mio.parse_serial("serial:/dev/ttyUSB0") == ("/dev/ttyUSB0", 921600)
    assert mio.parse_serial("udpin:0.0.0.0:14540") is None
    with pytest.raises(ValueError, match=r"baud rate must be a positive integer, got 'fast'"):
        mio.parse_serial("/dev/ttyAMA0,fast")
    with pytest.raises(ValueError, match="serial device must be a path"):
        mio.parse_serial("serial:ttyUSB0:921600")
    with pytest.raises(ValueError, match=r"cannot open connection '/dev/ttyNOPE9,921600'"):
        mio.connect("/dev/ttyNOPE9,921600", source_system=1, source_component=191)
    with pytest.raises(ValueError, match="not a pymavlink URL .* or a serial port such as"):
        mio.connect("localhost", source_system=1, source_component=191)


def test_link_budget_needs_more_than_57600_baud():
    # 25 DISTANCE_SENSOR frames (51 bytes each at full length) at 10 Hz, ATTITUDE and
    # LOCAL_POSITION_NED (40 bytes each) at 20 Hz, HEARTBEAT at 1 Hz; 8N1 carries baud/10 bytes/s
    need = mio.serial_budget(25, 10.0)
    assert need == 10 * (25 * 51 + 2 * (40 + 40)) + 21
    assert 57600 / 10 < 115200 / 10 < need < 921600 / 10
    assert mio.serial_budget(25, 10.0, signed=True) == need + 13 * (29 * 10 + 1)


def test_runtime_warns_of_a_slow_serial_link(models, caplog):
    from deploy.runtime import FlyConfig, Runtime

    modem = NullModem()
    try:
        cfg = FlyConfig(
            connect=f"{modem.path_b},57600",
            model=str(models["greedy"]),
            goal_ned_m=(10.0, 0.0, -2.0),
            log_dir=None,
        )
        with caplog.at_level(logging.WARNING):
            rt = Runtime(cfg)
        rt.conn.close()
        assert (
            "serial link at 57600 baud carries 5760 B/s; 25 rays at 10 Hz need 14371 B/s"
            in caplog.text
        )
        caplog.clear()
        cfg.connect = modem.path_b  # default 921600: enough
        with caplog.at_level(logging.WARNING):
            rt = Runtime(cfg)
        rt.conn.close()
        assert "serial link" not in caplog.text
    finally:
        modem.close()


def test_flies_to_goal_over_a_serial_port(models, tmp_path):
    modem = NullModem()
    goal = np.array([12.0, -4.0, -3.0])
    try:
        with MockThread(f"{modem.path_a},921600") as mock:
            fly = Fly(tmp_path, 0, models["greedy"], "12,-4,-3", connect=f"{modem.path_b},921600")
            try:
                veh = mock.vehicle
                assert wait_until(lambda: np.linalg.norm(veh.pos_ned - goal) < 2.3, 30.0), (
                    fly.output
                )
                time.sleep(0.5)
                assert fly.proc.poll() is None, fly.output
                assert veh.armed and veh.mode_name == "OFFBOARD"
                # every ray arrived over the wire: the policy flew on readings, not a HOLD
                pol = [sp for sp in mock.setpoints if sp[1] == mio.TYPE_MASK_VEL_YAW]
                assert len(pol) >= 10
            finally:
                fly.stop()
    finally:
        modem.close()
    s = fly.summary()
    states = [tr["to"] for tr in s["transitions"]]
    # on a loaded machine the in-process mock can send its messages late: the runtime then
    # holds on the stale input and goes on when it is fresh again; a hold for any other reason
    # fails
    holds = [tr["reason"] for tr in s["transitions"] if tr["to"] == "HOLD"]
    assert all("stale" in r for r in holds), s["transitions"]
    flown = [x for x in states if x != "HOLD"]
    assert flown[:5] == ["PREFLIGHT", "SET_MODE", "ARMING", "CLIMB", "POLICY"], s["transitions"]
    assert "ARRIVED" in flown, s["transitions"]
    assert s["counts"]["received"] > 25 * 10
    assert modem.bytes > 25 * 30 * 10  # at least a second of rangefinder frames went through
    assert "serial link" not in fly.output
