"""The onboard runtime for one UAV: MAVLink in, ONNX LSTM policy, velocity + yaw setpoints out.

Three parts, each its own unit:

* :class:`deploy.commands.CommandSender`: COMMAND_LONG retried on a missing COMMAND_ACK like
  ground stations do (MAVSDK: 3 tries 0.5 s apart, ``confirmation`` 0, 1, 2), issued afresh
  while the set-up step's state is not confirmed by the HEARTBEAT;
* the state machine: :class:`deploy.states.State` and its transition table; :class:`Runtime`
  holds one handler per state and runs it in :meth:`Runtime.tick`, one control period at a
  time, at the ``now`` it is given;
* the loop: :func:`run_realtime` ticks on a fixed period of an injected clock
  (``time.monotonic`` in flight) and drains the link every few milliseconds in between;
  ``hil.lockstep_runtime`` runs the same :class:`Runtime` on the simulator's clock.

One thread does everything, so nothing waits on a lock or the GIL. Every received message
passes through one dispatcher (by type, source system checked). The range readings come
from a :class:`deploy.ranges.RangeSource`, the one ``cfg.sensors`` names
(:func:`deploy.ranges.make_range_source`; default ``mavlink``: DISTANCE_SENSOR from any component
or a second link, mapped onto the rays by direction).

Safety: a sensor older than ``stale_periods`` control periods, a non-finite, unknown
(UINT16_MAX) or invalid reading, a sensor layout that is not the model's, or a non-finite
policy output is never fed on: the runtime holds, zeroes the LSTM state, logs why, and
resumes with a fresh heading/climb (from ATTITUDE yaw, climb 0) once the data is sound
again. A hold is a position hold: a position setpoint at the position where the hold began
(current yaw), so the vehicle stays put in OFFBOARD/GUIDED instead of drifting on a zero
velocity, and the runtime resumes without asking for the mode again. A reading above the
sensor's ``max_distance`` is no return within range (how ArduPilot and PX4 report open
space) and is fed as the maximum range (:mod:`deploy.ranges`).

Exits: whenever the loop ends while the runtime flies the vehicle (armed in
OFFBOARD/GUIDED: SIGINT, SIGTERM, ``duration_s``, an exception) it first commands the
autopilot's own hold mode, :meth:`Runtime.exit_hold`: PX4 Hold (AUTO.LOITER) and ArduCopter
BRAKE, by MAV_CMD_DO_SET_MODE, retried until acknowledged (3 x 0.5 s), streaming the position
hold meanwhile. This is MAVSDK's pattern (stop offboard, then Hold): without it ArduCopter
flies the last velocity for ``GUID_TIMEOUT`` (3 s) and PX4 for ``COM_OF_LOSS_T`` (1 s)
before its failsafe. A geofence breach (``geofence``, any policy) does the same and stands by.

Altitudes are above home: HOME_POSITION (asked for with MAV_CMD_REQUEST_MESSAGE), or the
position at arming when the autopilot sends none. LOCAL_POSITION_NED is relative to the EKF
origin, which need not be home.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from deploy import mavlink_io as mio
from deploy.commands import CommandSender
from deploy.flightlog import FlightLog
from deploy.planner import load_runtime_policy, parse_geofence
from deploy.policy import OnnxPolicy
from deploy.ranges import RangeFrame, RangeSource, make_range_source
from deploy.sensors import SensorState
from deploy.states import FLYING, TERMINAL, State, StateMachine
from mardpg_core.frames import (
    attitude_to_heading_climb,
    heading_to_yaw_ned,
    ned_to_sim,
    sim_to_ned,
    velocity_ned,
    yaw_ned_to_heading,
)
from mardpg_core.spec import build_observation, wrap_angle

log = logging.getLogger("mardpg.fly")

S = State
Clock = Callable[[], float]
# a HEARTBEAT (1 Hz on PX4 and ArduPilot) later than this means HEARTBEATs were lost
_HB_GAP_S = 1.5
# the deceleration the geofence assumes when it predicts where a setpoint would stop the vehicle:
# ArduCopter's WPNAV_ACCEL default, 250 cm/s^2 (PX4's MPC_ACC_HOR default, 3 m/s^2, stops sooner)
FENCE_BRAKE_M_S2 = 2.5
# the pose messages the runtime asks for at twice its decision rate (MAV_CMD_SET_MESSAGE_INTERVAL):
# ArduPilot's per-port defaults (SRn_EXTRA1 / SRn_POSITION) and PX4's "Normal" MAVLink mode send
# them slower than the 10 Hz the policy needs
_POSE_STREAMS = (mio.MSG_ID_ATTITUDE, mio.MSG_ID_LOCAL_POSITION_NED)
# set-up states in which the runtime asks for HOME_POSITION until it has one (altitudes above home)
_SETUP = frozenset(
    {State.WAIT_LINK, State.PREFLIGHT, State.SET_MODE, State.ARMING, State.CLIMB, State.TAKEOFF}
)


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
    geofence: str | None = None  # N0,E0,D0,N1,E1,D1 box (local NED, m): the fence, any policy
    reengage: bool = (
        False  # ask for OFFBOARD/GUIDED again after a failsafe that followed a link gap
    )
    range_sigma_m: float = 0.0  # the rangefinders' noise sigma, m, for memplan / the shield
    # hold when the commanded heading and ATTITUDE yaw differ by more than this, rad; None: the
    # spacing of the spec's ray columns (30 deg; see Runtime.yaw_error_max_rad)
    yaw_error_max_rad: float | None = None
    sensors: str = "mavlink"  # range source: mavlink | pointcloud (deploy.ranges.make_range_source)
    sensor_connect: str | None = None  # mavlink: a second link carrying DISTANCE_SENSOR
    cloud_topic: str = "points"  # pointcloud: ROS 2 PointCloud2 topic
    cloud_min_points: int = 1  # pointcloud: fewer points in a cloud = hold
    cloud_frame: str = (
        "flu"  # pointcloud: flu (base_link) | optical (a forward camera's optical frame)
    )
    extra: dict = field(default_factory=dict)


class Runtime:
    """The controller of one UAV: dispatcher, state machine and setpoints, ticked at ``now``.

    ``clock`` is the runtime's time base (monotonic seconds in flight; the simulator's clock
    in lock-step): every time it stores or compares comes from it or from the ``now`` its
    callers pass. ``ranges`` is the range source (default: the one
    ``cfg.sensors`` names, :func:`deploy.ranges.make_range_source`).
    """

    def __init__(
        self,
        cfg: FlyConfig,
        policy: OnnxPolicy | None = None,
        *,
        clock: Clock = time.monotonic,
        ranges: RangeSource | None = None,
    ):
        self.cfg = cfg
        self.clock = clock
        self.policy = policy or load_runtime_policy(
            cfg.model,
            cfg.shield,
            parse_geofence(cfg.geofence),
            cfg.arrival_radius_m,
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
                1 / self.period_s,
                1 / self.spec.step_dt_s,
                math.degrees(self.spec.max_steer_rad),
            )
        self.max_age_s = cfg.stale_periods * self.period_s
        self.drain_interval_s = min(0.01, self.period_s / 4)
        self.goal_ned = np.asarray(cfg.goal_ned_m, dtype=np.float64)
        if self.goal_ned.shape != (3,) or not np.all(np.isfinite(self.goal_ned)):
            raise ValueError(f"goal must be three finite numbers N,E,D in m, got {cfg.goal_ned_m}")
        self.start_alt_m = (
            cfg.start_alt_m if cfg.start_alt_m is not None else max(-float(self.goal_ned[2]), 1.0)
        )
        self.goal_sim = ned_to_sim(self.goal_ned)[None, :]
        # The velocity setpoint points along the commanded heading, the rays along the airframe's
        # (ATTITUDE yaw). Once the two differ by more than the spacing of the fan's ray columns the
        # vehicle flies where no ray looks along its path: the policy's picture is wrong.
        cols = np.sort(np.radians(np.asarray(self.spec.ray_yaw_deg, dtype=np.float64)))
        spacing = float(np.diff(cols).min()) if cols.size > 1 else self.spec.max_steer_rad
        self.yaw_error_max_rad = (
            cfg.yaw_error_max_rad if cfg.yaw_error_max_rad is not None else spacing
        )
        if not (math.isfinite(self.yaw_error_max_rad) and self.yaw_error_max_rad > 0):
            raise ValueError(f"yaw_error_max_rad must be > 0 rad, got {self.yaw_error_max_rad}")
        self.fence = parse_geofence(cfg.geofence)  # (lo, hi) in the sim frame, or None
        if ranges is None:
            ranges = make_range_source(cfg, self.spec)
        self.sensors = SensorState(self.spec, ranges)
        self.ranges = self.sensors.ranges
        if self.ranges.n_rays != self.spec.n_rays:
            raise ValueError(
                f"range source delivers {self.ranges.n_rays} rays, the model's spec "
                f"{self.spec.hash()} needs {self.spec.n_rays}"
            )
        self.conn = mio.connect(
            cfg.connect,
            source_system=cfg.target_sysid,
            source_component=mio.MAV_COMP_ID_ONBOARD_COMPUTER,
            signing_key=cfg.signing_key,
        )
        self.conn.first_byte = False  # never let a stray first datagram switch the protocol
        serial = mio.parse_serial(cfg.connect)
        if serial is not None:
            need = mio.serial_budget(
                self.spec.n_rays, 1 / self.period_s, cfg.signing_key is not None
            )
            if serial[1] / 10 < need:  # 8N1: 10 bits a byte
                log.warning(
                    "serial link at %d baud carries %.0f B/s; %d rays at %.0f Hz need %.0f B/s: "
                    "readings will go stale and the runtime will hold (use 921600 baud)",
                    serial[1],
                    serial[1] / 10,
                    self.spec.n_rays,
                    1 / self.period_s,
                    need,
                )
        self.mav = self.conn.mav
        self.commands = CommandSender(self.mav, cfg.target_sysid)
        self.flog = FlightLog(cfg.log_dir, cfg.log_stem)
        self.dispatch = {
            "HEARTBEAT": self._on_heartbeat,
            "ATTITUDE": self.sensors.on_attitude,
            "LOCAL_POSITION_NED": self.sensors.on_local_position,
            "ODOMETRY": self.sensors.on_odometry,
            "HOME_POSITION": self.sensors.on_home_position,
            "COMMAND_ACK": self.commands.on_ack,
            "STATUSTEXT": self._on_statustext,
            **self.ranges.handlers(),
        }
        self.counts = {
            "foreign_sysid": 0,
            "received": 0,
            "missed_periods": 0,
            "ticks": 0,
            "command_retries": 0,
        }
        self.hold_reasons: dict[str, int] = {}  # ticks held for an invalid range frame / yaw error
        self.t0 = clock()
        self.sm = StateMachine(self.t0, self.flog.transition)
        self.resume_state = S.POLICY
        self.autopilot = cfg.autopilot
        self.heading = 0.0
        self.climb = 0.0
        self.hold_yaw = 0.0
        self.hold_pos_ned: np.ndarray | None = None
        self.hold_latch_ned: np.ndarray | None = None  # where the current hold began
        self.last_pos_ned: np.ndarray | None = None  # the last finite LOCAL_POSITION_NED
        self.arm_d_m: float | None = None  # LOCAL_POSITION_NED D at arming (home when none is sent)
        self.standby_until_handback = False  # STANDBY entered in OFFBOARD: wait for a mode change
        self.exit_hold_sent = False
        self.climb_xy: np.ndarray | None = None
        # ATTITUDE, LOCAL_POSITION_NED rates: (command, message id); then HOME_POSITION until it
        # comes
        self.requests = [(mio.MAV_CMD_SET_MESSAGE_INTERVAL, m) for m in _POSE_STREAMS]
        # (time sent, commanded heading) of the last few setpoints: the yaw error compares ATTITUDE
        # with the command the vehicle was executing when it sent it (a lost ATTITUDE is older)
        self._cmd_hist: list[tuple[float, float]] = []
        # offboard-loss failsafe vs pilot: when the runtime last saw the link fail (stale pose,
        # LINK_LOST, a HEARTBEAT gap) and when a HEARTBEAT last confirmed armed + OFFBOARD/GUIDED
        self.link_suspect_t = -math.inf
        self.offboard_hb_t = -math.inf
        self.reengage_to = S.POLICY
        self.reengage_stream_t = -math.inf
        self.next_hb_t = self.t0
        self.arrived_at: np.ndarray | None = None
        self.exit_code: int | None = None
        self.exit_reason = ""
        self._frame: RangeFrame | None = None
        self.yaw_error_rad = (
            math.nan
        )  # commanded heading - ATTITUDE heading at the last POLICY tick
        self._sp = (math.nan,) * 4
        self._last_action = (math.nan, math.nan)
        self._handlers: dict[State, Callable[[float], None]] = {
            S.WAIT_LINK: self._tick_wait_link,
            S.PREFLIGHT: self._tick_preflight,
            S.SET_MODE: self._tick_set_mode,
            S.ARMING: self._tick_arming,
            S.CLIMB: self._tick_climb,
            S.TAKEOFF: self._tick_takeoff,
            S.POLICY: self._tick_policy,
            S.HOLD: self._tick_hold,
            S.ARRIVED: self._tick_arrived,
            S.LANDING: self._tick_landing,
            S.LINK_LOST: self.send_hold,
            S.STANDBY: self._tick_standby,
            S.REENGAGE: self._tick_reengage,
        }

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> State:
        return self.sm.state

    @property
    def reason(self) -> str:
        return self.sm.reason

    @property
    def state_t(self) -> float:
        return self.sm.since

    def set_state(self, new: State, reason: str, now: float) -> None:
        self.sm.to(new, reason, now)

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
        else:
            self.standby_until_handback = False  # the mode changed: a hand-back may follow

    def _on_statustext(self, m, now: float) -> None:
        log.info("autopilot: %s", getattr(m, "text", ""))

    def drain(self, now: float) -> None:
        """Dispatch every message already received (and whatever the range source's own transport
        has)."""
        for msg in mio.drain(self.conn):
            self.handle(msg, now)
        self.ranges.poll(now)

    def range_frame(self, now: float) -> RangeFrame:
        """This tick's range frame (read once per tick: nothing arrives while a tick runs)."""
        if self._frame is None:
            self._frame = self.ranges.read(now, self.max_age_s)
        return self._frame

    def _range_fault(self, now: float) -> str | None:
        f = self.range_frame(now)
        if f.valid:
            return None
        self.hold_reasons[f.key] = self.hold_reasons.get(f.key, 0) + 1
        return f.reason

    def _input_fault(self, now: float) -> str | None:
        s = self.sensors
        return (
            s.link_fault(now, self.cfg.link_timeout_s)
            or s.pose_fault(now, self.max_age_s)
            or self._range_fault(now)
        )

    def _pose_stale(self, now: float) -> bool:
        # only the autopilot's own streams tell of the link: a dead rangefinder is not a link gap
        return self.sensors.pose_stale(now, self.max_age_s)

    # ------------------------------------------------------------------ outbound
    def _t(self, now: float) -> float:
        return now - self.t0

    def command(self, cmd: int, *params: float, now: float) -> None:
        """Send COMMAND_LONG ``cmd``; retried until ACKed
        (:class:`deploy.commands.CommandSender`)."""
        self.commands.send(cmd, *params, now=now)

    def command_every(self, cmd: int, *params: float, now: float, every_s: float = 1.0) -> None:
        self.commands.send_every(cmd, *params, now=now, every_s=every_s)

    def send_velocity(
        self, vel_ned: np.ndarray, yaw_rad: float, now: float, hold: bool = False
    ) -> None:
        if not hold:
            self.hold_latch_ned = None  # flying again: the next hold holds where it begins
        self.mav.set_position_target_local_ned_send(
            int(self._t(now) * 1000) & 0xFFFFFFFF,
            self.cfg.target_sysid,
            mio.MAV_COMP_ID_AUTOPILOT1,
            mio.MAV_FRAME_LOCAL_NED,
            mio.TYPE_MASK_VEL_YAW,
            0.0,
            0.0,
            0.0,
            float(vel_ned[0]),
            float(vel_ned[1]),
            float(vel_ned[2]),
            0.0,
            0.0,
            0.0,
            float(yaw_rad),
            0.0,
        )
        self._sp = (float(vel_ned[0]), float(vel_ned[1]), float(vel_ned[2]), float(yaw_rad))

    def send_position(self, pos_ned: np.ndarray, yaw_rad: float, now: float) -> None:
        self.mav.set_position_target_local_ned_send(
            int(self._t(now) * 1000) & 0xFFFFFFFF,
            self.cfg.target_sysid,
            mio.MAV_COMP_ID_AUTOPILOT1,
            mio.MAV_FRAME_LOCAL_NED,
            mio.TYPE_MASK_POS_YAW,
            float(pos_ned[0]),
            float(pos_ned[1]),
            float(pos_ned[2]),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            float(yaw_rad),
            0.0,
        )
        self._sp = (0.0, 0.0, 0.0, float(yaw_rad))

    def send_hold(self, now: float) -> None:
        """Position hold where this hold began (the last finite position), at the current yaw (the
        last finite one if ATTITUDE is bad); zero velocity while no position was ever finite.

        The position is latched at the first hold after a flying setpoint, so a hold that the
        runtime re-enters tick after tick (a policy that keeps failing) stays at one place.
        While the autopilot is not flying our setpoints (disarmed, another mode: a pilot may be
        moving it) the hold follows the vehicle, so a hand-back starts where it is."""
        s = self.sensors
        if math.isfinite(s.yaw_rad):
            self.hold_yaw = s.yaw_rad
        if np.all(np.isfinite(s.pos_ned)):
            self.last_pos_ned = s.pos_ned.copy()
        if not (s.armed and self.in_offboard()):
            self.hold_latch_ned = None
        if self.hold_latch_ned is None and self.last_pos_ned is not None:
            self.hold_latch_ned = self.last_pos_ned  # the autopilot's estimate still holds it
        if self.hold_latch_ned is None:
            self.send_velocity(np.zeros(3), self.hold_yaw, now, hold=True)
        else:
            self.send_position(self.hold_latch_ned, self.hold_yaw, now)

    # ------------------------------------------------------------------ helpers
    @property
    def px4(self) -> bool:
        return self.autopilot == "px4"

    @property
    def offboard_mode(self) -> int:
        return mio.PX4_OFFBOARD if self.px4 else mio.AP_COPTER_GUIDED

    @property
    def offboard_name(self) -> str:
        return "OFFBOARD" if self.px4 else "GUIDED"

    def in_offboard(self) -> bool:
        return self.sensors.custom_mode == self.offboard_mode

    def _reset_policy_state(self) -> None:
        self.policy.reset_n(self.cfg.uav_index + 1)
        self._cmd_hist.clear()
        yaw = self.sensors.yaw_rad if math.isfinite(self.sensors.yaw_rad) else self.hold_yaw
        self.heading = float(yaw_ned_to_heading(yaw))
        self.climb = 0.0

    def measured_heading_climb(self) -> tuple[float, float]:
        """The airframe's heading and climb in the simulator frame, from ATTITUDE yaw and pitch
        (the climb clipped to the spec's ±max_climb, the range the policy was trained on)."""
        h, c = attitude_to_heading_climb(self.sensors.yaw_rad, self.sensors.pitch_rad)
        mc = self.spec.max_climb_rad
        return h, min(max(c, -mc), mc)

    def _enter_fault(self, state: State, reason: str, now: float) -> None:
        if self.state not in (S.HOLD, S.LINK_LOST):
            self.resume_state = self.state
        self.policy.reset_n(self.cfg.uav_index + 1)
        self.set_state(state, reason, now)
        self.send_hold(now)

    def fail(self, reason: str, now: float) -> None:
        self.set_state(S.FAILED, reason, now)
        self.exit_code = 2

    # ------------------------------------------------------------------ the tick
    def tick(self, now: float, late_s: float = 0.0, wall_start: float | None = None) -> None:
        """One control period at ``now``; ``wall_start`` (monotonic) times it for the flight log."""
        wall_start = time.monotonic() if wall_start is None else wall_start
        self.counts["ticks"] += 1
        self._sp = (math.nan,) * 4
        self._last_action = (math.nan, math.nan)
        self._frame = None
        self.yaw_error_rad = math.nan
        s = self.sensors
        if np.isfinite(s.pos_ned).all():
            self.last_pos_ned = s.pos_ned.copy()
        if now >= self.next_hb_t:
            self.mav.heartbeat_send(
                mio.MAV_TYPE_ONBOARD_CONTROLLER,
                mio.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mio.MAV_STATE_ACTIVE,
            )
            self.next_hb_t = now + 1.0
        self.commands.retry(now)
        self.counts["command_retries"] = self.commands.retries
        link = s.link_fault(now, self.cfg.link_timeout_s)
        st = self.state
        if st not in TERMINAL and link is None:
            self._request_streams(now)
        if st is S.WAIT_LINK:
            self._tick_wait_link(now)
        elif st in TERMINAL:
            pass
        else:
            if link is not None:
                if st is not S.LINK_LOST:
                    self._enter_fault(S.LINK_LOST, link, now)
                else:
                    self.send_hold(now)
            elif st is S.LINK_LOST:
                if self.resume_state in (S.POLICY, S.CLIMB, S.ARRIVED, S.HOLD):
                    self.set_state(S.HOLD, "HEARTBEAT back", now)
                    self._tick_hold(now)
                else:
                    self.set_state(self.resume_state, "HEARTBEAT back", now)
                    self.send_hold(now)
            elif st in FLYING and (not s.armed or not self.in_offboard()):
                self._left_offboard(now)
            else:
                self._handlers[st](now)
            if self.state is S.LINK_LOST or (self.state is S.HOLD and self._pose_stale(now)):
                # inputs are not arriving: our setpoints may not be arriving either
                self.link_suspect_t = now
        # the latency ends with the setpoint out; the log row is bookkeeping after it
        self._log_row(now, late_s, time.monotonic() - wall_start)

    def _left_offboard(self, now: float) -> None:
        """The autopilot is no longer armed in OFFBOARD/GUIDED: failsafe (re-engage) or pilot (stand
        by)."""
        s = self.sensors
        name = self.offboard_name
        mode = "disarmed" if not s.armed else f"custom_mode {s.custom_mode}"
        if self.cfg.reengage and s.armed and self.link_suspect_t >= self.offboard_hb_t:
            # the link failed since the last HEARTBEAT that showed OFFBOARD: the autopilot's
            # setpoint-loss failsafe (PX4 COM_OF_LOSS_T), not a pilot; ask for the mode again
            self.reengage_to = self.resume_state if self.state is S.HOLD else self.state
            self.reengage_stream_t = now
            self.set_state(
                S.REENGAGE,
                f"autopilot left {name} ({mode}) after a link fault "
                f"(setpoint-loss failsafe): streaming setpoints, then {name} again",
                now,
            )
            self.send_hold(now)
            return
        why = (
            ""
            if self.cfg.reengage or self.link_suspect_t < self.offboard_hb_t
            else " (no --reengage)"
        )
        self.set_state(S.STANDBY, f"autopilot left {name} ({mode}){why}; runtime stands by", now)
        self.send_hold(now)

    def _request_streams(self, now: float) -> None:
        """Ask the autopilot for ATTITUDE and LOCAL_POSITION_NED every half decision period, then
        for HOME_POSITION once.

        One request of a kind in flight at a time: a COMMAND_ACK names the command, not the
        message. An autopilot that refuses (or never answers) is warned about and flown as it
        streams (without HOME_POSITION, altitudes are above the position at arming)."""
        if self.requests:
            if not self.commands.in_flight(self.requests[0][0]):
                cmd, msg_id = self.requests.pop(0)
                self.command(cmd, msg_id, round(self.period_s / 2 * 1e6), now=now)
            return
        if not math.isfinite(self.sensors.home_t) and self.state in _SETUP:
            # the ACK and the message travel apart: ask again (every 1 s) until HOME_POSITION
            # arrives
            self.command_every(mio.MAV_CMD_REQUEST_MESSAGE, mio.MSG_ID_HOME_POSITION, now=now)

    # ------------------------------------------------------------------ set-up states
    def _tick_wait_link(self, now: float) -> None:
        s = self.sensors
        refusal = self.ranges.refusal()
        if refusal is not None:
            self.fail(f"sensor layout mismatch: {refusal}", now)
            return
        ready = (
            s.link_fault(now, self.cfg.link_timeout_s) is None
            and s.pose_fault(now, self.max_age_s) is None
            and self.ranges.missing() is None
        )
        if ready:
            ap = {mio.MAV_AUTOPILOT_PX4: "px4", mio.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(
                s.hb_autopilot
            )
            if self.autopilot == "auto":
                if ap is None:
                    self.fail(
                        f"HEARTBEAT autopilot {s.hb_autopilot} is neither PX4 (12) nor "
                        "ArduPilot (3); pass --autopilot",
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
                S.PREFLIGHT,
                f"{self.autopilot} sysid {self.cfg.target_sysid}, {self.cfg.sensors} "
                f"ranges fill the {self.spec.n_rays} rays of spec {self.spec.hash()}",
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
            rays = self.ranges.missing()
            if rays is not None:
                missing.append(rays)
            self.fail(
                f"no {', '.join(missing)} from system {self.cfg.target_sysid} within "
                f"{self.cfg.setup_timeout_s:.0f} s",
                now,
            )

    def _tick_preflight(self, now: float) -> None:
        self.send_hold(now)  # PX4 needs the setpoint stream before it accepts OFFBOARD
        wait = self.cfg.preflight_stream_s if self.px4 else 0.0
        if now - self.state_t >= wait:
            self.set_state(S.SET_MODE, self.offboard_name, now)
            self._request_mode(now)

    def _request_mode(self, now: float) -> None:
        """DO_SET_MODE OFFBOARD (PX4) / GUIDED (ArduPilot), unless one is in flight or was sent < 1
        s ago."""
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
            self.set_state(S.ARMING, "", now)
            if not self.sensors.armed:
                self.command_every(mio.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now, every_s=1.5)
        elif now - self.state_t > self.cfg.step_timeout_s:
            self.fail(
                f"the autopilot did not enter {self.offboard_name} within "
                f"{self.cfg.step_timeout_s:.0f} s",
                now,
            )
        else:
            self._request_mode(now)

    def _tick_arming(self, now: float) -> None:
        s = self.sensors
        if s.armed:
            self.climb_xy = s.pos_ned[:2].copy()
            self.arm_d_m = float(s.pos_ned[2])
            if not np.isfinite(s.home_ned[2]):
                log.warning(
                    "no HOME_POSITION from the autopilot: altitudes are above the "
                    "position at arming (D %.2f m)",
                    self.arm_d_m,
                )
            if self.px4:
                self.set_state(S.CLIMB, f"to {self.start_alt_m:.1f} m", now)
                self._tick_climb(now)
            else:
                self.set_state(S.TAKEOFF, f"to {self.start_alt_m:.1f} m", now)
                self._request_takeoff(now)
            return
        self.send_hold(now)
        if now - self.state_t > self.cfg.step_timeout_s:
            self.fail(f"the autopilot did not arm within {self.cfg.step_timeout_s:.0f} s", now)
        else:
            self.command_every(mio.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now, every_s=1.5)

    def home_d_m(self) -> float:
        """D of home in the local frame: HOME_POSITION, else the position at arming, else 0."""
        d = float(self.sensors.home_ned[2])
        if math.isfinite(d):
            return d
        return self.arm_d_m if self.arm_d_m is not None else 0.0

    def altitude_m(self) -> float:
        """Height above home, m."""
        return self.home_d_m() - float(self.sensors.pos_ned[2])

    def _altitude_reached(self) -> bool:
        return abs(self.altitude_m() - self.start_alt_m) < 0.3

    def _start_policy(self, now: float, reason: str) -> None:
        self._reset_policy_state()
        self.set_state(S.POLICY, reason, now)
        self._tick_policy(now)

    def _tick_climb(self, now: float) -> None:
        s = self.sensors
        bad = s.pose_fault(now, self.max_age_s)
        if bad is not None:
            self._enter_fault(S.HOLD, bad, now)
            return
        if self._altitude_reached():
            self._start_policy(now, f"at start altitude {self.start_alt_m:.1f} m")
            return
        v = np.zeros(3)
        v[:2] = np.clip(1.0 * (self.climb_xy - s.pos_ned[:2]), -1.0, 1.0)
        v[2] = float(
            np.clip(
                1.0 * (self.home_d_m() - self.start_alt_m - s.pos_ned[2]),
                -self.cfg.climb_speed_m_s,
                self.cfg.climb_speed_m_s,
            )
        )
        self.send_velocity(v, self.hold_yaw, now)

    def _request_takeoff(self, now: float) -> None:
        self.command_every(
            mio.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.start_alt_m, now=now, every_s=1.5
        )

    def _tick_takeoff(self, now: float) -> None:
        # ArduCopter flies NAV_TAKEOFF itself; velocity setpoints now would cancel it
        if self._altitude_reached():
            self._start_policy(now, f"at start altitude {self.start_alt_m:.1f} m")
        elif now - self.state_t > 30.0:
            self.fail("takeoff did not reach the start altitude within 30 s", now)
        elif self.commands.results.get(mio.MAV_CMD_NAV_TAKEOFF) != mio.MAV_RESULT_ACCEPTED:
            self._request_takeoff(now)  # neither the command nor its ACK got through yet

    # ------------------------------------------------------------------ flying states
    def _tick_hold(self, now: float) -> None:
        s = self.sensors
        fault = s.pose_fault(now, self.max_age_s)
        if fault is None and self.resume_state in (S.POLICY, S.HOLD):
            fault = self._range_fault(now)
        if fault is not None:
            if fault != self.reason:
                self.set_state(S.HOLD, fault, now)
            self.send_hold(now)
            return
        if self.resume_state is S.CLIMB:
            self.set_state(S.CLIMB, "inputs sound again", now)
            self._tick_climb(now)
        elif self.resume_state is S.ARRIVED:
            self.set_state(S.ARRIVED, "inputs sound again", now)
            self._tick_arrived(now)
        else:
            self._start_policy(now, "inputs sound again")

    def _tick_reengage(self, now: float) -> None:
        """After the offboard-loss failsafe: stream hold setpoints on a sound link, then ask for the
        mode."""
        s = self.sensors
        self.send_hold(now)
        if not s.armed:
            self.set_state(S.STANDBY, "disarmed while re-engaging; runtime stands by", now)
        elif self.in_offboard():
            self.resume_state = self.reengage_to
            self.set_state(S.HOLD, f"{self.offboard_name} re-engaged", now)
        elif now - self.state_t > self.cfg.reengage_timeout_s:
            self.set_state(
                S.STANDBY,
                f"{self.offboard_name} not re-engaged within "
                f"{self.cfg.reengage_timeout_s:.0f} s; runtime stands by",
                now,
            )
        elif s.pose_fault(now, self.max_age_s) is not None:
            self.reengage_stream_t = now  # the link is still bad: the pre-stream starts over
        elif now - self.reengage_stream_t >= (self.cfg.preflight_stream_s if self.px4 else 0.0):
            self._request_mode(now)

    def _tick_standby(self, now: float) -> None:
        s = self.sensors
        self.send_hold(now)  # keeps the stream alive so a pilot can hand back OFFBOARD
        if s.armed and self.in_offboard() and not self.standby_until_handback:
            self.resume_state = S.POLICY
            self.set_state(S.HOLD, "autopilot back in offboard control", now)

    def _tick_policy(self, now: float) -> None:
        s = self.sensors
        fault = self._input_fault(now)
        if fault is not None:
            self._enter_fault(S.HOLD, fault, now)
            return
        pos_sim = ned_to_sim(s.pos_ned)[None, :]
        if float(np.linalg.norm(self.goal_sim[0] - pos_sim[0])) <= self.cfg.arrival_radius_m:
            self.arrived_at = s.pos_ned.copy()
            self.hold_pos_ned = s.pos_ned.copy()
            self.hold_yaw = s.yaw_rad
            self.set_state(S.ARRIVED, f"within {self.cfg.arrival_radius_m:.1f} m of the goal", now)
            if self.cfg.land:
                self._land(now)
            else:
                self.send_position(self.hold_pos_ned, self.hold_yaw, now)
            return
        # the observation is the airframe's attitude, where the rays point; not what was commanded
        heading_m, climb_m = self.measured_heading_climb()
        self.yaw_error_rad = float(wrap_angle(self._commanded_at(s.att_t) - heading_m))
        if abs(self.yaw_error_rad) > self.yaw_error_max_rad:
            self.hold_reasons["yaw_error"] = self.hold_reasons.get("yaw_error", 0) + 1
            self._enter_fault(
                S.HOLD,
                f"yaw error {math.degrees(self.yaw_error_rad):.0f} deg "
                f"(commanded heading vs ATTITUDE) exceeds "
                f"{math.degrees(self.yaw_error_max_rad):.0f} deg",
                now,
            )
            return
        try:
            obs = build_observation(
                np.array([heading_m]),
                np.array([climb_m]),
                self.range_frame(now).range_m[None, :],
                pos_sim,
                self.goal_sim,
                self.spec,
            )
        except ValueError as e:
            self._enter_fault(S.HOLD, f"observation refused: {e}", now)
            return
        if getattr(self.policy, "needs_pose", False):  # memplan / the shield: deploy.planner
            ids = np.array([self.cfg.uav_index])
            a = self.policy.step(obs, ids, pos_m=pos_sim, goal_m=self.goal_sim)[0]
        elif hasattr(self.policy, "step_one"):
            a = self.policy.step_one(obs, self.cfg.uav_index)
        else:
            a = self.policy.step(obs, np.array([self.cfg.uav_index]))[0]
        a = a.astype(np.float64)
        self._last_action = (float(a[0]), float(a[1]))
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
            self._enter_fault(
                S.HOLD, f"policy output {a.tolist()} is not a finite action in [-1, 1]", now
            )
            return
        sp = self.spec
        # equation (1) from where the airframe is: a lagging vehicle is never steered further ahead
        # of itself than one step
        self.heading = float(wrap_angle(heading_m + a[0] * sp.max_steer_rad))
        self.climb = float(
            np.clip(climb_m + a[1] * sp.max_steer_rad, -sp.max_climb_rad, sp.max_climb_rad)
        )
        vel = velocity_ned(self.heading, self.climb, sp.speed_m_s)
        breach = self._fence_breach(s.pos_ned, vel)
        if breach is not None:
            self._fence_stop(breach, now)
            return
        self.send_velocity(vel, float(heading_to_yaw_ned(self.heading)), now)
        self._cmd_hist.append((now, self.heading))
        if len(self._cmd_hist) > 8:
            del self._cmd_hist[0]

    def _commanded_at(self, t: float) -> float:
        """The heading commanded last before ``t`` (the last one if none is that old)."""
        for ts, h in reversed(self._cmd_hist):
            if ts < t:
                return h
        return self.heading

    def _fence_breach(self, pos_ned: np.ndarray, vel_ned: np.ndarray) -> str | None:
        """Why flying ``vel_ned`` from ``pos_ned`` would leave the fence (None: it stays inside).

        The point checked is where the vehicle would stop if it braked after one more period:
        ``pos + v (period + |v| / (2 FENCE_BRAKE_M_S2))``."""
        if self.fence is None:
            return None
        lo, hi = self.fence
        speed = float(np.linalg.norm(vel_ned))
        stop = ned_to_sim(pos_ned + vel_ned * (self.period_s + speed / (2 * FENCE_BRAKE_M_S2)))
        here = ned_to_sim(pos_ned)
        for p, what in ((here, "is"), (stop, "would stop")):
            if np.any(p < lo) or np.any(p > hi):
                return (
                    f"geofence: the vehicle {what} outside the fence at NED "
                    f"{np.round(sim_to_ned(p), 1).tolist()} m"
                )
        return None

    def _fence_stop(self, reason: str, now: float) -> None:
        """A geofence breach: the autopilot's hold mode, and stand by until a pilot hands back."""
        self.policy.reset_n(self.cfg.uav_index + 1)
        self._command_hold_mode(now)
        self.standby_until_handback = True
        self.set_state(S.STANDBY, reason + "; autopilot commanded to hold, runtime stands by", now)
        self.send_hold(now)

    def _tick_arrived(self, now: float) -> None:
        s = self.sensors
        bad = s.pose_fault(now, self.max_age_s)
        if bad is not None:
            self._enter_fault(S.HOLD, bad, now)
            return
        if self.hold_pos_ned is None:
            self.hold_pos_ned = s.pos_ned.copy()
        self.send_position(self.hold_pos_ned, self.hold_yaw, now)

    def _land(self, now: float) -> None:
        self.set_state(S.LANDING, "", now)
        base = mio.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mio.MAV_MODE_FLAG_SAFETY_ARMED
        if self.px4:
            self.command(
                mio.MAV_CMD_DO_SET_MODE, base, mio.PX4_MAIN_AUTO, mio.PX4_SUB_LAND, now=now
            )
        else:
            self.command(mio.MAV_CMD_DO_SET_MODE, base, mio.AP_COPTER_LAND, now=now)

    def _command_hold_mode(self, now: float) -> None:
        """DO_SET_MODE to the autopilot's position hold: PX4 Hold (AUTO.LOITER), ArduCopter
        BRAKE."""
        base = mio.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mio.MAV_MODE_FLAG_SAFETY_ARMED
        if self.px4:
            self.command(
                mio.MAV_CMD_DO_SET_MODE, base, mio.PX4_MAIN_AUTO, mio.PX4_SUB_LOITER, now=now
            )
        else:
            self.command(mio.MAV_CMD_DO_SET_MODE, base, mio.AP_COPTER_BRAKE, now=now)

    def in_control(self) -> bool:
        """The runtime flies the vehicle: armed in OFFBOARD/GUIDED (last HEARTBEAT), not standing
        by."""
        return (
            self.sensors.armed
            and self.in_offboard()
            and self.state not in (S.WAIT_LINK, S.STANDBY, S.LANDING, S.LANDED, S.FAILED)
        )

    def exit_hold(self, wait_s: float = 1.5, clock: Clock = time.monotonic) -> bool:
        """Before the link closes: command the autopilot's hold mode if the runtime is flying.

        The command is retried (3 x 0.5 s) for up to ``wait_s`` of ``clock`` while the link is
        drained and the position hold streamed; done when the ACK accepts it or a HEARTBEAT
        shows the mode left OFFBOARD/GUIDED. Returns whether a hold was commanded."""
        if not self.in_control():
            return False
        t = self._exit_now()
        log.warning(
            "t=%7.2fs exit while flying: commanding %s",
            self._t(t),
            "Hold (AUTO.LOITER)" if self.px4 else "BRAKE",
        )
        self.flog.transition(
            self._t(t),
            self.state.value,
            "EXIT_HOLD",
            "PX4 Hold" if self.px4 else "ArduCopter BRAKE",
        )
        self.exit_hold_sent = True
        self.send_hold(t)
        self.commands.results.pop(mio.MAV_CMD_DO_SET_MODE, None)  # the OFFBOARD request's ACK
        self._command_hold_mode(t)
        self.counts["exit_hold"] = 1
        w_end = clock() + wait_s
        while clock() < w_end:
            time.sleep(min(0.02, max(0.0, w_end - clock())))
            t = self._exit_now()
            self.drain(t)
            if not self.commands.in_flight(mio.MAV_CMD_DO_SET_MODE):
                ok = self.commands.results.get(mio.MAV_CMD_DO_SET_MODE) == mio.MAV_RESULT_ACCEPTED
                if ok or not self.in_offboard():
                    break
            self.commands.retry(t)
            self.send_hold(t)
        self.counts["command_retries"] = self.commands.retries
        return True

    def _exit_now(self) -> float:
        # the runtime's time at exit: its clock, never behind the last tick's ``now``
        return max(self.clock(), self.state_t)

    def _tick_landing(self, now: float) -> None:
        if not self.sensors.armed:
            self.set_state(S.LANDED, "disarmed on the ground", now)
            self.exit_code = 0

    # ------------------------------------------------------------------ log and exit
    def _log_row(self, now: float, late_s: float, latency_s: float) -> None:
        s = self.sensors
        r = self.range_frame(now).range_m
        pos = s.pos_ned
        finite_r = r[np.isfinite(r)]
        self.flog.row(
            {
                "t_s": self._t(now),
                "state": self.state.value,
                "reason": self.reason if self.state_t == now else "",
                "pos_n_m": float(pos[0]),
                "pos_e_m": float(pos[1]),
                "pos_d_m": float(pos[2]),
                "yaw_rad": float(s.yaw_rad),
                "range_min_m": float(finite_r.min()) if finite_r.size else math.nan,
                "range_mean_m": float(finite_r.mean()) if finite_r.size else math.nan,
                "goal_dist_m": float(np.linalg.norm(self.goal_ned - pos)),
                "heading_rad": self.heading,
                "climb_rad": self.climb,
                "yaw_error_rad": self.yaw_error_rad,
                "action_steer": self._last_action[0],
                "action_climb": self._last_action[1],
                "sp_vn_m_s": self._sp[0],
                "sp_ve_m_s": self._sp[1],
                "sp_vd_m_s": self._sp[2],
                "sp_yaw_rad": self._sp[3],
                "latency_us": latency_s * 1e6,
                "late_us": late_s * 1e6,
            }
        )

    def _policy_kind(self) -> str:
        kind = "LSTM" if self.policy.recurrent else "feed-forward"
        planner = getattr(self.policy, "metadata", {}).get("planner")
        if planner == "memplan":
            return "memplan planner"
        return kind + (" under memplan's shield" if planner == "memplan-shield" else "")

    def log_start(self) -> None:
        log.info(
            "fly: model %s (spec %s, %s), goal NED %s m, start altitude %.1f m, %.1f Hz on %s",
            self.cfg.model,
            self.spec.hash(),
            self._policy_kind(),
            self.goal_ned.tolist(),
            self.start_alt_m,
            1 / self.period_s,
            self.cfg.connect,
        )

    def run(self) -> int:
        """Fly on the monotonic clock until done, ``duration_s`` or an exception
        (:func:`run_realtime`)."""
        return run_realtime(self)

    def close(self) -> None:
        if hasattr(self.policy, "vetoes"):
            self.counts["shield_vetoes"] = int(self.policy.vetoes)
            self.counts["shield_decisions"] = int(self.policy.decisions)
        self.counts.update(self.ranges.stats())
        if self.hold_reasons:
            self.counts["hold_reasons"] = dict(sorted(self.hold_reasons.items()))
        summary = {
            "model": str(self.cfg.model),
            "spec_hash": self.spec.hash(),
            "autopilot": self.autopilot,
            "goal_ned_m": self.goal_ned.tolist(),
            "rate_hz": 1 / self.period_s,
            "final_state": self.state.value,
            "final_reason": self.exit_reason or self.reason,
            "arrived_at_ned_m": None if self.arrived_at is None else self.arrived_at.tolist(),
            "counts": self.counts,
            "ignored_sensor_ids": sorted(getattr(self.ranges, "ignored_ids", ())),
            "model_metadata": {
                k: v for k, v in self.policy.metadata.items() if k != "train_config"
            },
        }
        self.flog.close(summary)
        close = getattr(self.ranges, "close", None)
        if close is not None:
            close()  # the source's own transport (a second link, the DDS reader)
        try:
            self.conn.close()
        except OSError:
            pass


def run_realtime(
    rt: Runtime, clock: Clock | None = None, sleep: Callable[[float], None] = time.sleep
) -> int:
    """The flight loop: tick ``rt`` every ``rt.period_s`` of ``clock`` until it is done.

    ``clock`` defaults to the runtime's own (``time.monotonic`` in flight). Between
    deadlines the link is drained every ``rt.drain_interval_s``; a tick that finds its
    deadline already passed is late by that much (logged), and periods missed entirely are
    counted and skipped, never made up. Ends at ``duration_s``, when the runtime sets an exit
    code (landed, failed), or on an exception; the runtime is closed in every case.
    """
    clock = clock or rt.clock
    rt.log_start()
    t_end = rt.t0 + rt.cfg.duration_s if rt.cfg.duration_s > 0 else math.inf
    deadline = clock()
    try:
        while rt.exit_code is None:
            now = clock()
            if now >= t_end:
                break
            if now >= deadline:
                late = now - deadline
                rt.drain(now)
                rt.tick(now, late, wall_start=now if clock is time.monotonic else None)
                deadline += rt.period_s
                after = clock()
                if after > deadline:
                    missed = int((after - deadline) / rt.period_s) + 1
                    rt.counts["missed_periods"] += missed
                    deadline += missed * rt.period_s
                continue
            # drain in small batches rather than on every datagram: 25 rangefinders at 20 Hz
            # would otherwise wake us ~550 times a second; at the deadline few are pending
            sleep(min(deadline - now, rt.drain_interval_s))
            rt.drain(clock())
    finally:
        try:
            rt.exit_hold(clock=clock)
        finally:
            rt.close()
    return rt.exit_code or 0
