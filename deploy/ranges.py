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

``MavlinkRangeSource(spec, strict=True)`` flies only the one-message-per-ray layout (ids
``0..n_rays-1``, orientation 100 with the ray's own quaternion, anything else refused); pass it
as ``Runtime(..., ranges=...)`` to fly only that layout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from mardpg_core.spec import Spec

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
