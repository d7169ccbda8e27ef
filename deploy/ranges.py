"""Where the runtime's ``spec.n_rays`` range readings come from: the :class:`RangeSource` seam.

The runtime never parses a rangefinder message itself. It holds one range source and, at
every control tick, asks it for a :class:`RangeFrame`: the readings of the model's rays
in spec order, whether they may be fed to the policy, and if not, why (a sentence for the
log and a short key that is counted). A source is anything with this shape:

``n_rays: int``
    ``spec.n_rays``: the frame's length.
``handlers() -> dict[str, Callable[[msg, now_s], None]]``
    MAVLink message types the source consumes from the autopilot link, by type name.
    The runtime's one dispatcher calls them for messages of the vehicle's system id (any
    component: a rangefinder array on its own component id is served). Empty for a
    source with a transport of its own.
``poll(now_s) -> None``
    Take in what the source's own transport received (a second MAVLink link, a DDS
    reader), without blocking. The loop calls it whenever it drains the autopilot link
    (every few ms and just before each tick). A no-op for a source fed by ``handlers``.
``refusal() -> str | None``
    A one-line reason the source can never serve the model (a sensor layout that is not
    the spec's, rays no sensor covers), or None. Checked before take-off: the runtime
    fails with it and never arms.
``missing() -> str | None``
    What has not been seen yet (e.g. ``DISTANCE_SENSOR ids [3, 4]``), or None when the
    source has delivered every ray at least once: set-up waits for None, and a set-up
    timeout names it.
``read(now_s, max_age_s) -> RangeFrame``
    The frame at ``now_s``. ``range_m`` is ``(n_rays,)`` float64 metres in the spec's ray
    order; "no return within range" is already the spec's maximum range. ``valid`` is
    False when any reading is older than ``max_age_s`` (``stale``), unknown, invalid,
    non-finite or outside the spec's range, or the source has too few points; then
    ``reason`` says which and ``key`` is one of :data:`HOLD_KEYS`. The runtime feeds a
    frame only when ``valid``; otherwise it holds and counts ``key``. ``read`` must not
    block and should cost microseconds: it runs in every control period.
``stats() -> dict[str, int]``
    Counters for the flight log summary (merged into its ``counts``).
``close() -> None`` (optional)
    Release the source's own transport; the runtime calls it when it closes.

All times are the runtime's clock (``now_s`` as passed in: monotonic in flight, the
simulator's in lock-step). The sources (``mardpg fly --sensors``, :func:`make_range_source`):

* ``mavlink`` (:class:`deploy.distance_sensors.MavlinkRangeSource`, the default):
  DISTANCE_SENSOR from any component of the vehicle or from a second link, the
  MAV_SENSOR_ORIENTATION enum or a custom quaternion, mapped onto the rays by direction;
  a set that leaves rays uncovered is refused in one line naming them;
* ``pointcloud`` (:class:`deploy.dds.DdsPointCloudSource`): a ROS 2 ``sensor_msgs/PointCloud2``
  over DDS, each reading the nearest return inside its ray's cone (:mod:`deploy.pointcloud`).

:class:`DistanceSensorSource` is the strict one-message-per-ray source (ids ``0..n_rays-1``,
orientation 100 with the ray's own quaternion, anything else refused); pass it as
``Runtime(..., ranges=DistanceSensorSource(spec))`` to fly only that layout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from deploy import mavlink_io as mio
from mardpg_core.frames import quat_forward_frd, ray_directions_frd
from mardpg_core.spec import Spec

_LAYOUT_TOL_RAD = math.radians(1.0)
UINT16_MAX = 65535

HOLD_KEYS = (
    "stale",
    "unknown",
    "invalid",
    "below_min",
    "non_finite",
    "out_of_range",
    "layout",
    "too_few_points",
    "missing",
    "not_ready",
    "no_cloud",
    "nonfinite_points",
    "field_layout",
    "frame_id",
    "shape",
    "stamp",
)
"""The counted reasons a frame is not valid (``counts["hold_reasons"][key]`` in the flight log)."""


@dataclass(frozen=True)
class RangeFrame:
    """One tick's readings: ``range_m`` ``(n_rays,)`` m, spec order; fed only when ``valid``."""

    range_m: np.ndarray
    valid: bool
    reason: str = ""
    key: str = ""
    stamp_s: float = -math.inf
    """When the readings were taken, in the source's timebase (-inf: unknown or never)."""

    @property
    def stale(self) -> bool:
        return self.key == "stale"


@runtime_checkable
class RangeSource(Protocol):
    n_rays: int

    def handlers(self) -> dict[str, Callable]: ...

    def poll(self, now: float) -> None: ...

    def refusal(self) -> str | None: ...

    def missing(self) -> str | None: ...

    def read(self, now: float, max_age_s: float) -> RangeFrame: ...

    def stats(self) -> dict[str, int]: ...


class DistanceSensorSource:
    """``spec.n_rays`` DISTANCE_SENSOR streams (ids ``0..n_rays-1``, orientation 100 + quaternion).

    A reading above its ``max_distance`` is no return within range, not a fault: ArduPilot's
    rangefinder drivers report it as max + 1 m, and PX4 sends it flagged ``signal_quality``
    1 (a reading outside the sensor's bounds with no quality of its own). It becomes the
    maximum range, which is what the model was trained on for "nothing seen"; ArduPilot's
    own obstacle database treats it the same way (the sector is cleared). A reading of
    UINT16_MAX (unknown), below ``min_distance`` or flagged invalid within range is a hold.
    """

    def __init__(self, spec: Spec):
        self.spec = spec
        n = self.n_rays = spec.n_rays
        self.ray_dirs_frd = ray_directions_frd(spec)
        self.min_cm = int(round(spec.range_min_m * 100))
        self.max_cm = int(round(spec.range_max_m * 100))
        self.range_m = np.full(n, np.nan)
        self.range_t = np.full(n, -np.inf)
        self.range_bad: list[tuple[str, str] | None] = [None] * n
        self.layout_checked = np.zeros(n, dtype=bool)
        self.layout_error: str | None = None
        self.last_range_t = -math.inf
        self.ignored_ids: set[int] = set()
        self.no_returns = 0  # readings above max_distance: nothing within range

    # ------------------------------------------------------------------ the seam
    def handlers(self) -> dict[str, Callable]:
        return {"DISTANCE_SENSOR": self.on_distance_sensor}

    def poll(self, now: float) -> None:
        return None

    def refusal(self) -> str | None:
        return self.layout_error

    def missing(self) -> str | None:
        if self.layout_checked.all():
            return None
        ids = np.nonzero(~self.layout_checked)[0].tolist()
        return f"DISTANCE_SENSOR ids {ids[:8]}{'…' if len(ids) > 8 else ''}"

    def read(self, now: float, max_age_s: float) -> RangeFrame:
        r = self.range_m
        if self.layout_error is not None:
            return RangeFrame(r, False, self.layout_error, "layout")
        ages = now - self.range_t
        worst = int(np.argmax(ages))
        if ages[worst] > max_age_s:
            return RangeFrame(
                r,
                False,
                f"DISTANCE_SENSOR id {worst} stale "
                f"({min(float(ages[worst]), 999.0):.2f} s > {max_age_s:.2f} s)",
                "stale",
            )
        for b in self.range_bad:
            if b is not None:
                return RangeFrame(r, False, b[0], b[1])
        if not np.all(np.isfinite(r)):
            return RangeFrame(r, False, "DISTANCE_SENSOR reading is not finite", "non_finite")
        lo, hi = self.spec.range_min_m, self.spec.range_max_m
        if np.any(r < lo - 1e-9) or np.any(r > hi + 1e-9):
            k = int(np.argmax((r < lo) | (r > hi)))
            return RangeFrame(
                r,
                False,
                f"DISTANCE_SENSOR id {k} reading {r[k]:.2f} m is outside the spec's [{lo}, {hi}] m",
                "out_of_range",
            )
        return RangeFrame(r, True)

    def stats(self) -> dict[str, int]:
        return {"no_return_readings": int(self.no_returns)}

    # ------------------------------------------------------------------ DISTANCE_SENSOR
    @property
    def layout_complete(self) -> bool:
        return bool(self.layout_checked.all()) and self.layout_error is None

    def on_distance_sensor(self, m, now: float) -> None:
        self._on_distance(
            int(m.id),
            int(m.current_distance),
            m.min_distance,
            m.max_distance,
            m.orientation,
            m.quaternion,
            getattr(m, "signal_quality", 0),
            now,
        )

    def _on_distance(self, i, cm, dmin, dmax, orientation, quat, quality, now: float) -> None:
        if i >= self.n_rays:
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
            bad = (f"DISTANCE_SENSOR id {i} reading is unknown ({UINT16_MAX})", "unknown")
        elif cm > dmax:
            # no return within range: ArduPilot drivers send max + 1 m, PX4 also flags it
            # signal_quality 1. The model's "nothing seen" is the maximum range.
            cm = dmax
            self.no_returns += 1
        elif quality == 1:
            bad = (
                f"DISTANCE_SENSOR id {i} reports an invalid reading (signal_quality 1)",
                "invalid",
            )
        elif cm < dmin:
            bad = (
                f"DISTANCE_SENSOR id {i} reading {cm} cm is below its minimum {dmin} cm",
                "below_min",
            )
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
                f"DISTANCE_SENSOR id {i} points {math.degrees(ang):.1f} deg away from ray "
                f"{i} of the "
                f"model's spec {self.spec.hash()} (sensor layout mismatch)"
            )
        if dmax != self.max_cm or dmin < self.min_cm:
            return (
                f"DISTANCE_SENSOR id {i} range [{dmin}, {dmax}] cm does not match "
                f"the model's spec [{self.min_cm}, {self.max_cm}] cm"
            )
        return None


SOURCES = ("mavlink", "pointcloud")
"""``mardpg fly --sensors`` choices."""


def make_range_source(cfg, spec: Spec) -> RangeSource:
    """The range source ``cfg.sensors`` names (``cfg``: a :class:`deploy.runtime.FlyConfig`).

    ``mavlink``: :class:`deploy.distance_sensors.MavlinkRangeSource` on the autopilot link
    and ``cfg.sensor_connect`` if set; ``pointcloud``: :class:`deploy.dds.DdsPointCloudSource`
    on ``cfg.cloud_topic`` (needs the ``ros2`` extra)."""
    kind = getattr(cfg, "sensors", "mavlink")
    if kind == "mavlink":
        from deploy.distance_sensors import MavlinkRangeSource

        return MavlinkRangeSource(spec, connect=getattr(cfg, "sensor_connect", None))
    if kind == "pointcloud":
        from deploy.dds import DdsPointCloudSource

        return DdsPointCloudSource(
            spec,
            topic=getattr(cfg, "cloud_topic", "points"),
            min_points=getattr(cfg, "cloud_min_points", 1),
            frame=getattr(cfg, "cloud_frame", "flu"),
        )
    raise ValueError(f"--sensors must be one of {', '.join(SOURCES)}, got {kind!r}")


def hold_frame(spec: Spec, reason: str, key: str, stamp_s: float = -math.inf) -> RangeFrame:
    """A frame that must not be fed: NaN readings, ``reason`` and its counted ``key``."""
    return RangeFrame(np.full(spec.n_rays, np.nan), False, reason, key, stamp_s)
