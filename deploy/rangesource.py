"""Range sources: where the runtime's ``spec.n_rays`` readings come from, behind one interface.

A source answers one question per control tick::

    frame = source.latest(now_s)   # RangeFrame(ranges_m (n_rays,), stamp_s, ok, reason)

``ok`` False means *hold*: ``reason`` is one line naming the input and what was wrong,
and ``ranges_m`` must not be fed to the policy. Every hold is counted by kind in
``source.hold_counts`` (a :class:`collections.Counter`, one count per ``latest`` call
that held), which the flight log's summary reports.

Sources (``mardpg fly --sensors``):

* ``mavlink`` (:class:`deploy.distance_sensors.MavlinkRangeSource`): DISTANCE_SENSOR
  messages from any component of the vehicle or from a second link, mapped onto the rays
  by direction;
* ``pointcloud`` (:class:`deploy.pointcloud.PointCloudSource`): a point cloud on the
  companion computer, each reading the nearest return inside its ray's cone; fed over
  ROS 2 / DDS by :mod:`deploy.dds`.

:class:`SourcedSensorState` lets the runtime's :class:`deploy.sensors.SensorState` take
its ranges from a source while HEARTBEAT, ATTITUDE and LOCAL_POSITION_NED keep their
own handling.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import NamedTuple, Protocol

import numpy as np

from deploy.sensors import SensorState
from mardpg_sim.spec import Spec


class RangeFrame(NamedTuple):
    """One set of readings, or the reason there is none."""

    ranges_m: np.ndarray
    """(n_rays,) readings, m, in the spec's ray order; NaN where ``ok`` is False."""
    stamp_s: float
    """When the readings were taken, in the source's clock (-inf: never)."""
    ok: bool
    """True: sound, feed them. False: hold."""
    reason: str
    """One line: why the runtime must hold ('' when ``ok``)."""
    kind: str = ""
    """Short counted name of the reason ('stale', 'nonfinite_points', ...)."""


class RangeSource(Protocol):
    """What the runtime needs from a range source."""

    spec: Spec
    hold_counts: Counter

    def latest(self, now_s: float) -> RangeFrame: ...

    def poll(self, now_s: float) -> None:
        """Take what the transport has received (called whenever the runtime drains its link)."""
        ...

    @property
    def ready(self) -> bool:
        """The source can fly: a first sound frame (point cloud) or a covered fan (mavlink)."""
        ...

    @property
    def setup_error(self) -> str | None:
        """A reason to refuse take-off (a sensor set that cannot cover the fan), else None."""
        ...

    def missing(self) -> str:
        """What the source still waits for, for the runtime's set-up timeout message."""
        ...

    def close(self) -> None: ...


def hold_frame(spec: Spec, reason: str, kind: str, stamp_s: float = -math.inf) -> RangeFrame:
    return RangeFrame(np.full(spec.n_rays, np.nan), stamp_s, False, reason, kind)


class SourcedSensorState(SensorState):
    """:class:`SensorState` whose ranges come from a :class:`RangeSource`.

    The runtime keeps calling ``range_fault``, ``stale``, ``layout_complete`` and
    ``layout_error``; here they ask the source. DISTANCE_SENSOR messages on the autopilot
    link go to the source if it takes them (``on_distance_sensor``), else are ignored.
    """

    def __init__(self, spec: Spec, source: RangeSource):
        super().__init__(spec)
        self.source = source
        self.frame = hold_frame(spec, "no range frame yet", "none")
        fn = getattr(source, "on_distance_sensor", None)
        # the runtime's dispatcher binds this attribute: hand it the source's method itself
        self.on_distance_sensor = fn if fn is not None else (lambda m, now: None)

    def poll(self, now: float) -> None:
        """Drain the source's own transport (a second MAVLink link, the DDS reader)."""
        self.source.poll(now)

    def _poll(self, now: float) -> RangeFrame:
        self.frame = self.source.latest(now)
        self.range_m = np.asarray(self.frame.ranges_m, dtype=np.float64)
        if self.frame.ok:
            self.range_t[:] = now
            self.last_range_t = now
        return self.frame

    def range_fault(self, now: float, max_age_s: float) -> str | None:
        f = self._poll(now)
        return None if f.ok else f.reason

    def stale(self, now: float, max_age_s: float) -> bool:
        if now - min(self.att_t, self.lpos_t) > max_age_s:
            return True
        return self.frame.kind == "stale" or not math.isfinite(self.frame.stamp_s)

    @property
    def layout_complete(self) -> bool:
        return self.source.ready and self.source.setup_error is None

    @property
    def layout_error(self) -> str | None:  # type: ignore[override]
        return self.source.setup_error

    @layout_error.setter
    def layout_error(self, value) -> None:  # SensorState.__init__ sets it
        pass

    def missing_ranges(self) -> str:
        return self.source.missing()

    @property
    def no_returns(self) -> int:  # type: ignore[override]
        return int(getattr(self.source, "no_returns", 0))

    @no_returns.setter
    def no_returns(self, value) -> None:
        pass

    @property
    def ignored_ids(self) -> set:  # type: ignore[override]
        return set(getattr(self.source, "ignored_ids", set()))

    @ignored_ids.setter
    def ignored_ids(self, value) -> None:
        pass


SOURCES = ("mavlink", "pointcloud")


def make_sensor_state(cfg, spec: Spec, max_age_s: float) -> SensorState:
    """The runtime's :class:`SensorState` with its ranges from the source ``cfg.sensors`` names.

    ``cfg`` is a :class:`deploy.runtime.FlyConfig` (``sensors``, ``sensor_connect``,
    ``cloud_topic``, ``cloud_min_points``)."""
    kind = getattr(cfg, "sensors", "mavlink")
    if kind == "mavlink":
        from deploy.distance_sensors import MavlinkRangeSource

        src = MavlinkRangeSource(spec, max_age_s, connect=getattr(cfg, "sensor_connect", None))
    elif kind == "pointcloud":
        from deploy.dds import DdsPointCloudSource

        src = DdsPointCloudSource(spec, max_age_s, topic=getattr(cfg, "cloud_topic", "points"),
                                  min_points=getattr(cfg, "cloud_min_points", 1),
                                  frame=getattr(cfg, "cloud_frame", "flu"))  # fmt: skip
    else:
        raise ValueError(f"--sensors must be one of {', '.join(SOURCES)}, got {kind!r}")
    return SourcedSensorState(spec, src)
