"""The ``mavlink`` range source: DISTANCE_SENSOR messages mapped onto the model's rays by direction.

Where the messages come from: the autopilot link (any component of the vehicle's system,
e.g. a rangefinder board on its own component id, or the autopilot forwarding its own
rangefinders), and optionally a second link (``mardpg fly --sensor-connect URL``: a
rangefinder array or bridge that speaks MAVLink on its own port; any system id there).
A sensor is one ``(link, system, component, id)``.

Direction: ``orientation`` = 100 (MAV_SENSOR_ROTATION_CUSTOM) takes the ``quaternion``
extension field (w, x, y, z, body FRD; needs MAVLink 2); any other MAV_SENSOR_ORIENTATION
value is the enum's rotation of the body +x axis, applied as roll, then pitch, then yaw
(R = Rz(yaw)·Ry(pitch)·Rx(roll), ArduPilot's and PX4's convention), so that 0 is forward,
2 (YAW_90) right, 6 (YAW_270) left, 24 (PITCH_90) up and 25 (PITCH_270) down. Roll
does not move a rangefinder's axis.

Mapping: a sensor covers ray k when its direction lies within ray k's cone
(``spec.ray_cone_half_angle_deg``, at least :data:`LAYOUT_TOL_DEG` = 1°); a ray covered by
several sensors reads the nearest. A sensor that covers no ray (a downward altimeter)
is ignored and listed. A ray no sensor covers cannot be read: once ``settle_s`` has
passed since the last new sensor appeared, a sensor set that leaves rays uncovered is
refused before take-off, in one line naming the rays (:attr:`setup_error`). A covering
sensor whose ``max_distance`` is below the spec's range, or whose ``min_distance`` is
below the spec's minimum, is refused too.

Readings follow :mod:`deploy.sensors`: above ``max_distance`` is no return within range
(ArduPilot sends max + 1 m, PX4 flags it signal_quality 1) and reads the spec's maximum
range; a reading beyond the spec's range from a longer-range sensor is "nothing within
the model's range" and reads the maximum range too; UINT16_MAX (unknown), below
``min_distance`` or ``signal_quality`` 1 within range holds, as does any covering
sensor older than ``max_age_s``.

``strict=True`` flies only the one-message-per-ray layout: ids ``0..n_rays-1``, each with
orientation 100 and its own ray's quaternion (within :data:`LAYOUT_TOL_DEG`) and the spec's
range exactly; any other orientation, direction or range is refused in one line, and an id
beyond the rays is ignored. Pass ``Runtime(..., ranges=MavlinkRangeSource(spec, strict=True))``
to refuse every other sensor set.
"""

from __future__ import annotations

import math
import re

import numpy as np

from deploy import mavlink_io as mio
from deploy.ranges import RangeFrame, hold_frame
from mardpg_core.frames import quat_forward_frd, ray_directions_frd
from mardpg_core.spec import Spec

LAYOUT_TOL_DEG = 1.0
"""A sensor covers a thin ray when it points within this angle of it, deg."""
UINT16_MAX = 65535
MAIN, SENSOR_LINK = 0, 1


def orientation_direction_frd(orientation: int) -> np.ndarray | None:
    """MAV_SENSOR_ORIENTATION value -> unit direction of the sensor's axis in body FRD (None:
    unknown)."""
    entry = mio.mavlink.enums["MAV_SENSOR_ORIENTATION"].get(int(orientation))
    if entry is None or int(orientation) >= mio.MAV_SENSOR_ROTATION_CUSTOM:
        return None
    angles = dict.fromkeys(("ROLL", "PITCH", "YAW"), 0.0)
    for axis, deg in re.findall(r"(ROLL|PITCH|YAW)_(\d+)", entry.name):
        angles[axis] = math.radians(float(deg))
    p, y = angles["PITCH"], angles["YAW"]
    return np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), -math.sin(p)])


class MavlinkRangeSource:
    """:class:`deploy.ranges.RangeSource` fed with DISTANCE_SENSOR messages
    (:meth:`on_distance_sensor`).

    ``connect``: pymavlink URL of a second link carrying DISTANCE_SENSOR (drained at each
    :meth:`poll`), or None. ``settle_s`` is in the runtime's clock. ``strict``: only the
    one-message-per-ray layout (module docstring).
    """

    def __init__(
        self,
        spec: Spec,
        settle_s: float = 2.0,
        connect: str | None = None,
        strict: bool = False,
    ):
        self.spec = spec
        self.strict = bool(strict)
        self.n_rays = spec.n_rays
        self.settle_s = float(settle_s)
        self.ray_dirs = ray_directions_frd(spec)
        self.cos_cover = math.cos(math.radians(max(spec.ray_cone_half_angle_deg, LAYOUT_TOL_DEG)))
        self.rmin, self.rmax = spec.range_min_m, spec.range_max_m
        self.keys: dict[tuple, int] = {}  # (link, sysid, compid, id) -> row
        self.labels: list[str] = []
        n = spec.n_rays
        self.cover = np.zeros((0, n), dtype=bool)
        self.reading_m = np.zeros(0)
        self.read_t = np.zeros(0)
        self.bad: list[tuple[str, str] | None] = []
        self._uncovered = np.arange(n)  # rays no sensor covers
        self._unread = 0  # covering sensors without a reading yet
        self.ignored: dict[str, str] = {}  # label -> why
        self._layout_errors: list[str] = []
        self.first_t = math.inf
        self.new_t = -math.inf  # when the last new sensor appeared
        self.now = -math.inf
        self.no_returns = 0
        self.conn = None
        if connect:
            self.conn = mio.connect(
                connect, source_system=255, source_component=mio.MAV_COMP_ID_ONBOARD_COMPUTER
            )
            self.conn.first_byte = False

    # ------------------------------------------------------------------ input
    def on_distance_sensor(self, m, now: float, link: int = MAIN) -> None:
        if now > self.now:
            self.now = now
        h = m._header
        key = (link, h.srcSystem, h.srcComponent, m.id)
        row = self.keys.get(key)
        if row is None:
            if self._label(key) in self.ignored:
                return
            row = self._add(key, m, now)
            if row is None:
                return
        self._reading(row, m, now)

    def _label(self, key) -> str:
        link, sysid, comp, i = key
        where = []
        if comp != mio.MAV_COMP_ID_AUTOPILOT1:
            where.append(f"component {comp}")
        if link == SENSOR_LINK:
            where.append(f"system {sysid} on the sensor link")
        return f"DISTANCE_SENSOR id {i}" + (f" ({', '.join(where)})" if where else "")

    def _add(self, key, m, now: float) -> int | None:
        label = self._label(key)
        self.first_t = min(self.first_t, now)
        self.new_t = now
        cover = self._strict_cover(label, m) if self.strict else self._cover(label, m)
        if cover is None:
            return None
        row = len(self.labels)
        self.keys[key] = row
        self.labels.append(label)
        self.cover = np.vstack([self.cover, cover[None, :]])
        self.reading_m = np.append(self.reading_m, np.nan)
        self.read_t = np.append(self.read_t, -np.inf)
        self.bad.append(None)
        self._uncovered = np.flatnonzero(~self.cover.any(axis=0))
        self._unread += 1
        return row

    def _refuse(self, label: str, error: str | None, why: str) -> None:
        if error is not None:
            self._layout_errors.append(error)
        self.ignored[label] = why

    def _cover(self, label: str, m) -> np.ndarray | None:
        """The rays the sensor of message ``m`` covers (None: ignored or refused)."""
        if int(m.orientation) == mio.MAV_SENSOR_ROTATION_CUSTOM:
            q = np.asarray(getattr(m, "quaternion", [0.0] * 4), dtype=np.float64)
            nq = float(np.linalg.norm(q))
            if not np.all(np.isfinite(q)) or nq < 1e-6:
                self._layout_errors.append(
                    f"{label} has orientation 100 (custom) but no valid "
                    f"quaternion (got {q.tolist()})"
                )
                self.ignored[label] = "no valid quaternion"
                return None
            d = quat_forward_frd(q / nq)
        else:
            d = orientation_direction_frd(int(m.orientation))
            if d is None:
                self.ignored[label] = f"unknown orientation {int(m.orientation)}"
                return None
        cover = self.ray_dirs @ d >= self.cos_cover
        if not cover.any():
            self.ignored[label] = "points at no ray of the model"
            return None
        dmin, dmax = int(m.min_distance), int(m.max_distance)
        if dmax < round(self.rmax * 100) or dmin < round(self.rmin * 100):
            self._layout_errors.append(
                f"{label} range [{dmin}, {dmax}] cm does not cover the model's spec "
                f"[{round(self.rmin * 100)}, {round(self.rmax * 100)}] cm"
            )
            self.ignored[label] = "range does not cover the spec's"
            return None
        return cover

    def _strict_cover(self, label: str, m) -> np.ndarray | None:
        """``strict``: ray ``m.id`` when the sensor is exactly that ray's (None otherwise)."""
        i = int(m.id)
        if i >= self.n_rays:
            self.ignored[label] = "id beyond the model's rays"
            return None
        o = int(m.orientation)
        if o != mio.MAV_SENSOR_ROTATION_CUSTOM:
            self._refuse(
                label,
                f"{label} has orientation {o}; the model needs "
                f"{mio.MAV_SENSOR_ROTATION_CUSTOM} (custom) with the ray quaternion",
                f"orientation {o}",
            )
            return None
        q = np.asarray(getattr(m, "quaternion", [0.0] * 4), dtype=np.float64)
        nq = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q)) or nq < 1e-6:
            self._refuse(
                label, f"{label} has no valid quaternion (got {q.tolist()})", "no valid quaternion"
            )
            return None
        fwd = quat_forward_frd(q / nq)
        ang = math.degrees(math.acos(float(np.clip(fwd @ self.ray_dirs[i], -1.0, 1.0))))
        if ang > LAYOUT_TOL_DEG:
            self._refuse(
                label,
                f"{label} points {ang:.1f} deg away from ray {i} of the model's spec "
                f"{self.spec.hash()} (sensor layout mismatch)",
                "sensor layout mismatch",
            )
            return None
        dmin, dmax = int(m.min_distance), int(m.max_distance)
        lo, hi = round(self.rmin * 100), round(self.rmax * 100)
        if dmax != hi or dmin < lo:
            self._refuse(
                label,
                f"{label} range [{dmin}, {dmax}] cm does not match the model's spec "
                f"[{lo}, {hi}] cm",
                "range does not match the spec's",
            )
            return None
        cover = np.zeros(self.n_rays, dtype=bool)
        cover[i] = True
        return cover

    def _reading(self, row: int, m, now: float) -> None:
        cm, dmax, dmin = int(m.current_distance), int(m.max_distance), int(m.min_distance)
        label = self.labels[row]
        bad = None
        r = cm / 100.0
        if cm == UINT16_MAX:
            bad = ("unknown", f"{label} reading is unknown ({UINT16_MAX})")
        elif cm > dmax or r >= self.rmax:
            r = self.rmax  # no return within range (or within the model's range)
            self.no_returns += 1
        elif getattr(m, "signal_quality", 0) == 1:
            bad = ("invalid", f"{label} reports an invalid reading (signal_quality 1)")
        elif cm < dmin:
            bad = ("below_min", f"{label} reading {cm} cm is below its minimum {dmin} cm")
        self.bad[row] = bad
        self.reading_m[row] = r
        if self.read_t[row] == -np.inf:
            self._unread -= 1
        self.read_t[row] = now

    def poll(self, now: float) -> None:
        """Drain the second link, if any."""
        if self.conn is None:
            return
        for msg in mio.drain(self.conn):
            if msg.get_type() == "DISTANCE_SENSOR":
                self.on_distance_sensor(msg, now, SENSOR_LINK)

    # ------------------------------------------------------------------ coverage
    def uncovered(self) -> np.ndarray:
        """Indices of the rays no sensor covers (yet)."""
        return self._uncovered

    @property
    def ready(self) -> bool:
        return self._uncovered.size == 0 and self._unread == 0

    @property
    def setup_error(self) -> str | None:
        if self._layout_errors:
            return self._layout_errors[0]
        if self.ready or not math.isfinite(self.first_t) or self.now - self.new_t < self.settle_s:
            return None
        return self._uncovered_line()

    def _uncovered_line(self) -> str:
        miss = self.uncovered()
        yaw, pitch = np.meshgrid(self.spec.ray_yaw_deg, self.spec.ray_pitch_deg)
        yaw, pitch = yaw.reshape(-1), pitch.reshape(-1)
        rays = ", ".join(f"{k} ({yaw[k]:g}/{pitch[k]:g})" for k in miss)
        n_ign = len(self.ignored)
        return (
            f"{len(self.labels)} DISTANCE_SENSOR ids that point at the model's rays"
            f"{f' (+{n_ign} ignored)' if n_ign else ''} leave {len(miss)} of its "
            f"{self.spec.n_rays} "
            f"rays uncovered: ray (yaw/pitch deg) {rays} (spec {self.spec.hash()})"
        )

    def missing(self) -> str | None:
        if self.ready:
            return None
        miss = self.uncovered().tolist()
        return f"DISTANCE_SENSOR for rays {miss[:8]}{'…' if len(miss) > 8 else ''}"

    @property
    def ignored_ids(self) -> set:
        return set(self.ignored)

    # ------------------------------------------------------------------ RangeSource
    def handlers(self) -> dict:
        return {"DISTANCE_SENSOR": self.on_distance_sensor}

    def refusal(self) -> str | None:
        return self.setup_error

    def stats(self) -> dict[str, int]:
        return {"no_return_readings": int(self.no_returns)}

    def read(self, now: float, max_age_s: float) -> RangeFrame:
        self.now = max(self.now, now)
        err = self.setup_error
        if err is not None:
            return hold_frame(self.spec, err, "layout")
        if not self.ready:
            return hold_frame(self.spec, f"no {self.missing()}", "not_ready")
        ages = now - self.read_t
        worst = int(np.argmax(ages))
        if ages[worst] > max_age_s:
            return hold_frame(
                self.spec,
                f"{self.labels[worst]} stale ({min(float(ages[worst]), 999.0):.2f} s "
                f"> {max_age_s:.2f} s)",
                "stale",
            )
        if any(self.bad):
            b = next(b for b in self.bad if b is not None)
            return hold_frame(self.spec, b[1], b[0])
        ranges = np.where(self.cover, self.reading_m[:, None], np.inf).min(axis=0)
        return RangeFrame(ranges, True, stamp_s=float(self.read_t.min()))

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None
