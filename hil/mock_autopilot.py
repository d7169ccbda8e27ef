"""A PX4-like (or ArduPilot-like) mock autopilot over MAVLink 2.

It behaves like PX4 SITL where a companion runtime or a ground station can tell:
HEARTBEAT at 1 Hz from component 1 (autopilot 12, quadrotor, base_mode with the
armed bit, PX4 custom_mode), COMMAND_LONG arm/disarm, DO_SET_MODE, takeoff/land,
REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION) and SET_MESSAGE_INTERVAL with
COMMAND_ACKs that echo the command and the requester's ids (SET_MESSAGE_INTERVAL sets the
ATTITUDE / LOCAL_POSITION_NED rates: ``message_hz`` gives them defaults of their own); SYS_STATUS,
EXTENDED_SYS_STATE, ATTITUDE, LOCAL_POSITION_NED and 25 DISTANCE_SENSOR streams
(ids 0–24, orientation 100 with the spec's ray quaternions, cm). OFFBOARD is
accepted only while setpoints stream; when they stop for 1 s it falls back to
hold. ``personality="ardupilot"``: autopilot 3, GUIDED = 4, setpoints time out
after 3 s (the vehicle stops and stays in GUIDED).

The seam for a HIL bridge is :class:`MockVehicle`: it owns no socket. Give it the
``mav`` object of a pymavlink connection (``conn.mav``), feed it inbound messages
with :meth:`MockVehicle.handle`, and call :meth:`MockVehicle.tick` (free-running) or
:meth:`MockVehicle.step_physics` + :meth:`MockVehicle.publish` (lock-step). Range
readings come from ``ranges_provider(vehicle) -> (25,) m`` (default: free space,
max range). A ray that reads the maximum range (nothing within range) goes out as real
autopilots send it: ``max_distance`` + 100 cm, ``signal_quality`` 1 on PX4 (an
out-of-bounds reading of a driver with no quality) and 0 (unknown) on ArduPilot (whose
drivers report max + 1 m); ``no_return_over_max=False`` sends ``max_distance`` instead.
:func:`serve` runs any number of vehicles on their links in one thread.

Motion: :mod:`mardpg_sim.vehicle` moves the vehicle toward the setpoint (its norm limited
to ``spec.speed_m_s``). ``response`` picks the vehicle: ``None`` / ``"ideal"`` is a
first-order lag ``tau_s`` on velocity and yaw with no limits (roll and pitch reported
level); ``"px4"``, ``"arducopter"`` (or any :class:`~mardpg_sim.vehicle.VehicleResponse`)
add acceleration, climb/descent and yaw-rate limits with their own lags, and ATTITUDE
then reports the tilt the acceleration needs. ATTITUDE yaw is always the vehicle's own
yaw, never the commanded one. The ground is at D = 0 (home). With the ideal response, pitch is
``pitch_rad``, which the vehicle's owner sets (the HIL bridge: the climb its ray fan is cast at;
0 otherwise).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from deploy import mavlink_io as mio
from mardpg_core.frames import ray_quaternions_frd
from mardpg_core.spec import DEFAULT_SPEC, Spec, wrap_angle
from mardpg_sim.vehicle import (
    ResponseParams,
    VehicleResponse,
    first_order,
    preset,
    response_step,
    tilt_rad,
)

log = logging.getLogger("mardpg.mock")

RangesProvider = Callable[["MockVehicle"], np.ndarray]
OutgoingHook = Callable[[object], object]

_ml = mio.mavlink
# SYS_STATUS: the sensors present, enabled and healthy (MAVSDK reads position health from them)
_SENSORS_OK = (
    _ml.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _ml.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _ml.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _ml.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _ml.MAV_SYS_STATUS_SENSOR_GPS
    | _ml.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _ml.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _ml.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _ml.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _ml.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _ml.MAV_SYS_STATUS_AHRS
)
# a repeated request sends the message again
_REQUESTS = (mio.MAV_CMD_REQUEST_MESSAGE, mio.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)
_RATE_MSGS = (mio.MSG_ID_ATTITUDE, mio.MSG_ID_LOCAL_POSITION_NED)
_FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in the air
# setpoint-loss timeouts, s: PX4 COM_OF_LOSS_T (default 1 s), ArduCopter GUID_TIMEOUT (default 3 s)
OFFBOARD_TIMEOUT_S = {"px4": 1.0, "ardupilot": 3.0}
# PX4 grants OFFBOARD only to a setpoint stream that has run for this long at > 2 Hz
OFFBOARD_STREAM_S = 1.0
# a gap longer than this (below 2 Hz) ends a setpoint stream
_STREAM_GAP_S = 0.5


class MockVehicle:
    """One simulated multicopter behind a MAVLink autopilot personality."""

    def __init__(
        self,
        mav,
        *,
        sysid: int = 1,
        personality: str = "px4",
        spec: Spec = DEFAULT_SPEC,
        stream_hz: float = 20.0,
        ranges_provider: RangesProvider | None = None,
        start_ned: Sequence[float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        tau_s: float = 0.05,
        offboard_timeout_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        no_return_over_max: bool = True,
        message_hz: dict[int, float] | None = None,
        response: VehicleResponse | str | None = None,
    ):
        if personality not in ("px4", "ardupilot"):
            raise ValueError(f"personality must be 'px4' or 'ardupilot', got {personality!r}")
        self.mav = mav
        self.sysid = sysid
        self.compid = mio.MAV_COMP_ID_AUTOPILOT1
        self.personality = personality
        self.px4 = personality == "px4"
        self.spec = spec
        self.stream_period_s = 1.0 / stream_hz
        # ATTITUDE (30) / LOCAL_POSITION_NED (32) at their own rate, as an autopilot's per-port
        # defaults (ArduPilot's SRn_ parameters); None: with the rangefinder frame at stream_hz.
        # MAV_CMD_SET_MESSAGE_INTERVAL then sets them (interval µs; 0 restores the default, -1 stops
        # it); without message_hz the request is acknowledged and the pose stays in the frame.
        bad = set(message_hz or {}) - set(_RATE_MSGS)
        if bad:
            raise ValueError(
                "message_hz: only ATTITUDE (30) and LOCAL_POSITION_NED (32) have own "
                f"rates, got {sorted(bad)}"
            )
        self._default_period = {
            m: (1.0 / hz if hz else math.inf) for m, hz in (message_hz or {}).items()
        }
        self.msg_period_s: dict[int, float | None] = {
            m: self._default_period.get(m) for m in _RATE_MSGS
        }
        self._next_msg = {m: 0.0 for m in _RATE_MSGS}
        self.interval_requests: list[tuple[int, float]] = []  # (message id, interval µs) accepted
        self.ranges_provider = ranges_provider or (
            lambda v: np.full(v.spec.n_rays, v.spec.range_max_m)
        )
        self.no_return_over_max = bool(no_return_over_max)
        self.outgoing_hook: OutgoingHook | None = None
        self.tau_s = tau_s
        if isinstance(response, str):
            response = None if response == "ideal" else preset(response)
        self.response = response if response is not None else first_order(tau_s)
        self._rp = ResponseParams(self.response)
        self._report_tilt = not self.response.is_ideal
        self.roll_rad = self.pitch_rad = 0.0
        self.offboard_timeout_s = offboard_timeout_s or OFFBOARD_TIMEOUT_S[personality]
        self.clock = clock
        self.t0 = clock()
        self.quats = ray_quaternions_frd(spec)
        # state
        self.pos_ned = np.asarray(start_ned, dtype=np.float64).copy()
        self.home_ned = self.pos_ned.copy()
        self.vel_ned = np.zeros(3)
        self.yaw_rad = float(yaw_rad)
        self.yaw_rate = 0.0
        self.pitch_rad = 0.0  # reported in ATTITUDE; set by the owner (the HIL bridge)
        self.armed = False
        self.custom_mode = mio.PX4_HOLD if self.px4 else mio.AP_COPTER_STABILIZE
        self.sp_vel_ned: np.ndarray | None = None
        self.sp_pos_ned: np.ndarray | None = None
        self.sp_yaw: float | None = None
        self.sp_yaw_rate: float | None = None
        self.last_setpoint_t = -math.inf
        self.stream_start_t = math.inf  # when the current unbroken setpoint stream began
        self.setpoints_received = 0
        self._ignored_on_ground = False
        self.last_setpoint = None
        self.hold_pos_ned = self.pos_ned.copy()
        self.takeoff_alt_m: float | None = None
        self.events: list[tuple[float, str]] = []
        self.commands_executed = 0
        self.command_retransmissions = 0
        self._last_cmd: dict[tuple[int, int, int], tuple[tuple, float]] = {}
        self._last_phys = None
        self._next_stream = 0.0
        self._next_hb = 0.0
        self._next_status = 0.0

    # ------------------------------------------------------------------ helpers
    def now_s(self) -> float:
        return self.clock() - self.t0

    def _boot_ms(self) -> int:
        return int(self.now_s() * 1000) & 0xFFFFFFFF

    def _event(self, text: str) -> None:
        self.events.append((self.now_s(), text))
        log.info("sys %d: %s", self.sysid, text)

    def _send(self, msg) -> None:
        if self.outgoing_hook is not None:
            msg = self.outgoing_hook(msg)
            if msg is None:
                return
        self.mav.send(msg)

    @property
    def in_offboard(self) -> bool:
        return self.custom_mode == (mio.PX4_OFFBOARD if self.px4 else mio.AP_COPTER_GUIDED)

    @property
    def land_mode(self) -> int:
        return mio.PX4_LAND if self.px4 else mio.AP_COPTER_LAND

    @property
    def mode_name(self) -> str:
        if self.px4:
            return {
                mio.PX4_OFFBOARD: "OFFBOARD",
                mio.PX4_HOLD: "HOLD",
                mio.PX4_LAND: "LAND",
                mio.PX4_TAKEOFF: "TAKEOFF",
                mio.PX4_POSCTL: "POSCTL",
            }.get(self.custom_mode, f"PX4:{self.custom_mode}")
        return {
            mio.AP_COPTER_STABILIZE: "STABILIZE",
            mio.AP_COPTER_GUIDED: "GUIDED",
            mio.AP_COPTER_LOITER: "LOITER",
            mio.AP_COPTER_LAND: "LAND",
            mio.AP_COPTER_BRAKE: "BRAKE",
        }.get(self.custom_mode, f"AP:{self.custom_mode}")

    @property
    def on_ground(self) -> bool:
        return self.pos_ned[2] >= self.home_ned[2] - 0.05

    def _setpoints_streaming(self) -> bool:
        """An unbroken stream (> 2 Hz) for more than OFFBOARD_STREAM_S: what PX4 takes OFFBOARD
        on."""
        now = self.now_s()
        return (
            now - self.last_setpoint_t < _STREAM_GAP_S
            and now - self.stream_start_t > OFFBOARD_STREAM_S
        )

    def _offboard_lost(self, why: str) -> None:
        """PX4's offboard-loss failsafe with COM_OBL_RC_ACT 0: Position mode, holding where it
        is."""
        self.hold_pos_ned = self.pos_ned.copy()
        self.custom_mode = mio.PX4_POSCTL
        self._event(f"POSCTL ({why})")

    # ------------------------------------------------------------------ inbound
    def handle(self, msg) -> None:
        """Process one inbound MAVLink message (from any ground station or companion)."""
        t = msg.get_type()
        tgt = getattr(msg, "target_system", None)
        if tgt is not None and tgt not in (0, self.sysid):
            return
        if t == "COMMAND_LONG":
            self._command(
                msg,
                msg.command,
                [
                    msg.param1,
                    msg.param2,
                    msg.param3,
                    msg.param4,
                    msg.param5,
                    msg.param6,
                    msg.param7,
                ],
            )
        elif t == "COMMAND_INT":
            self._command(
                msg,
                msg.command,
                [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z],
            )
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg)
        elif t == "SET_MODE":
            ok = self._set_mode(msg.custom_mode, 0)
            if not ok:
                self._event(f"SET_MODE {msg.custom_mode} refused")
        elif t in ("PARAM_REQUEST_LIST",):
            self.mav.param_value_send(
                b"SYSID_THISMAV" if not self.px4 else b"MAV_SYS_ID", float(self.sysid), 6, 1, 0
            )

    def _ack(self, req, command: int, result: int) -> None:
        self._send(
            self.mav.command_ack_encode(
                command, result, 0, 0, req.get_srcSystem(), req.get_srcComponent()
            )
        )

    def _command(self, req, cmd: int, p: list[float]) -> None:
        tc = getattr(req, "target_component", 0)
        if tc not in (0, self.compid):
            return
        # A retransmission (confirmation > 0, same command and parameters from the same requester,
        # within 3 s) of a command already ACCEPTED is answered again but not executed twice: the
        # requester's copy of the first ACK was lost. Rejected commands are evaluated afresh.
        key = (req.get_srcSystem(), req.get_srcComponent(), cmd)
        params = tuple(float(x) for x in p)
        last = self._last_cmd.get(key)
        if (
            getattr(req, "confirmation", 0) > 0
            and last is not None
            and last[0] == params
            and self.now_s() - last[1] < 3.0
            and cmd not in _REQUESTS
        ):
            self.command_retransmissions += 1
            self._ack(req, cmd, mio.MAV_RESULT_ACCEPTED)
            return
        self.commands_executed += 1
        r = mio.MAV_RESULT_UNSUPPORTED
        if cmd == mio.MAV_CMD_COMPONENT_ARM_DISARM:
            r = self._arm(p[0] > 0.5, force=abs(p[1] - _FORCE_DISARM) < 0.5)
        elif cmd == mio.MAV_CMD_DO_SET_MODE:
            if not (int(p[0]) & mio.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                r = mio.MAV_RESULT_DENIED
            else:
                cm = mio.px4_custom_mode(int(p[1]), int(p[2])) if self.px4 else int(p[1])
                if self.px4 and int(p[1]) == mio.PX4_MAIN_AUTO and int(p[2]) == 0:
                    cm = mio.PX4_HOLD
                r = (
                    mio.MAV_RESULT_ACCEPTED
                    if self._set_mode(cm, 0)
                    else mio.MAV_RESULT_TEMPORARILY_REJECTED
                )
        elif cmd == mio.MAV_CMD_NAV_TAKEOFF:
            r = self._takeoff(p[6])
        elif cmd == mio.MAV_CMD_NAV_LAND:
            r = (
                mio.MAV_RESULT_ACCEPTED
                if self._set_mode(self.land_mode, 0)
                else mio.MAV_RESULT_DENIED
            )
        elif cmd == mio.MAV_CMD_REQUEST_MESSAGE:
            r = self._request_message(int(p[0]))
        elif cmd == mio.MAV_CMD_SET_MESSAGE_INTERVAL:
            r = self._set_interval(int(p[0]), float(p[1]))
        elif cmd == mio.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:  # legacy form of the request
            r = self._request_message(mio.MSG_ID_AUTOPILOT_VERSION)
        if r == mio.MAV_RESULT_ACCEPTED:
            self._last_cmd[key] = (params, self.now_s())
        else:
            self._last_cmd.pop(key, None)
        self._ack(req, cmd, r)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        # only a vehicle built with per-message rates (``message_hz``) changes them; the others
        # keep the pose in each sensor frame (the HIL bridge's lock-step frames stay whole) and,
        # like an autopilot already streaming faster, just acknowledge
        if msg_id in _RATE_MSGS and self._default_period:
            if interval_us > 0:
                self.msg_period_s[msg_id] = interval_us / 1e6
            elif interval_us == 0:
                self.msg_period_s[msg_id] = self._default_period.get(msg_id)
            elif interval_us == -1:
                self.msg_period_s[msg_id] = math.inf
            else:
                return mio.MAV_RESULT_DENIED
        self.interval_requests.append((msg_id, interval_us))
        return mio.MAV_RESULT_ACCEPTED

    def _request_message(self, msg_id: int) -> int:
        if msg_id == mio.MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version()
        elif msg_id == mio.MSG_ID_HOME_POSITION:
            self._send_home()
        elif msg_id in (
            mio.MSG_ID_HEARTBEAT,
            mio.MSG_ID_SYS_STATUS,
            mio.MSG_ID_ATTITUDE,
            mio.MSG_ID_LOCAL_POSITION_NED,
            mio.MSG_ID_EXTENDED_SYS_STATE,
        ):
            self.publish(self.clock(), force=True)
        else:
            return mio.MAV_RESULT_UNSUPPORTED
        return mio.MAV_RESULT_ACCEPTED

    def _arm(self, arm: bool, force: bool) -> int:
        if arm:
            if not self.armed:
                self.armed = True
                self.hold_pos_ned = self.pos_ned.copy()
                self._event("ARMED")
            return mio.MAV_RESULT_ACCEPTED
        if self.armed and not self.on_ground and not force:
            return mio.MAV_RESULT_DENIED  # PX4 refuses to disarm in the air
        if self.armed:
            self.armed = False
            self._event("DISARMED")
        return mio.MAV_RESULT_ACCEPTED

    def _set_mode(self, custom_mode: int, _base: int) -> bool:
        if self.px4:
            if custom_mode == mio.PX4_OFFBOARD:
                if not self._setpoints_streaming():
                    self._event(
                        f"OFFBOARD refused: no setpoint stream for {OFFBOARD_STREAM_S:.0f} s"
                    )
                    return False
            elif custom_mode == mio.PX4_HOLD:
                self.hold_pos_ned = self.pos_ned.copy()
            elif custom_mode not in (
                mio.PX4_LAND,
                mio.PX4_TAKEOFF,
                mio.px4_custom_mode(mio.PX4_MAIN_POSCTL),
            ):
                return False
        else:
            if custom_mode in (mio.AP_COPTER_LOITER, mio.AP_COPTER_BRAKE):
                self.hold_pos_ned = self.pos_ned.copy()
            elif custom_mode not in (
                mio.AP_COPTER_GUIDED,
                mio.AP_COPTER_LAND,
                mio.AP_COPTER_STABILIZE,
                mio.AP_COPTER_BRAKE,
            ):
                return False
            if custom_mode == mio.AP_COPTER_GUIDED:
                self.hold_pos_ned = self.pos_ned.copy()
                self.sp_vel_ned = None
        if custom_mode != self.custom_mode:
            self.custom_mode = custom_mode
            self._event(f"mode {self.mode_name}")
        return True

    def _takeoff(self, alt_m: float) -> int:
        if not self.armed:
            return mio.MAV_RESULT_DENIED
        alt = float(alt_m) if math.isfinite(alt_m) and alt_m > 0 else 2.5
        self.takeoff_alt_m = alt
        if self.px4:
            self.custom_mode = mio.PX4_TAKEOFF
        elif self.custom_mode != mio.AP_COPTER_GUIDED:
            return mio.MAV_RESULT_DENIED
        # ArduCopter: NAV_TAKEOFF puts GUIDED in its takeoff submode, dropping earlier targets
        else:
            self.sp_vel_ned = self.sp_pos_ned = None
        self.hold_pos_ned = np.array([self.pos_ned[0], self.pos_ned[1], self.home_ned[2] - alt])
        self._event(f"TAKEOFF to {alt:.1f} m")
        return mio.MAV_RESULT_ACCEPTED

    def _setpoint(self, m) -> None:
        if m.coordinate_frame != mio.MAV_FRAME_LOCAL_NED:
            return
        vals = [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.yaw, m.yaw_rate]
        mask = m.type_mask
        vel = None if mask & mio.MASK_VEL_IGNORE else np.array([m.vx, m.vy, m.vz])
        pos = None if mask & mio.MASK_POS_IGNORE else np.array([m.x, m.y, m.z])
        used = [v for v in (vel, pos) if v is not None]
        if (
            not used
            or not all(np.all(np.isfinite(v)) for v in used)
            or not all(math.isfinite(v) for v in vals[6:7])
        ):
            return  # PX4 ignores non-finite setpoints
        self.sp_vel_ned, self.sp_pos_ned = vel, pos
        self.sp_yaw = None if mask & mio.MASK_YAW_IGNORE else float(m.yaw)
        self.sp_yaw_rate = None if mask & mio.MASK_YAW_RATE_IGNORE else float(m.yaw_rate)
        now = self.now_s()
        if now - self.last_setpoint_t >= _STREAM_GAP_S:
            self.stream_start_t = now
        self.last_setpoint_t = now
        self.last_setpoint = m
        self.setpoints_received += 1

    # ------------------------------------------------------------------ physics
    def _targets(self) -> tuple[np.ndarray, float | None, float | None]:
        """(velocity target NED m/s, yaw target rad | None, yaw rate target rad/s | None)."""
        zero = np.zeros(3)
        if not self.armed:
            return zero, None, None
        holding_pos = None
        if self.in_offboard and self.now_s() - self.last_setpoint_t <= self.offboard_timeout_s:
            if self.sp_vel_ned is not None and not self.px4 and self.on_ground:
                # ArduCopter runs guided velocity only once flying: on the ground it needs
                # NAV_TAKEOFF
                if not self._ignored_on_ground:
                    self._ignored_on_ground = True
                    self._event("GUIDED velocity ignored on the ground (take off first)")
            elif self.sp_vel_ned is not None:
                return self.sp_vel_ned, self.sp_yaw, self.sp_yaw_rate
            if self.sp_pos_ned is not None:
                holding_pos = self.sp_pos_ned
        if holding_pos is None:
            holding_pos = self.hold_pos_ned
        if self.custom_mode == self.land_mode:
            return np.array([0.0, 0.0, 1.0]), None, None
        err = holding_pos - self.pos_ned
        v = 1.5 * err  # P position hold
        return v, (self.sp_yaw if self.in_offboard else None), None

    def step_physics(self, dt: float) -> None:
        """Advance the vehicle by ``dt`` s and apply the mode logic (timeouts, landing)."""
        if dt <= 0:
            return
        now = self.now_s()
        if self.in_offboard and now - self.last_setpoint_t > self.offboard_timeout_s:
            if self.px4:
                self._offboard_lost(f"offboard setpoints lost for {self.offboard_timeout_s:.1f} s")
            elif self.sp_vel_ned is not None:
                self.sp_vel_ned = None
                self.hold_pos_ned = self.pos_ned.copy()
                self._event(f"GUIDED setpoint timeout {self.offboard_timeout_s:.1f} s: stopping")
        if self.takeoff_alt_m is not None:
            if abs(self.pos_ned[2] - self.hold_pos_ned[2]) < 0.1:
                self.takeoff_alt_m = None
                if self.px4 and self.custom_mode == mio.PX4_TAKEOFF:
                    self.custom_mode = mio.PX4_HOLD
                    self._event("takeoff complete: HOLD")
        v_t, yaw_t, yaw_rate_t = self._targets()
        v_t = np.asarray(v_t, dtype=np.float64)
        speed = float(np.linalg.norm(v_t))
        if speed > self.spec.speed_m_s:
            v_t = v_t * (self.spec.speed_m_s / speed)
        old = self.yaw_rad
        yaw_sp = math.nan if yaw_t is None else float(yaw_t)
        rate_sp = math.nan if yaw_rate_t is None else float(yaw_rate_t)
        vel, yaw, _rate, acc = response_step(
            self._rp,
            self.vel_ned[None, :],
            np.array([old]),
            np.array([self.yaw_rate]),
            v_t[None, :],
            np.array([yaw_sp]),
            dt,
            np.array([rate_sp]),
        )
        self.vel_ned = vel[0]
        if not self.armed:
            self.vel_ned[:] = 0.0
        self.pos_ned = self.pos_ned + self.vel_ned * dt
        ground = self.home_ned[2]
        if self.pos_ned[2] > ground:
            self.pos_ned[2] = ground
            self.vel_ned[2] = min(self.vel_ned[2], 0.0)
            self.vel_ned[:2] = 0.0 if not self.armed else self.vel_ned[:2]
        if self.armed and self.on_ground and self.custom_mode == self.land_mode:
            self.armed = False
            self._event("landed: DISARMED")
        self.yaw_rad = float(yaw[0])
        self.yaw_rate = float(wrap_angle(self.yaw_rad - old)) / dt
        if self._report_tilt:
            roll, pitch = tilt_rad(acc if self.armed else np.zeros((1, 3)), yaw, self._rp)
            self.roll_rad, self.pitch_rad = float(roll[0]), float(pitch[0])

    # ------------------------------------------------------------------ outbound
    def tick(self, now: float | None = None) -> None:
        """Free-running mode: physics up to ``now`` (monotonic s) and the telemetry that is due."""
        now = self.clock() if now is None else now
        if self._last_phys is None:
            self._last_phys = now
        self.step_physics(now - self._last_phys)
        self._last_phys = now
        self.publish(now)

    def publish(self, now: float, force: bool = False) -> None:
        """Send the telemetry streams that are due at ``now`` (all of them with ``force``)."""
        if force or now >= self._next_hb:
            if not force:
                self._next_hb = self._next_hb + 1.0 if self._next_hb + 1.0 > now else now + 1.0
            self._send_heartbeat()
        if force or now >= self._next_status:
            self._next_status = now + 1.0 if not force else self._next_status
            self._send(
                self.mav.sys_status_encode(
                    _SENSORS_OK, _SENSORS_OK, _SENSORS_OK, 200, 12600, 500, 90, 0, 0, 0, 0, 0, 0
                )
            )
            landed = (
                mio.MAV_LANDED_STATE_ON_GROUND if self.on_ground else mio.MAV_LANDED_STATE_IN_AIR
            )
            self._send(self.mav.extended_sys_state_encode(0, landed))
        if force or now >= self._next_stream:
            if not force:
                self._next_stream = self._next_stream + self.stream_period_s
                if self._next_stream < now:
                    self._next_stream = now + self.stream_period_s
            self.send_state()
        for m, period in self.msg_period_s.items():
            if period is not None and math.isfinite(period) and (force or now >= self._next_msg[m]):
                if not force:
                    nxt = self._next_msg[m] + period
                    self._next_msg[m] = nxt if nxt >= now else now + period
                self._send_pose(m)

    def _send_pose(self, msg_id: int) -> None:
        tb = self._boot_ms()
        if msg_id == mio.MSG_ID_ATTITUDE:
            self._send(
                self.mav.attitude_encode(
                    tb, self.roll_rad, self.pitch_rad, self.yaw_rad, 0.0, 0.0, self.yaw_rate
                )
            )
        else:
            p, v = self.pos_ned, self.vel_ned
            self._send(self.mav.local_position_ned_encode(tb, p[0], p[1], p[2], v[0], v[1], v[2]))

    def send_state(self) -> None:
        """ATTITUDE, LOCAL_POSITION_NED (unless they have rates of their own) and the 25
        DISTANCE_SENSOR messages (one sensor frame)."""
        tb = self._boot_ms()
        for m in _RATE_MSGS:
            if self.msg_period_s[m] is None:
                self._send_pose(m)
        ranges = np.asarray(self.ranges_provider(self), dtype=np.float64).reshape(-1)
        dmin = int(round(self.spec.range_min_m * 100))
        dmax = int(round(self.spec.range_max_m * 100))
        for i in range(self.spec.n_rays):
            r = ranges[i]
            cm = int(np.clip(round(r * 100), 0, 65535)) if math.isfinite(r) else 65535
            quality = 100
            if self.no_return_over_max and cm != 65535 and cm >= dmax:
                # nothing within range, as real autopilots send it: ArduPilot's drivers
                # report max + 1 m (quality unknown); PX4 flags the out-of-bounds reading
                # invalid (signal_quality 1)
                cm, quality = dmax + 100, (1 if self.px4 else 0)
            self._send(
                self.mav.distance_sensor_encode(
                    tb,
                    dmin,
                    dmax,
                    cm,
                    0,
                    i,
                    mio.MAV_SENSOR_ROTATION_CUSTOM,
                    255,
                    0.0,
                    0.0,
                    [float(x) for x in self.quats[i]],
                    quality,
                )
            )

    def _send_heartbeat(self) -> None:
        base = (
            mio.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | mio.MAV_MODE_FLAG_GUIDED_ENABLED
            | mio.MAV_MODE_FLAG_STABILIZE_ENABLED
        )
        if self.armed:
            base |= mio.MAV_MODE_FLAG_SAFETY_ARMED
        autopilot = mio.MAV_AUTOPILOT_PX4 if self.px4 else mio.MAV_AUTOPILOT_ARDUPILOTMEGA
        status = mio.MAV_STATE_ACTIVE if self.armed else mio.MAV_STATE_STANDBY
        self._send(
            self.mav.heartbeat_encode(
                mio.MAV_TYPE_QUADROTOR, autopilot, base, self.custom_mode, status, 3
            )
        )

    def _send_autopilot_version(self) -> None:
        ver = (1 << 24) | (15 << 16) | (0 << 8) | 255 if self.px4 else (4 << 24) | (5 << 16) | 255
        self._send(
            self.mav.autopilot_version_encode(
                mio.PROTOCOL_CAPABILITIES,
                ver,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0x26AC,
                0x11,
                1000 + self.sysid,
            )
        )

    def _send_home(self) -> None:
        h = self.home_ned
        self._send(
            self.mav.home_position_encode(
                473977420, 85455940, 0, h[0], h[1], h[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0
            )
        )


def serve(
    links: Sequence[tuple[object, MockVehicle]],
    stop: threading.Event | None = None,
    duration_s: float | None = None,
    tick_s: float = 0.005,
) -> None:
    """Run vehicles on their links in this thread until ``stop`` is set or ``duration_s`` passes.

    ``links`` pairs each pymavlink connection with the vehicle whose ``mav`` it is.
    """
    stop = stop or threading.Event()
    t_end = None if duration_s is None else time.monotonic() + duration_s
    conns = [c for c, _ in links]
    next_tick = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        if t_end is not None and now >= t_end:
            break
        for conn, veh in links:
            for msg in mio.drain(conn):
                if msg.get_srcSystem() == veh.sysid and msg.get_srcComponent() == veh.compid:
                    continue  # our own echo
                veh.handle(msg)
        if now >= next_tick:
            for _, veh in links:
                veh.tick(now)
            next_tick += tick_s
            if next_tick < now:
                next_tick = now + tick_s
        mio.wait_readable(conns, min(tick_s, max(0.0, next_tick - time.monotonic())))


def open_vehicle(
    link: str,
    *,
    sysid: int = 1,
    ardupilot: bool = False,
    signing_key: bytes | None = None,
    **kwargs,
) -> tuple[object, MockVehicle]:
    """Connect ``link`` (e.g. ``udpout:127.0.0.1:14540``) and build a vehicle on it."""
    conn = mio.connect(
        link,
        source_system=sysid,
        source_component=mio.MAV_COMP_ID_AUTOPILOT1,
        signing_key=signing_key,
    )
    veh = MockVehicle(
        conn.mav, sysid=sysid, personality="ardupilot" if ardupilot else "px4", **kwargs
    )
    return conn, veh


def main(
    link: str,
    sysid: int = 1,
    ardupilot: bool = False,
    signing_key: bytes | None = None,
    stream_hz: float = 20.0,
    duration_s: float | None = None,
    start_ned: Sequence[float] = (0.0, 0.0, 0.0),
    yaw_rad: float = 0.0,
    spec: Spec = DEFAULT_SPEC,
    response: VehicleResponse | str | None = None,
) -> int:
    """The ``mardpg mock-autopilot`` process: one vehicle on one link until interrupted."""
    conn, veh = open_vehicle(
        link,
        sysid=sysid,
        ardupilot=ardupilot,
        signing_key=signing_key,
        stream_hz=stream_hz,
        start_ned=start_ned,
        yaw_rad=yaw_rad,
        spec=spec,
        response=response,
    )
    log.info(
        "mock %s autopilot sysid %d on %s (streams %.0f Hz, offboard timeout %.1f s, response %s)",
        veh.personality,
        sysid,
        link,
        stream_hz,
        veh.offboard_timeout_s,
        veh.response.name,
    )
    try:
        serve([(conn, veh)], duration_s=duration_s)
    finally:
        conn.close()
    return 0


class MockThread:
    """A mock autopilot served from a background thread (tests, benchmarks, notebooks).

    Records every SET_POSITION_TARGET_LOCAL_NED it accepts in ``setpoints`` as
    ``(monotonic_s, type_mask, (vx, vy, vz), yaw, (x, y, z))`` and every COMMAND_LONG in
    ``commands`` as ``(monotonic_s, command, (param1, ..., param7), confirmation)``. Use as a
    context manager.
    """

    def __init__(
        self,
        link: str,
        *,
        sysid: int = 1,
        ardupilot: bool = False,
        signing_key: bytes | None = None,
        **vehicle_kwargs,
    ):
        self.conn, self.vehicle = open_vehicle(
            link, sysid=sysid, ardupilot=ardupilot, signing_key=signing_key, **vehicle_kwargs
        )
        self.setpoints: list[tuple[float, int, tuple[float, float, float], float]] = []
        self.received: list[tuple[float, str, int]] = []  # (t, type, source sysid) of accepted msgs
        self.commands: list[tuple[float, int, tuple[float, ...], int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"mock-{sysid}", daemon=True)
        veh = self.vehicle
        inner = veh.handle

        def handle(msg) -> None:
            now = time.monotonic()
            self.received.append((now, msg.get_type(), msg.get_srcSystem()))
            if msg.get_type() == "COMMAND_LONG":
                p = (
                    msg.param1,
                    msg.param2,
                    msg.param3,
                    msg.param4,
                    msg.param5,
                    msg.param6,
                    msg.param7,
                )
                self.commands.append((now, msg.command, p, msg.confirmation))
            before = veh.setpoints_received
            inner(msg)
            if veh.setpoints_received != before:
                self.setpoints.append(
                    (now, msg.type_mask, (msg.vx, msg.vy, msg.vz), msg.yaw, (msg.x, msg.y, msg.z))
                )

        veh.handle = handle  # type: ignore[method-assign]

    @property
    def local_port(self) -> int:
        return self.conn.port.getsockname()[1]

    def _run(self) -> None:
        serve([(self.conn, self.vehicle)], stop=self._stop)

    def start(self) -> MockThread:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    def __enter__(self) -> MockThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
