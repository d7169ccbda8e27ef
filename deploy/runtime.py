"""The onboard runtime for one UAV: MAVLink in, ONNX LSTM policy, velocity + yaw setpoints out.

One thread does everything, so nothing waits on a lock or the GIL: between
control deadlines it drains the link every few milliseconds, passing every received
message through one dispatcher (by type, source system checked); at each
deadline (``time.monotonic()``, fixed period) it drains once more and runs
:meth:`Runtime.tick`, the state machine::

    WAIT_LINK -> PREFLIGHT -> SET_MODE -> ARMING -> CLIMB -> POLICY -> ARRIVED [-> LANDING -> LANDED]
                                        (ArduPilot: ARMING -> TAKEOFF -> POLICY)
    POLICY/CLIMB <-> HOLD (bad inputs or policy output)   any <-> LINK_LOST (no HEARTBEAT 3 s)
    POLICY/HOLD/ARRIVED -> STANDBY (the autopilot left OFFBOARD/GUIDED or disarmed while the link was sound:
                                    a pilot took over)
    POLICY/HOLD/ARRIVED -> REENGAGE -> HOLD -> POLICY/ARRIVED (the autopilot left OFFBOARD/GUIDED, still
                                    armed, after the runtime saw the link fail: its setpoint-loss failsafe,
                                    e.g. PX4 COM_OF_LOSS_T; stream setpoints >= 1 s, ask for the mode again)

Commands (COMMAND_LONG) are retried on a missing COMMAND_ACK like ground stations do
(MAVSDK: 3 tries 0.5 s apart, ``confirmation`` 0, 1, 2), then issued afresh while the
set-up step's state is not confirmed by the HEARTBEAT.

Safety: a sensor older than ``stale_periods`` control periods, a non-finite, unknown
(UINT16_MAX) or invalid reading, a sensor layout that is not the model's, or a non-finite
policy output is never fed on: the runtime commands hold (zero velocity, current
yaw), zeroes the LSTM state, logs why, and resumes with a fresh heading/climb
(from ATTITUDE yaw, climb 0) once the data is sound again. A reading above the
sensor's ``max_distance`` is no return within range (how ArduPilot and PX4 report open
space) and is fed as the maximum range (:mod:`deploy.sensors`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from deploy import mavlink_io as mio
from deploy.flightlog import FlightLog
from deploy.planner import load_runtime_policy, parse_geofence
from deploy.policy import OnnxPolicy
from deploy.rangesource import make_sensor_state
from mardpg_sim.frames import heading_to_yaw_ned, ned_to_sim, velocity_ned, yaw_ned_to_heading
from mardpg_sim.spec import build_observation, wrap_angle

log = logging.getLogger("mardpg.fly")

_FLYING_STATES = ("POLICY", "HOLD", "ARRIVED")
# a HEARTBEAT (1 Hz on PX4 and ArduPilot) later than this means HEARTBEATs were lost
_HB_GAP_S = 1.5
_RETRY_S = 0.5  # COMMAND_LONG retransmission interval without a COMMAND_ACK (MAVSDK)
_TRIES = 3
# the pose messages the runtime asks for at twice its decision rate (MAV_CMD_SET_MESSAGE_INTERVAL):
# ArduPilot's per-port defaults (SRn_EXTRA1 / SRn_POSITION) and PX4's "Normal" MAVLink mode send
# them slower than the 10 Hz the policy needs
_POSE_STREAMS = (30, 32)


@dataclass
class FlyConfig:
    """Settings of one ``mardpg fly`` run (see ``mardpg fly --help``)."""

    connect: str
    model: str
    goal_ned_m: tuple[float, float, float]
    autopilot: str = "auto"  # auto | px4 | ardupilot
    rate_hz: float | None = None  # default 1 / spec.step_dt_s
    signing_key: bytes | None = None
    target_sysid: int = 1
    uav_index: int = 0
    start_alt_m: float | None = None  # m above home; default max(-goal D, 1)
    arrival_radius_m: float = 2.0
    land: bool = False
    climb_speed_m_s: float = 1.5
    log_dir: str | None = "flight_logs"
    log_stem: str | None = None
    duration_s: float = 0.0  # 0 = until interrupted (or landed)
    setup_timeout_s: float = 30.0
    link_timeout_s: float = 3.0
    stale_periods: float = 3.0
    preflight_stream_s: float = 1.2
    step_timeout_s: float = 15.0  # SET_MODE / ARMING each, s (commands retried all along)
    reengage_timeout_s: float = 15.0  # REENGAGE: STANDBY when the mode is not back by then
    shield: bool = False  # fly the ONNX model under memplan's safety shield (deploy.planner)
    geofence: str | None = None  # N0,E0,D0,N1,E1,D1 box (local NED, m) for memplan / the shield
    range_sigma_m: float = 0.0  # the rangefinders' noise sigma, m, for memplan / the shield
    sensors: str = "mavlink"  # range source: mavlink | pointcloud (deploy.rangesource)
    sensor_connect: str | None = None  # mavlink: a second link carrying DISTANCE_SENSOR
    cloud_topic: str = "points"  # pointcloud: ROS 2 PointCloud2 topic
    cloud_min_points: int = 1  # pointcloud: fewer points in a cloud = hold
    cloud_frame: str = "flu"  # pointcloud: flu (base_link) | optical (a forward camera's optical frame)
    extra: dict = field(default_factory=dict)


class Runtime:
    def __init__(self, cfg: FlyConfig, policy: OnnxPolicy | None = None):
        self.cfg = cfg
        self.policy = policy or load_runtime_policy(
            cfg.model, cfg.shield, parse_geofence(cfg.geofence), cfg.arrival_radius_m,
            cfg.range_sigma_m,
        )
        self.spec = self.policy.spec
        if getattr(self.policy, "needs_pose", False) and cfg.geofence is None:
            log.warning("no --geofence: the planner keeps clear of what its rays hit, nothing else")
        self.period_s = 1.0 / (cfg.rate_hz or 1.0 / self.spec.step_dt_s)
        if cfg.rate_hz and abs(self.period_s - self.spec.step_dt_s) > 1e-9:
            log.warning(
                "control rate %.1f Hz differs from the model's decision rate %.1f Hz: "
                "each steering step still turns by up to %.0f deg",
                1 / self.period_s, 1 / self.spec.step_dt_s, math.degrees(self.spec.max_steer_rad),
            )  # fmt: skip
        self.max_age_s = cfg.stale_periods * self.period_s
        self.drain_interval_s = min(0.01, self.period_s / 4)
        self.goal_ned = np.asarray(cfg.goal_ned_m, dtype=np.float64)
        if self.goal_ned.shape != (3,) or not np.all(np.isfinite(self.goal_ned)):
            raise ValueError(f"goal must be three finite numbers N,E,D in m, got {cfg.goal_ned_m}")
        self.start_alt_m = (
            cfg.start_alt_m if cfg.start_alt_m is not None else max(-float(self.goal_ned[2]), 1.0)
        )
        self.goal_sim = ned_to_sim(self.goal_ned)[None, :]
        self.sensors = make_sensor_state(cfg, self.spec, self.max_age_s)
        self.conn = mio.connect(
            cfg.connect,
            source_system=cfg.target_sysid,
            source_component=mio.MAV_COMP_ID_ONBOARD_COMPUTER,
            signing_key=cfg.signing_key,
        )
        self.conn.first_byte = False  # never let a stray first datagram switch the protocol
        serial = mio.parse_serial(cfg.connect)
        if serial is not None:
            need = mio.serial_budget(self.spec.n_rays, 1 / self.period_s, cfg.signing_key is not None)
            if serial[1] / 10 < need:  # 8N1: 10 bits a byte
                log.warning(
                    "serial link at %d baud carries %.0f B/s; %d rays at %.0f Hz need %.0f B/s: "
                    "readings will go stale and the runtime will hold (use 921600 baud)",
                    serial[1], serial[1] / 10, self.spec.n_rays, 1 / self.period_s, need,
                )  # fmt: skip
        self.mav = self.conn.mav
        self.flog = FlightLog(cfg.log_dir, cfg.log_stem)
        self.dispatch = {
            "HEARTBEAT": self._on_heartbeat,
            "ATTITUDE": self.sensors.on_attitude,
            "LOCAL_POSITION_NED": self.sensors.on_local_position,
            "ODOMETRY": self.sensors.on_odometry,
            "DISTANCE_SENSOR": self.sensors.on_distance_sensor,
            "COMMAND_ACK": self._on_ack,
            "STATUSTEXT": self._on_statustext,
        }
        self.counts = {"foreign_sysid": 0, "received": 0, "missed_periods": 0, "ticks": 0,
                       "command_retries": 0}  # fmt: skip
        self.t0 = time.monotonic()
        self.state = "WAIT_LINK"
        self.state_t = self.t0
        self.reason = ""
        self.resume_state = "POLICY"
        self.autopilot = cfg.autopilot
        self.heading = 0.0
        self.climb = 0.0
        self.hold_yaw = 0.0
        self.hold_pos_ned: np.ndarray | None = None
        self.climb_xy: np.ndarray | None = None
        self.pending: dict[int, tuple[float, int, tuple]] = {}
        self.next_cmd_t: dict[int, float] = {}
        self.streams_to_request = list(_POSE_STREAMS)  # ATTITUDE, LOCAL_POSITION_NED (ids)
        # offboard-loss failsafe vs pilot: when the runtime last saw the link fail (stale inputs,
        # LINK_LOST, a HEARTBEAT gap) and when a HEARTBEAT last confirmed armed + OFFBOARD/GUIDED
        self.link_suspect_t = -math.inf
        self.offboard_hb_t = -math.inf
        self.reengage_to = "POLICY"
        self.reengage_stream_t = -math.inf
        self.next_hb_t = self.t0
        self.arrived_at: np.ndarray | None = None
        self.exit_code: int | None = None
        self._last_action = (math.nan, math.nan)

    # ------------------------------------------------------------------ inbound
    def handle(self, msg, now: float) -> None:
        """The one dispatcher: everything received goes through here."""
        if msg.get_srcSystem() != self.cfg.target_sysid:
            self.counts["foreign_sysid"] += 1
            return
        self.counts["received"] += 1
        fn = self.dispatch.get(msg.get_type())
        if fn is not None:
            fn(msg, now)

    def _on_heartbeat(self, m, now: float) -> None:
        if (
            m.get_srcComponent() != mio.MAV_COMP_ID_AUTOPILOT1
            or m.type == mio.MAV_TYPE_ONBOARD_CONTROLLER
        ):
            return
        gap = now - self.sensors.hb_t
        if math.isfinite(gap) and gap > _HB_GAP_S:
            self.link_suspect_t = now  # HEARTBEATs (1 Hz) went missing: so may our setpoints have
        self.sensors.on_heartbeat(m, now)
        if self.sensors.armed and self.in_offboard():
            self.offboard_hb_t = now

    def _on_ack(self, m, now: float) -> None:
        tgt = getattr(m, "target_system", 0)
        if tgt not in (0, self.cfg.target_sysid):
            return
        self.sensors.acks[m.command] = m.result
        if m.command in self.pending:
            del self.pending[m.command]
            if m.result != mio.MAV_RESULT_ACCEPTED:
                log.warning("command %d answered with result %d", m.command, m.result)

    def _on_statustext(self, m, now: float) -> None:
        log.info("autopilot: %s", getattr(m, "text", ""))

    def drain(self, now: float) -> None:
        """Dispatch every message already received."""
        for msg in mio.drain(self.conn):
            self.handle(msg, now)
        self.sensors.poll(now)  # the range source's own transport (DDS, a second link)

    # ------------------------------------------------------------------ outbound
    def _t(self, now: float) -> float:
        return now - self.t0

    def command(self, cmd: int, *params: float, now: float) -> None:
        """Send COMMAND_LONG ``cmd`` (confirmation 0); retried by :meth:`_retry_commands` until ACKed."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self.pending[cmd] = (now, 1, p)
        self.mav.command_long_send(self.cfg.target_sysid, mio.MAV_COMP_ID_AUTOPILOT1, cmd, 0, *p)

    def command_every(self, cmd: int, *params: float, now: float, every_s: float = 1.0) -> None:
        """Issue ``cmd`` unless it is still being retried or was issued less than ``every_s`` ago.

        For set-up steps confirmed by the HEARTBEAT (mode, armed): the command (or its ACK, or
        the HEARTBEAT that shows its effect) may be lost, so it is issued again until it shows."""
        if cmd in self.pending or now < self.next_cmd_t.get(cmd, -math.inf):
            return
        self.next_cmd_t[cmd] = now + every_s
        self.command(cmd, *params, now=now)

    def _retry_commands(self, now: float) -> None:
        for cmd, (t, tries, p) in list(self.pending.items()):
            if now - t >= _RETRY_S - 1e-6:
                if tries >= _TRIES:
                    del self.pending[cmd]
                    log.warning("command %d not acknowledged after %d tries", cmd, tries)
                    continue
                self.pending[cmd] = (now, tries + 1, p)
                self.counts["command_retries"] += 1
                self.mav.command_long_send(
                    self.cfg.target_sysid, mio.MAV_COMP_ID_AUTOPILOT1, cmd, tries, *p
                )

    def send_velocity(self, vel_ned: np.ndarray, yaw_rad: float, now: float) -> None:
        self.mav.set_position_target_local_ned_send(
            int(self._t(now) * 1000) & 0xFFFFFFFF, self.cfg.target_sysid, mio.MAV_COMP_ID_AUTOPILOT1,
            mio.MAV_FRAME_LOCAL_NED, mio.TYPE_MASK_VEL_YAW, 0.0, 0.0, 0.0,
            float(vel_ned[0]), float(vel_ned[1]), float(vel_ned[2]), 0.0, 0.0, 0.0, float(yaw_rad), 0.0,
        )  # fmt: skip
        self._sp = (float(vel_ned[0]), float(vel_ned[1]), float(vel_ned[2]), float(yaw_rad))

    def send_position(self, pos_ned: np.ndarray, yaw_rad: float, now: float) -> None:
        self.mav.set_position_target_local_ned_send(
            int(self._t(now) * 1000) & 0xFFFFFFFF, self.cfg.target_sysid, mio.MAV_COMP_ID_AUTOPILOT1,
            mio.MAV_FRAME_LOCAL_NED, mio.TYPE_MASK_POS_YAW, float(pos_ned[0]), float(pos_ned[1]),
            float(pos_ned[2]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rad), 0.0,
        )  # fmt: skip
        self._sp = (0.0, 0.0, 0.0, float(yaw_rad))

    def send_hold(self, now: float) -> None:
        """Zero velocity at the current yaw (the last finite one if ATTITUDE is bad)."""
        if math.isfinite(self.sensors.yaw_rad):
            self.hold_yaw = self.sensors.yaw_rad
        self.send_velocity(np.zeros(3), self.hold_yaw, now)

    # ------------------------------------------------------------------ states
    def set_state(self, new: str, reason: str, now: float) -> None:
        if new == self.state and reason == self.reason:
            return
        t = self._t(now)
        line = f"t={t:7.2f}s state {self.state} -> {new}" + (f": {reason}" if reason else "")
        (log.warning if new in ("HOLD", "LINK_LOST", "FAILED", "STANDBY") else log.info)(line)
        self.flog.transition(t, self.state, new, reason)
        self.state, self.reason, self.state_t = new, reason, now

    @property
    def px4(self) -> bool:
        return self.autopilot == "px4"

    @property
    def offboard_mode(self) -> int:
        return mio.PX4_OFFBOARD if self.px4 else mio.AP_COPTER_GUIDED

    def in_offboard(self) -> bool:
        return self.sensors.custom_mode == self.offboard_mode

    def _reset_policy_state(self) -> None:
        self.policy.reset_n(self.cfg.uav_index + 1)
        yaw = self.sensors.yaw_rad if math.isfinite(self.sensors.yaw_rad) else self.hold_yaw
        self.heading = float(yaw_ned_to_heading(yaw))
        self.climb = 0.0

    def _enter_fault(self, state: str, reason: str, now: float) -> None:
        if self.state not in ("HOLD", "LINK_LOST"):
            self.resume_state = self.state
        self.policy.reset_n(self.cfg.uav_index + 1)
        self.set_state(state, reason, now)
        self.send_hold(now)

    def tick(self, now: float, late_s: float = 0.0) -> None:
        """One control period."""
        self.counts["ticks"] += 1
        self._sp = (math.nan,) * 4
        self._last_action = (math.nan, math.nan)
        s = self.sensors
        if now >= self.next_hb_t:
            self.mav.heartbeat_send(
                mio.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4
            )  # MAV_AUTOPILOT_INVALID
            self.next_hb_t = now + 1.0
        self._retry_commands(now)
        if self.state not in ("FAILED", "LANDED") and s.link_fault(now, self.cfg.link_timeout_s) is None:
            self._request_streams(now)
        st = self.state
        if st == "WAIT_LINK":
            self._tick_wait_link(now)
        elif st in ("FAILED", "LANDED"):
            pass
        else:
            link = s.link_fault(now, self.cfg.link_timeout_s)
            if link is not None:
                if st != "LINK_LOST":
                    self._enter_fault("LINK_LOST", link, now)
                else:
                    self.send_hold(now)
            elif st == "LINK_LOST":
                if self.resume_state in ("POLICY", "CLIMB", "ARRIVED", "HOLD"):
                    self.set_state("HOLD", "HEARTBEAT back", now)
                    self._tick_hold(now)
                else:
                    self.set_state(self.resume_state, "HEARTBEAT back", now)
                    self.send_hold(now)
            elif st in _FLYING_STATES and (not s.armed or not self.in_offboard()):
                self._left_offboard(now)
            else:
                getattr(self, f"_tick_{self.state.lower()}")(now)
            if self.state == "LINK_LOST" or (self.state == "HOLD" and s.stale(now, self.max_age_s)):
                # inputs are not arriving: our setpoints may not be arriving either
                self.link_suspect_t = now
        self._log_row(now, late_s)

    def _left_offboard(self, now: float) -> None:
        """The autopilot is no longer armed in OFFBOARD/GUIDED: failsafe (re-engage) or pilot (stand by)."""
        s = self.sensors
        name = "OFFBOARD" if self.px4 else "GUIDED"
        mode = "disarmed" if not s.armed else f"custom_mode {s.custom_mode}"
        if s.armed and self.link_suspect_t >= self.offboard_hb_t:
            # the link failed since the last HEARTBEAT that showed OFFBOARD: the autopilot's
            # setpoint-loss failsafe (PX4 COM_OF_LOSS_T), not a pilot; ask for the mode again
            self.reengage_to = self.resume_state if self.state == "HOLD" else self.state
            self.reengage_stream_t = now
            self.set_state("REENGAGE", f"autopilot left {name} ({mode}) after a link fault "
                           f"(setpoint-loss failsafe): streaming setpoints, then {name} again", now)  # fmt: skip
            self.send_hold(now)
            return
        self.set_state("STANDBY", f"autopilot left {name} ({mode}); runtime stands by", now)
        self.send_hold(now)

    def _request_streams(self, now: float) -> None:
        """Ask the autopilot for ATTITUDE and LOCAL_POSITION_NED every half decision period.

        One request in flight at a time: a COMMAND_ACK names the command, not the message. An
        autopilot that refuses (or never answers) is warned about and flown as it streams."""
        if not self.streams_to_request or mio.MAV_CMD_SET_MESSAGE_INTERVAL in self.pending:
            return
        msg_id = self.streams_to_request.pop(0)
        self.command(mio.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, round(self.period_s / 2 * 1e6), now=now)

    def _tick_wait_link(self, now: float) -> None:
        s = self.sensors
        if s.layout_error is not None:
            self.fail(f"sensor layout mismatch: {s.layout_error}", now)
            return
        ready = (
            s.link_fault(now, self.cfg.link_timeout_s) is None
            and s.pose_fault(now, self.max_age_s) is None
            and s.layout_complete
        )
        if ready:
            ap = {mio.MAV_AUTOPILOT_PX4: "px4", mio.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(
                s.hb_autopilot
            )
            if self.autopilot == "auto":
                if ap is None:
                    self.fail(
                        f"HEARTBEAT autopilot {s.hb_autopilot} is neither PX4 (12) nor ArduPilot (3); pass --autopilot",
                        now,
                    )
                    return
                self.autopilot = ap
            elif ap is not None and ap != self.autopilot:
                self.fail(
                    f"--autopilot {self.autopilot} but the vehicle's HEARTBEAT says {ap}", now
                )
                return
            self.set_state(
                "PREFLIGHT",
                f"{self.autopilot} sysid {self.cfg.target_sysid}, {self.cfg.sensors} ranges fill the {self.spec.n_rays} rays of spec {self.spec.hash()}",
                now,
            )
            self.hold_yaw = s.yaw_rad
        elif now - self.t0 > self.cfg.setup_timeout_s:
            missing = []
            if s.link_fault(now, self.cfg.link_timeout_s):
                missing.append("HEARTBEAT")
            if now - s.att_t > self.max_age_s:
                missing.append("ATTITUDE")
            if now - s.lpos_t > self.max_age_s:
                missing.append("LOCAL_POSITION_NED")
            if not s.layout_complete:
                missing.append(s.missing_ranges())
            self.fail(
                f"no {', '.join(missing)} from system {self.cfg.target_sysid} within {self.cfg.setup_timeout_s:.0f} s",
                now,
            )

    def fail(self, reason: str, now: float) -> None:
        self.set_state("FAILED", reason, now)
        self.exit_code = 2

    def _tick_preflight(self, now: float) -> None:
        self.send_hold(now)  # PX4 needs the setpoint stream before it accepts OFFBOARD
        wait = self.cfg.preflight_stream_s if self.px4 else 0.0
        if now - self.state_t >= wait:
            self.set_state("SET_MODE", "OFFBOARD" if self.px4 else "GUIDED", now)
            self._request_mode(now)

    def _request_mode(self, now: float) -> None:
        """DO_SET_MODE OFFBOARD (PX4) / GUIDED (ArduPilot), unless one is in flight or was sent < 1 s ago."""
        base = mio.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mio.MAV_MODE_FLAG_SAFETY_ARMED if self.sensors.armed else 0
        )
        if self.px4:
            self.command_every(mio.MAV_CMD_DO_SET_MODE, base, mio.PX4_MAIN_OFFBOARD, 0, now=now)
        else:
            self.command_every(mio.MAV_CMD_DO_SET_MODE, base, mio.AP_COPTER_GUIDED, now=now)

    def _tick_set_mode(self, now: float) -> None:
        self.send_hold(now)
        if self.in_offboard():
            self.set_state("ARMING", "", now)
            if not self.sensors.armed:
                self.command_every(mio.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now, every_s=1.5)
        elif now - self.state_t > self.cfg.step_timeout_s:
            self.fail(f"the autopilot did not enter {'OFFBOARD' if self.px4 else 'GUIDED'} within "
                      f"{self.cfg.step_timeout_s:.0f} s", now)  # fmt: skip
        else:
            self._request_mode(now)

    def _tick_arming(self, now: float) -> None:
        s = self.sensors
        if s.armed:
            self.climb_xy = s.pos_ned[:2].copy()
            if self.px4:
                self.set_state("CLIMB", f"to {self.start_alt_m:.1f} m", now)
                self._tick_climb(now)
            else:
                self.set_state("TAKEOFF", f"to {self.start_alt_m:.1f} m", now)
                self._request_takeoff(now)
            return
        self.send_hold(now)
        if now - self.state_t > self.cfg.step_timeout_s:
            self.fail(f"the autopilot did not arm within {self.cfg.step_timeout_s:.0f} s", now)
        else:
            self.command_every(mio.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now, every_s=1.5)

    def _altitude_reached(self) -> bool:
        return abs(-self.sensors.pos_ned[2] - self.start_alt_m) < 0.3

    def _start_policy(self, now: float, reason: str) -> None:
        self._reset_policy_state()
        self.set_state("POLICY", reason, now)
        self._tick_policy(now)

    def _tick_climb(self, now: float) -> None:
        s = self.sensors
        bad = s.pose_fault(now, self.max_age_s)
        if bad is not None:
            self._enter_fault("HOLD", bad, now)
            return
        if self._altitude_reached():
            self._start_policy(now, f"at start altitude {self.start_alt_m:.1f} m")
            return
        v = np.zeros(3)
        v[:2] = np.clip(1.0 * (self.climb_xy - s.pos_ned[:2]), -1.0, 1.0)
        v[2] = float(
            np.clip(
                1.0 * (-self.start_alt_m - s.pos_ned[2]),
                -self.cfg.climb_speed_m_s,
                self.cfg.climb_speed_m_s,
            )
        )
        self.send_velocity(v, self.hold_yaw, now)

    def _request_takeoff(self, now: float) -> None:
        self.command_every(mio.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.start_alt_m, now=now,
                           every_s=1.5)  # fmt: skip

    def _tick_takeoff(self, now: float) -> None:
        # ArduCopter flies NAV_TAKEOFF itself; velocity setpoints now would cancel it
        if self._altitude_reached():
            self._start_policy(now, f"at start altitude {self.start_alt_m:.1f} m")
        elif now - self.state_t > 30.0:
            self.fail("takeoff did not reach the start altitude within 30 s", now)
        elif self.sensors.acks.get(mio.MAV_CMD_NAV_TAKEOFF) != mio.MAV_RESULT_ACCEPTED:
            self._request_takeoff(now)  # neither the command nor its ACK got through yet

    def _tick_hold(self, now: float) -> None:
        s = self.sensors
        fault = s.pose_fault(now, self.max_age_s)
        if fault is None and self.resume_state in ("POLICY", "HOLD"):
            fault = s.range_fault(now, self.max_age_s)
        if fault is not None:
            if fault != self.reason:
                self.set_state("HOLD", fault, now)
            self.send_hold(now)
            return
        if self.resume_state == "CLIMB":
            self.set_state("CLIMB", "inputs sound again", now)
            self._tick_climb(now)
        elif self.resume_state == "ARRIVED":
            self.set_state("ARRIVED", "inputs sound again", now)
            self._tick_arrived(now)
        elif self.resume_state in ("POLICY", "HOLD", "LINK_LOST"):
            self._start_policy(now, "inputs sound again")
        else:
            self.set_state(self.resume_state, "link back", now)
            self.send_hold(now)

    def _tick_link_lost(self, now: float) -> None:  # pragma: no cover - handled in tick()
        self.send_hold(now)

    def _tick_reengage(self, now: float) -> None:
        """After the offboard-loss failsafe: stream hold setpoints on a sound link, then ask for the mode."""
        s = self.sensors
        self.send_hold(now)
        if not s.armed:
            self.set_state("STANDBY", "disarmed while re-engaging; runtime stands by", now)
        elif self.in_offboard():
            self.resume_state = self.reengage_to
            self.set_state("HOLD", f"{'OFFBOARD' if self.px4 else 'GUIDED'} re-engaged", now)
        elif now - self.state_t > self.cfg.reengage_timeout_s:
            self.set_state("STANDBY", f"{'OFFBOARD' if self.px4 else 'GUIDED'} not re-engaged within "
                           f"{self.cfg.reengage_timeout_s:.0f} s; runtime stands by", now)  # fmt: skip
        elif s.pose_fault(now, self.max_age_s) is not None:
            self.reengage_stream_t = now  # the link is still bad: the pre-stream starts over
        elif now - self.reengage_stream_t >= (self.cfg.preflight_stream_s if self.px4 else 0.0):
            self._request_mode(now)

    def _tick_standby(self, now: float) -> None:
        s = self.sensors
        self.send_hold(now)  # keeps the stream alive so a pilot can hand back OFFBOARD
        if s.armed and self.in_offboard():
            self.resume_state = "POLICY"
            self.set_state("HOLD", "autopilot back in offboard control", now)

    def _tick_policy(self, now: float) -> None:
        s = self.sensors
        fault = s.fault(now, self.max_age_s, self.cfg.link_timeout_s)
        if fault is not None:
            self._enter_fault("HOLD", fault, now)
            return
        pos_sim = ned_to_sim(s.pos_ned)[None, :]
        if float(np.linalg.norm(self.goal_sim[0] - pos_sim[0])) <= self.cfg.arrival_radius_m:
            self.arrived_at = s.pos_ned.copy()
            self.hold_pos_ned = s.pos_ned.copy()
            self.hold_yaw = s.yaw_rad
            self.set_state("ARRIVED", f"within {self.cfg.arrival_radius_m:.1f} m of the goal", now)
            if self.cfg.land:
                self._land(now)
            else:
                self.send_position(self.hold_pos_ned, self.hold_yaw, now)
            return
        try:
            obs = build_observation(
                np.array([self.heading]), np.array([self.climb]), s.range_m[None, :],
                pos_sim, self.goal_sim, self.spec,
            )  # fmt: skip
        except ValueError as e:
            self._enter_fault("HOLD", f"observation refused: {e}", now)
            return
        ids = np.array([self.cfg.uav_index])
        if getattr(self.policy, "needs_pose", False):  # memplan / the shield: deploy.planner
            a = self.policy.step(obs, ids, pos_m=pos_sim, goal_m=self.goal_sim)[0]
        else:
            a = self.policy.step(obs, ids)[0]
        a = a.astype(np.float64)
        self._last_action = (float(a[0]), float(a[1]))
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
            self._enter_fault(
                "HOLD", f"policy output {a.tolist()} is not a finite action in [-1, 1]", now
            )
            return
        sp = self.spec
        self.heading = float(wrap_angle(self.heading + a[0] * sp.max_steer_rad))
        self.climb = float(
            np.clip(self.climb + a[1] * sp.max_steer_rad, -sp.max_climb_rad, sp.max_climb_rad)
        )
        self.send_velocity(
            velocity_ned(self.heading, self.climb, sp.speed_m_s),
            float(heading_to_yaw_ned(self.heading)),
            now,
        )

    def _tick_arrived(self, now: float) -> None:
        s = self.sensors
        bad = s.pose_fault(now, self.max_age_s)
        if bad is not None:
            self._enter_fault("HOLD", bad, now)
            return
        if self.hold_pos_ned is None:
            self.hold_pos_ned = s.pos_ned.copy()
        self.send_position(self.hold_pos_ned, self.hold_yaw, now)

    def _land(self, now: float) -> None:
        self.set_state("LANDING", "", now)
        if self.px4:
            self.command(
                mio.MAV_CMD_DO_SET_MODE, 1 | 128, mio.PX4_MAIN_AUTO, mio.PX4_SUB_LAND, now=now
            )
        else:
            self.command(mio.MAV_CMD_DO_SET_MODE, 1 | 128, mio.AP_COPTER_LAND, now=now)

    def _tick_landing(self, now: float) -> None:
        if not self.sensors.armed:
            self.set_state("LANDED", "disarmed on the ground", now)
            self.exit_code = 0

    # ------------------------------------------------------------------ loop
    def _log_row(self, now: float, late_s: float) -> None:
        s = self.sensors
        r = s.range_m
        pos = s.pos_ned
        finite_r = r[np.isfinite(r)]
        self.flog.row({
            "t_s": self._t(now), "state": self.state, "reason": self.reason if self.state_t == now else "",
            "pos_n_m": float(pos[0]), "pos_e_m": float(pos[1]), "pos_d_m": float(pos[2]),
            "yaw_rad": float(s.yaw_rad),
            "range_min_m": float(finite_r.min()) if finite_r.size else math.nan,
            "range_mean_m": float(finite_r.mean()) if finite_r.size else math.nan,
            "goal_dist_m": float(np.linalg.norm(self.goal_ned - pos)),
            "heading_rad": self.heading, "climb_rad": self.climb,
            "action_steer": self._last_action[0], "action_climb": self._last_action[1],
            "sp_vn_m_s": self._sp[0], "sp_ve_m_s": self._sp[1], "sp_vd_m_s": self._sp[2], "sp_yaw_rad": self._sp[3],
            "latency_us": (time.monotonic() - now) * 1e6, "late_us": late_s * 1e6,
        })  # fmt: skip

    def _policy_kind(self) -> str:
        kind = "LSTM" if self.policy.recurrent else "feed-forward"
        planner = getattr(self.policy, "metadata", {}).get("planner")
        if planner == "memplan":
            return "memplan planner"
        return kind + (" under memplan's shield" if planner == "memplan-shield" else "")

    def run(self) -> int:
        """Fixed-rate loop on monotonic deadlines until done, ``duration_s`` or an exception."""
        log.info(
            "fly: model %s (spec %s, %s), goal NED %s m, start altitude %.1f m, %.1f Hz on %s",
            self.cfg.model, self.spec.hash(), self._policy_kind(),
            self.goal_ned.tolist(), self.start_alt_m, 1 / self.period_s, self.cfg.connect,
        )  # fmt: skip
        t_end = self.t0 + self.cfg.duration_s if self.cfg.duration_s > 0 else math.inf
        deadline = time.monotonic()
        try:
            while self.exit_code is None:
                now = time.monotonic()
                if now >= t_end:
                    break
                if now >= deadline:
                    late = now - deadline
                    self.drain(now)
                    self.tick(now, late)
                    deadline += self.period_s
                    after = time.monotonic()
                    if after > deadline:
                        missed = int((after - deadline) / self.period_s) + 1
                        self.counts["missed_periods"] += missed
                        deadline += missed * self.period_s
                    continue
                # drain in small batches rather than on every datagram: 25 rangefinders at 20 Hz
                # would otherwise wake us ~550 times a second; at the deadline few are pending
                time.sleep(min(deadline - now, self.drain_interval_s))
                self.drain(time.monotonic())
        finally:
            self.close()
        return self.exit_code or 0

    def close(self) -> None:
        if hasattr(self.policy, "vetoes"):
            self.counts["shield_vetoes"] = int(self.policy.vetoes)
            self.counts["shield_decisions"] = int(self.policy.decisions)
        self.counts["no_return_readings"] = int(self.sensors.no_returns)
        self.counts["range_holds"] = dict(self.sensors.source.hold_counts)
        self.sensors.source.close()
        summary = {
            "model": str(self.cfg.model), "spec_hash": self.spec.hash(), "autopilot": self.autopilot,
            "goal_ned_m": self.goal_ned.tolist(), "rate_hz": 1 / self.period_s,
            "final_state": self.state, "final_reason": self.reason,
            "arrived_at_ned_m": None if self.arrived_at is None else self.arrived_at.tolist(),
            "counts": self.counts, "ignored_sensor_ids": sorted(self.sensors.ignored_ids),
            "model_metadata": {k: v for k, v in self.policy.metadata.items() if k != "train_config"},
        }  # fmt: skip
        self.flog.close(summary)
        try:
            self.conn.close()
        except OSError:
            pass
