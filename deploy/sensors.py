"""The runtime's view of the vehicle: latest inputs with arrival times, and the checks on them.

Every input keeps the monotonic time it arrived. :meth:`SensorState.fault` says,
at a control tick, why the inputs must not be fed to the policy (stale, non-finite,
unknown or invalid readings, wrong sensor layout) or returns None when they are sound.

A DISTANCE_SENSOR reading above its ``max_distance`` is no return within range, not a
fault: ArduPilot's rangefinder drivers report it as max + 1 m, and PX4 sends it flagged
``signal_quality`` 1 (a reading outside the sensor's bounds with no quality of its own).
It becomes the maximum range, which is what the model was trained on for "nothing seen";
ArduPilot's own obstacle database treats it the same way (the sector is cleared). A
reading of UINT16_MAX (unknown), below ``min_distance`` or flagged invalid within range
holds the vehicle.
"""

from __future__ import annotations

import math

import numpy as np

from deploy import mavlink_io as mio
from mardpg_core.frames import quat_forward_frd, ray_directions_frd
from mardpg_core.spec import Spec

_LAYOUT_TOL_RAD = math.radians(1.0)
UINT16_MAX = 65535


class SensorLayoutError(ValueError):
    """The vehicle's DISTANCE_SENSOR layout does not match the model's spec."""


class SensorState:
    """Latest HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED and ``spec.n_rays`` DISTANCE_SENSOR readings."""

    def __init__(self, spec: Spec):
        self.spec = spec
        n = spec.n_rays
        self.ray_dirs_frd = ray_directions_frd(spec)
        self.min_cm = int(round(spec.range_min_m * 100))
        self.max_cm = int(round(spec.range_max_m * 100))
        self.hb_t = -math.inf
        self.hb_autopilot: int | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.att_t = -math.inf
        self.yaw_rad = math.nan
        self.lpos_t = -math.inf
        self.pos_ned = np.full(3, np.nan)
        self.vel_ned = np.full(3, np.nan)
        self.range_m = np.full(n, np.nan)
        self.range_t = np.full(n, -np.inf)
        self.range_bad: list[str | None] = [None] * n
        self.layout_checked = np.zeros(n, dtype=bool)
        self.layout_error: str | None = None
        self.last_range_t = -math.inf
        self.ignored_ids: set[int] = set()
        self.no_returns = 0  # readings above max_distance: nothing within range
        self.acks: dict[int, int] = {}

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

    def on_local_position(self, m, now: float) -> None:
        self.lpos_t = now
        self.pos_ned = np.array([m.x, m.y, m.z], dtype=np.float64)
        self.vel_ned = np.array([m.vx, m.vy, m.vz], dtype=np.float64)

    def on_odometry(self, m, now: float) -> None:
        # ODOMETRY (331) in MAV_FRAME_LOCAL_NED (1) or LOCAL_FRD (20) is an alternative position source
        if getattr(m, "frame_id", 1) not in (1, 20):
            return
        self.lpos_t = now
        self.pos_ned = np.array([m.x, m.y, m.z], dtype=np.float64)

    def on_distance_sensor(self, m, now: float) -> None:
        self._on_distance(int(m.id), int(m.current_distance), m.min_distance, m.max_distance,
                          m.orientation, m.quaternion, getattr(m, "signal_quality", 0), now)  # fmt: skip

    def _on_distance(self, i, cm, dmin, dmax, orientation, quat, quality, now: float) -> None:
        if i >= self.spec.n_rays:
            self.ignored_ids.add(i)
            return
        if not self.layout_checked[i] or self.layout_error is not None:
            err = self._layout(i, orientation, quat, dmin, dmax)
            if err is not None:
                self.layout_error = err
                return
            self.layout_checked[i] = True
        bad = None
        if cm == UINT16_MAX:
            bad = f"DISTANCE_SENSOR id {i} reading is unknown ({UINT16_MAX})"
        elif cm > dmax:
            # no return within range: ArduPilot drivers send max + 1 m, PX4 also flags it
            # signal_quality 1. The model's "nothing seen" is the maximum range.
            cm = dmax
            self.no_returns += 1
        elif quality == 1:
            bad = f"DISTANCE_SENSOR id {i} reports an invalid reading (signal_quality 1)"
        elif cm < dmin:
            bad = f"DISTANCE_SENSOR id {i} reading {cm} cm is below its minimum {dmin} cm"
        self.range_bad[i] = bad
        self.range_m[i] = cm / 100.0
        self.range_t[i] = now
        self.last_range_t = now

    def _layout(self, i, orientation, quat, dmin, dmax) -> str | None:
        if orientation != mio.MAV_SENSOR_ROTATION_CUSTOM:
            return (
                f"DISTANCE_SENSOR id {i} has orientation {orientation}; the model needs "
                f"{mio.MAV_SENSOR_ROTATION_CUSTOM} (custom) with the ray quaternion"
            )
        q = np.asarray(quat, dtype=np.float64)
        nq = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q)) or nq < 1e-6:
            return f"DISTANCE_SENSOR id {i} has no valid quaternion (got {q.tolist()})"
        fwd = quat_forward_frd(q / nq)
        ang = math.acos(float(np.clip(np.dot(fwd, self.ray_dirs_frd[i]), -1.0, 1.0)))
        if ang > _LAYOUT_TOL_RAD:
            return (
                f"DISTANCE_SENSOR id {i} points {math.degrees(ang):.1f} deg away from ray {i} of the "
                f"model's spec {self.spec.hash()} (sensor layout mismatch)"
            )
        if dmax != self.max_cm or dmin < self.min_cm:
            return (
                f"DISTANCE_SENSOR id {i} range [{dmin}, {dmax}] cm does not match "
                f"the model's spec [{self.min_cm}, {self.max_cm}] cm"
            )
        return None

    @property
    def layout_complete(self) -> bool:
        return bool(self.layout_checked.all()) and self.layout_error is None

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
        if now - self.lpos_t > max_age_s:
            return f"LOCAL_POSITION_NED stale ({min(now - self.lpos_t, 999.0):.2f} s > {max_age_s:.2f} s)"
        if not np.all(np.isfinite(self.pos_ned)):
            return "LOCAL_POSITION_NED position is not finite"
        return None

    def stale(self, now: float, max_age_s: float) -> bool:
        """Some input (ATTITUDE, LOCAL_POSITION_NED, a DISTANCE_SENSOR) is older than ``max_age_s``."""
        oldest = min(self.att_t, self.lpos_t, float(self.range_t.min()))
        return now - oldest > max_age_s

    def range_fault(self, now: float, max_age_s: float) -> str | None:
        if self.layout_error is not None:
            return self.layout_error
        ages = now - self.range_t
        worst = int(np.argmax(ages))
        if ages[worst] > max_age_s:
            return f"DISTANCE_SENSOR id {worst} stale ({min(float(ages[worst]), 999.0):.2f} s > {max_age_s:.2f} s)"
        for b in self.range_bad:
            if b is not None:
                return b
        r = self.range_m
        if not np.all(np.isfinite(r)):
            return "DISTANCE_SENSOR reading is not finite"
        lo, hi = self.spec.range_min_m, self.spec.range_max_m
        if np.any(r < lo - 1e-9) or np.any(r > hi + 1e-9):
            k = int(np.argmax((r < lo) | (r > hi)))
            return (
                f"DISTANCE_SENSOR id {k} reading {r[k]:.2f} m is outside the spec's [{lo}, {hi}] m"
            )
        return None

    def fault(self, now: float, max_age_s: float, link_timeout_s: float) -> str | None:
        """Why the inputs must not be fed on at ``now`` (None: sound)."""
        return (
            self.link_fault(now, link_timeout_s)
            or self.pose_fault(now, max_age_s)
            or self.range_fault(now, max_age_s)
        )
