"""The runtime's view of the vehicle: latest inputs with arrival times, and the checks on them.

Every input keeps the time it arrived (the runtime's clock). :meth:`SensorState.fault` says,
at a control tick, why the inputs must not be fed to the policy (no HEARTBEAT, stale or
non-finite pose, a range frame its :class:`deploy.ranges.RangeSource` marks invalid) or
returns None when they are sound. The range readings themselves come from the range
source :attr:`SensorState.ranges` (the runtime's default:
:class:`deploy.distance_sensors.MavlinkRangeSource`, built by
:func:`deploy.ranges.make_range_source`).
"""

from __future__ import annotations

import math

import numpy as np

from deploy import mavlink_io as mio
from deploy.ranges import RangeSource
from mardpg_core.spec import Spec


class SensorState:
    """Latest HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED (or ODOMETRY), HOME_POSITION; the range
    source."""

    def __init__(self, spec: Spec, ranges: RangeSource):
        self.spec = spec
        self.ranges = ranges
        self.hb_t = -math.inf
        self.hb_autopilot: int | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.att_t = -math.inf
        self.yaw_rad = math.nan
        self.pitch_rad = math.nan
        self.lpos_t = -math.inf
        self.pos_ned = np.full(3, np.nan)
        self.vel_ned = np.full(3, np.nan)
        self.home_t = -math.inf
        self.home_ned = np.full(
            3, np.nan
        )  # HOME_POSITION x, y, z: home in the local (EKF origin) frame

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mio.MAV_MODE_FLAG_SAFETY_ARMED)

    # ------------------------------------------------------------- dispatch targets
    def on_heartbeat(self, m, now: float) -> None:
        self.hb_t = now
        self.hb_autopilot = m.autopilot
        self.base_mode = m.base_mode
        self.custom_mode = m.custom_mode

    def on_attitude(self, m, now: float) -> None:
        self.att_t = now
        self.yaw_rad = float(m.yaw)
        self.pitch_rad = float(getattr(m, "pitch", 0.0))

    def on_local_position(self, m, now: float) -> None:
        self.lpos_t = now
        self.pos_ned = np.array([m.x, m.y, m.z], dtype=np.float64)
        self.vel_ned = np.array([m.vx, m.vy, m.vz], dtype=np.float64)

    def on_odometry(self, m, now: float) -> None:
        # ODOMETRY (331) in MAV_FRAME_LOCAL_NED (1) or LOCAL_FRD (20) is an alternative position
        # source
        if getattr(m, "frame_id", mio.MAV_FRAME_LOCAL_NED) not in (
            mio.MAV_FRAME_LOCAL_NED,
            mio.MAV_FRAME_LOCAL_FRD,
        ):
            return
        self.lpos_t = now
        self.pos_ned = np.array([m.x, m.y, m.z], dtype=np.float64)

    def on_home_position(self, m, now: float) -> None:
        home = np.array([m.x, m.y, m.z], dtype=np.float64)
        if np.all(np.isfinite(home)):
            self.home_t = now
            self.home_ned = home

    # ------------------------------------------------------------------ checks
    def link_fault(self, now: float, timeout_s: float) -> str | None:
        age = now - self.hb_t
        if age > timeout_s:
            return f"no HEARTBEAT for {min(age, 999.0):.1f} s: link lost"
        return None

    def pose_fault(self, now: float, max_age_s: float) -> str | None:
        if now - self.att_t > max_age_s:
            return f"ATTITUDE stale ({min(now - self.att_t, 999.0):.2f} s > {max_age_s:.2f} s)"
        if not math.isfinite(self.yaw_rad):
            return "ATTITUDE yaw is not finite"
        if not math.isfinite(self.pitch_rad):
            return "ATTITUDE pitch is not finite"
        if now - self.lpos_t > max_age_s:
            return (
                f"LOCAL_POSITION_NED stale ({min(now - self.lpos_t, 999.0):.2f} s > "
                f"{max_age_s:.2f} s)"
            )
        if not np.all(np.isfinite(self.pos_ned)):
            return "LOCAL_POSITION_NED position is not finite"
        return None

    def pose_stale(self, now: float, max_age_s: float) -> bool:
        """ATTITUDE or LOCAL_POSITION_NED is older than ``max_age_s``."""
        return now - min(self.att_t, self.lpos_t) > max_age_s

    def range_fault(self, now: float, max_age_s: float) -> str | None:
        frame = self.ranges.read(now, max_age_s)
        return None if frame.valid else frame.reason

    def fault(self, now: float, max_age_s: float, link_timeout_s: float) -> str | None:
        """Why the inputs must not be fed on at ``now`` (None: sound)."""
        return (
            self.link_fault(now, link_timeout_s)
            or self.pose_fault(now, max_age_s)
            or self.range_fault(now, max_age_s)
        )
