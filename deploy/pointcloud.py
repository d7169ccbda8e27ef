"""The ``pointcloud`` range source: a point cloud on the companion computer becomes the readings.

Frame: points are in the vehicle's body frame FLU (x forward, y left, z up; ROS REP 103
``base_link``), metres, relative to the vehicle's centre — the frame of the spec's rays
(:func:`mardpg_core.spec.ray_directions_body`) — or, with ``frame='optical'``, in a
forward-facing camera's optical frame (z forward, x right, y down), as depth-camera drivers
publish. A sensor mounted elsewhere is transformed by its driver (a ROS 2 static
transform) before it publishes. A depth image becomes points by its pinhole intrinsics
(:func:`depth_image_points`, :meth:`PointCloudSource.push_depth`).

Reduction (:func:`cone_ranges`): reading k is the distance to the nearest return whose
direction lies within the cone of ray k, half-angle ``spec.ray_cone_half_angle_deg``.
No return inside the cone (or only returns at or beyond ``range_max_m``) reads
``range_max_m``, the model's "nothing seen". Returns at or below ``range_min_m`` (a
depth camera's 0 = no depth) are no returns. A thin ray (half-angle 0, the simulator's
default) meets almost no point of a discrete cloud exactly, so the cone is never
narrower than ``min_cone_deg`` (default :data:`MIN_CONE_DEG` = 1.5°). That tolerance
must be at least half the cloud's angular spacing, or a ray can fall between two scan
lines and read open space: 1.5° covers scanners with up to 3° between lines.

Bad input is a hold with a counted reason, never a reading (:class:`PointCloudSource`):
a non-finite point, a PointCloud2 whose x/y/z fields are missing or not FLOAT32/FLOAT64,
a data buffer of the wrong size, fewer than ``min_points`` points, a stamp older than
``max_age_s`` (or in the future by more), or no cloud at all.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from deploy.ranges import RangeFrame, hold_frame
from mardpg_core.spec import Spec, ray_directions_body

MIN_CONE_DEG = 1.5
"""Narrowest cone a point-cloud reading uses, deg (the thin ray's tolerance)."""

# sensor_msgs/PointField datatypes (ROS 2 message definition)
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_NP_TYPES = {
    INT8: "i1",
    UINT8: "u1",
    INT16: "i2",
    UINT16: "u2",
    INT32: "i4",
    UINT32: "u4",
    FLOAT32: "f4",
    FLOAT64: "f8",
}
_CHUNK = 1 << 15  # points per matrix product: bounds the (points, rays) temporaries


FRAMES = ("flu", "optical")
"""Point frames the source takes: body FLU (REP 103 ``base_link``) or a camera's optical frame
(``*_optical_frame``: z forward, x right, y down), mounted facing forward at the vehicle's
centre."""


def optical_to_flu(points: np.ndarray) -> np.ndarray:
    """(n, 3) camera optical frame (z forward, x right, y down) -> body FLU."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 2], -p[..., 0], -p[..., 1]], axis=-1)


def depth_image_points(
    depth_m: np.ndarray, fx: float, fy: float, cx: float, cy: float
) -> np.ndarray:
    """(h, w) depth image, m along the optical axis (0 = no depth) -> (h·w, 3) optical-frame points.

    The pinhole model of ``sensor_msgs/CameraInfo`` (K = [fx 0 cx; 0 fy cy; 0 0 1]); a pixel
    with depth 0 becomes the origin, which the reduction takes as no return."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth image must have shape (h, w), got {d.shape}")
    v, u = np.indices(d.shape, dtype=np.float64)
    return np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], axis=-1).reshape(-1, 3)


class CloudError(ValueError):
    """A point cloud that must not become readings; ``kind`` is its counted name."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def cone_half_angle_rad(spec: Spec, min_cone_deg: float = MIN_CONE_DEG) -> float:
    return math.radians(max(float(spec.ray_cone_half_angle_deg), float(min_cone_deg)))


def cone_ranges(
    points_flu: np.ndarray,
    ray_dirs_flu: np.ndarray,
    half_angle_rad: float,
    range_min_m: float,
    range_max_m: float,
) -> np.ndarray:
    """(n_rays,) nearest return inside each ray's cone, m; ``range_max_m`` where there is none.

    points_flu (n, 3) finite, body FLU, m; ray_dirs_flu (n_rays, 3) unit vectors.
    Batched: one float32 (points, rays) dot-product matrix per chunk of points, compared with
    cos(half-angle) · range (no division), then a scatter-min of the pairs inside a cone.
    """
    p = np.asarray(points_flu, dtype=np.float64).reshape(-1, 3)
    d32 = np.asarray(ray_dirs_flu, dtype=np.float64).T.astype(np.float32)
    out = np.full(d32.shape[1], np.inf)
    r = np.sqrt(np.einsum("ij,ij->i", p, p))
    keep = (r > max(range_min_m, 1e-9)) & (r < range_max_m)
    p, r = p[keep], r[keep]
    cos_lim = math.cos(half_angle_rad)
    for k in range(0, len(r), _CHUNK):
        pk, rk = p[k : k + _CHUNK], r[k : k + _CHUNK]
        inside = (pk.astype(np.float32) @ d32) >= (cos_lim * rk).astype(np.float32)[:, None]
        i, j = np.nonzero(inside)
        np.minimum.at(out, j, rk[i])
    out[~np.isfinite(out)] = range_max_m
    return out


def pointcloud2_xyz(msg) -> np.ndarray:
    """(n, 3) float64 x, y, z of a ``sensor_msgs/PointCloud2`` (any object with its fields).

    Reads ``fields`` (name, offset, datatype, count), ``point_step``, ``row_step``,
    ``height``, ``width``, ``is_bigendian`` and ``data``; raises :class:`CloudError`
    ('field_layout') when x, y, z are missing, not one FLOAT32/FLOAT64 each, or do not fit
    the point, or the data buffer is not ``row_step * height`` bytes.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        names = [f.name for f in msg.fields]
        raise CloudError(
            "field_layout",
            f"PointCloud2 has no field {', '.join(missing)} "
            f"(fields {names}); expected FLOAT32 or FLOAT64 x, y, z",
        )
    step, w, h = int(msg.point_step), int(msg.width), int(msg.height)
    order = ">" if msg.is_bigendian else "<"
    fmts, offs = [], []
    for n in ("x", "y", "z"):
        f = fields[n]
        if int(f.datatype) not in (FLOAT32, FLOAT64) or int(f.count) != 1:
            raise CloudError(
                "field_layout",
                f"PointCloud2 field {n} has datatype {int(f.datatype)} "
                f"count {int(f.count)}; expected FLOAT32 (7) or FLOAT64 (8), count 1",
            )
        size = 4 if int(f.datatype) == FLOAT32 else 8
        if int(f.offset) + size > step:
            raise CloudError(
                "field_layout",
                f"PointCloud2 field {n} at offset {int(f.offset)} does not fit point_step {step}",
            )
        fmts.append(order + _NP_TYPES[int(f.datatype)])
        offs.append(int(f.offset))
    data = bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray, memoryview)) else msg.data
    row = int(msg.row_step)
    if row < w * step or len(data) != row * h:
        raise CloudError(
            "field_layout",
            f"PointCloud2 data is {len(data)} bytes; expected "
            f"row_step {row} x height {h} with row_step >= width {w} x point_step {step}",
        )
    if w * h == 0:
        return np.zeros((0, 3))
    dt = np.dtype({"names": ["x", "y", "z"], "formats": fmts, "offsets": offs, "itemsize": step})
    buf = np.frombuffer(data, dtype=np.uint8).reshape(h, row)[:, : w * step]
    pts = np.ascontiguousarray(buf).view(dt).reshape(-1)
    return np.stack([pts["x"], pts["y"], pts["z"]], axis=-1).astype(np.float64)


def stamp_seconds(msg) -> float:
    """``header.stamp`` (builtin_interfaces/Time) in s."""
    st = msg.header.stamp
    return float(st.sec) + float(st.nanosec) * 1e-9


class PointCloudSource:
    """:class:`deploy.ranges.RangeSource` fed with point clouds (:meth:`push_cloud` /
    :meth:`push_points`).

    ``clock`` returns the current time in the stamps' timebase (ROS time: the system
    clock, ``time.time``; lock-step HIL: the simulator's clock). A frame whose stamp is
    more than the runtime's ``max_age_s`` old (or ahead) when :meth:`read` is asked is a hold.
    """

    def __init__(
        self,
        spec: Spec,
        clock: Callable[[], float] = time.time,
        min_points: int = 1,
        min_cone_deg: float = MIN_CONE_DEG,
        frame_id: str | None = None,
        frame: str = "flu",
    ):
        if min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {min_points}")
        self.spec = spec
        self.n_rays = spec.n_rays
        self.clock = clock
        self.min_points = int(min_points)
        self.half_angle_rad = cone_half_angle_rad(spec, min_cone_deg)
        self.frame_id = frame_id
        if frame not in FRAMES:
            raise ValueError(f"point frame must be one of {', '.join(FRAMES)}, got {frame!r}")
        self.frame = frame
        self.dirs = ray_directions_body(spec)
        self.clouds = 0
        self.no_returns = 0  # readings with no return inside the cone (range_max_m)
        self._ready = False
        self._frame = hold_frame(spec, "no point cloud received yet", "no_cloud")

    # ------------------------------------------------------------------ input
    def push_cloud(self, msg) -> RangeFrame:
        """A ``sensor_msgs/PointCloud2`` (the IDL type of :mod:`deploy.dds`, or alike)."""
        stamp = math.nan
        try:
            stamp = stamp_seconds(msg)
            if self.frame_id is not None and msg.header.frame_id != self.frame_id:
                raise CloudError(
                    "frame_id",
                    f"PointCloud2 frame_id {msg.header.frame_id!r}; expected {self.frame_id!r}",
                )
            pts = pointcloud2_xyz(msg)
        except CloudError as e:
            return self._reject(e, stamp)
        return self.push_points(pts, stamp)

    def push_points(self, points_flu: np.ndarray, stamp_s: float) -> RangeFrame:
        """(n, 3) points in body FLU, m, taken at ``stamp_s`` (the ``clock``'s timebase)."""
        self.clouds += 1
        p = np.asarray(points_flu, dtype=np.float64)
        try:
            if p.ndim != 2 or p.shape[1] != 3:
                raise CloudError("shape", f"point cloud must have shape (n, 3), got {p.shape}")
            if not math.isfinite(stamp_s):
                raise CloudError("stamp", f"point cloud stamp {stamp_s} is not finite")
            bad = ~np.isfinite(p).all(axis=1)
            if bad.any():
                raise CloudError(
                    "nonfinite_points",
                    f"point cloud has {int(bad.sum())} non-finite points of {len(p)}",
                )
            if len(p) < self.min_points:
                raise CloudError(
                    "too_few_points",
                    f"point cloud has {len(p)} points; at least {self.min_points} expected",
                )
        except CloudError as e:
            return self._reject(e, stamp_s)
        if self.frame == "optical":
            p = optical_to_flu(p)
        sp = self.spec
        r = cone_ranges(p, self.dirs, self.half_angle_rad, sp.range_min_m, sp.range_max_m)
        self.no_returns += int(np.count_nonzero(r >= sp.range_max_m))
        self._frame = RangeFrame(r, True, stamp_s=float(stamp_s))
        self._ready = True
        return self._frame

    def push_depth(
        self, depth_m: np.ndarray, fx: float, fy: float, cx: float, cy: float, stamp_s: float
    ) -> RangeFrame:
        """A forward-facing depth camera's image (m, 0 = no depth) with its pinhole intrinsics.

        Needs ``frame='optical'`` (the image's own frame)."""
        if self.frame != "optical":
            raise ValueError(
                "a depth image is in the camera's optical frame: build the source with "
                "frame='optical'"
            )
        return self.push_points(depth_image_points(depth_m, fx, fy, cx, cy), stamp_s)

    def _reject(self, e: CloudError, stamp_s: float = math.nan) -> RangeFrame:
        self._frame = hold_frame(self.spec, str(e), e.kind, stamp_s)
        return self._frame

    # ------------------------------------------------------------------ RangeSource
    def handlers(self) -> dict:
        return {}  # clouds arrive on their own transport

    def poll(self, now_s: float | None = None) -> None:
        """Take what the transport received (none here: clouds are pushed)."""

    def read(self, now: float, max_age_s: float) -> RangeFrame:
        f = self._frame
        if f.valid:
            age = self.clock() - f.stamp_s
            if age > max_age_s or age < -max_age_s:
                f = hold_frame(
                    self.spec,
                    f"point cloud stamp {age:+.2f} s old; at most "
                    f"{max_age_s:.2f} s expected (stale)",
                    "stale",
                    f.stamp_s,
                )
        return f

    @property
    def ready(self) -> bool:
        return self._ready

    def refusal(self) -> str | None:
        return None

    def missing(self) -> str | None:
        return f"point cloud ({self._frame.reason})" if not self._ready else None

    def stats(self) -> dict[str, int]:
        return {"no_return_readings": int(self.no_returns), "point_clouds": int(self.clouds)}

    def close(self) -> None:
        pass
