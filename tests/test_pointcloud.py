"""The point-cloud range source: cone reduction on hand-built clouds, PointCloud2 decoding,
holds."""

from __future__ import annotations

import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

from deploy.pointcloud import (
    FLOAT32,
    FLOAT64,
    MIN_CONE_DEG,
    UINT8,
    PointCloudSource,
    cone_ranges,
    pointcloud2_xyz,
)
from mardpg_core.spec import DEFAULT_SPEC, Spec, beam_directions, ray_directions_body

SPEC = DEFAULT_SPEC
DIRS = ray_directions_body(SPEC)


def _cloud(
    points: np.ndarray, stamp_s: float = 0.0, dtype=np.float32, pad: int = 4, field_type=None
):
    """A sensor_msgs/PointCloud2 built by hand: x, y, z + a padding float (like 'intensity')."""
    pts = np.asarray(points, dtype=dtype).reshape(-1, 3)
    size = np.dtype(dtype).itemsize
    step = 3 * size + pad
    raw = np.zeros((len(pts), step), dtype=np.uint8)
    raw[:, : 3 * size] = pts.view(np.uint8).reshape(len(pts), 3 * size)
    ft = field_type or (FLOAT32 if dtype == np.float32 else FLOAT64)
    fields = [NS(name=n, offset=k * size, datatype=ft, count=1) for k, n in enumerate("xyz")]
    fields.append(NS(name="intensity", offset=3 * size, datatype=UINT8, count=1))
    sec = math.floor(stamp_s)
    return NS(
        header=NS(
            stamp=NS(sec=sec, nanosec=int(round((stamp_s - sec) * 1e9))), frame_id="base_link"
        ),
        height=1,
        width=len(pts),
        fields=fields,
        is_bigendian=False,
        point_step=step,
        row_step=step * len(pts),
        data=raw.tobytes(),
        is_dense=True,
    )


def _source(**kw) -> tuple[PointCloudSource, list]:
    t = [0.0]
    src = PointCloudSource(SPEC, clock=lambda: t[0], **kw)
    return src, t


def test_empty_cloud_holds_with_a_counted_reason():
    src, _ = _source()
    f = src.push_points(np.zeros((0, 3)), 0.0)
    assert not f.valid and f.key == "too_few_points" and "0 points" in f.reason
    assert np.isnan(src.read(0.0, 0.3).range_m).all()
    assert not src.ready


def test_no_return_reads_max_range():
    # points only behind the vehicle and beyond range: every reading is the maximum range
    src, _ = _source()
    f = src.push_points(
        np.array([[-3.0, 0.0, 0.0], [0.0, 0.0, -2.0 * SPEC.range_max_m], [15.0, 0, 0]]), 0.0
    )
    assert f.valid and np.array_equal(f.range_m, np.full(SPEC.n_rays, SPEC.range_max_m))
    assert src.no_returns == SPEC.n_rays


def test_one_point_per_ray_reads_its_distance():
    dist = np.linspace(1.0, 9.0, SPEC.n_rays)
    src, _ = _source()
    f = src.push_points(DIRS * dist[:, None], 0.0)
    assert f.valid and np.allclose(f.range_m, dist, atol=1e-12)
    # the same points tilted off-axis in pitch: inside the 1.5 deg tolerance they count, outside not
    for frac, expect in ((0.9, dist), (1.1, np.full(SPEC.n_rays, 10.0))):
        tilted = Spec(ray_pitch_deg=tuple(p + MIN_CONE_DEG * frac for p in SPEC.ray_pitch_deg))
        pts = ray_directions_body(tilted) * dist[:, None]
        assert np.allclose(cone_ranges(pts, DIRS, np.radians(MIN_CONE_DEG), 0.0, 10.0), expect)


def test_wall_reads_the_nearest_return_in_each_cone():
    # a dense wall x = 4 m in front; each thin ray (cone 1.5 deg) reads ~ 4 / cos(angle to the
    # normal)
    yz = np.stack(np.meshgrid(np.linspace(-12, 12, 481), np.linspace(-6, 6, 241)), -1).reshape(
        -1, 2
    )
    wall = np.column_stack([np.full(len(yz), 4.0), yz])
    src, _ = _source()
    f = src.push_points(wall, 0.0)
    cos_n = DIRS[:, 0]
    thin = np.where(4.0 / cos_n < SPEC.range_max_m, 4.0 / cos_n, SPEC.range_max_m)
    # nearest inside the cone is at most the thin ray's distance, within the cone's slant
    assert f.valid and np.all(f.range_m <= thin + 1e-9)
    assert np.all(f.range_m >= thin * math.cos(math.radians(MIN_CONE_DEG + 60)) - 1e-9)
    hit = thin < SPEC.range_max_m
    assert np.allclose(f.range_m[hit], thin[hit], rtol=0.05)
    assert f.range_m[12] == pytest.approx(4.0, abs=1e-9)  # the forward ray meets the wall's normal
    # a wide cone (20 deg) sees the wall's nearest point from rays that miss it thinly
    wide = Spec(ray_cone_half_angle_deg=20.0)
    r = cone_ranges(wall, ray_directions_body(wide), math.radians(20.0), 0.0, 10.0)
    assert np.all(r <= f.range_m + 1e-9) and r[12] == pytest.approx(4.0)


def test_nan_points_wrong_fields_and_stale_stamps_hold():
    src, t = _source()
    pts = DIRS * 5.0
    assert src.push_cloud(_cloud(pts, 0.0)).valid
    bad = pts.copy()
    bad[3, 1] = np.nan
    f = src.push_cloud(_cloud(bad, 0.0))
    assert not f.valid and f.key == "nonfinite_points" and "1 non-finite" in f.reason
    assert not src.read(0.0, 0.3).valid  # the bad cloud replaced the good one: no reading
    f = src.push_cloud(_cloud(pts, 0.0, field_type=UINT8))
    assert f.key == "field_layout" and "expected FLOAT32 (7) or FLOAT64 (8)" in f.reason
    c = _cloud(pts, 0.0)
    c.fields = [fl for fl in c.fields if fl.name != "z"]
    assert src.push_cloud(c).key == "field_layout"
    c = _cloud(pts, 0.0)
    c.data = c.data[:-1]
    assert "bytes" in src.push_cloud(c).reason
    assert src.push_cloud(_cloud(pts, 0.0)).valid
    t[0] = 0.25
    assert src.read(0.25, 0.3).valid
    t[0] = 0.5
    f = src.read(0.5, 0.3)
    assert not f.valid and f.key == "stale" and "stale" in f.reason


def test_pointcloud2_decoding_float64_and_padded_rows():
    pts = np.arange(30, dtype=np.float64).reshape(10, 3)
    assert np.array_equal(pointcloud2_xyz(_cloud(pts, dtype=np.float64)), pts)
    c = _cloud(pts[:6].astype(np.float32))  # 2 rows of 3, each row padded by 5 bytes
    rows = np.frombuffer(c.data, np.uint8).reshape(2, 3 * c.point_step)
    c.data = np.hstack([rows, np.zeros((2, 5), np.uint8)]).tobytes()
    c.height, c.width, c.row_step = 2, 3, 3 * c.point_step + 5
    assert np.array_equal(pointcloud2_xyz(c), pts[:6])


def test_beam_directions_thin_and_cone():
    d = ray_directions_body(SPEC)
    assert np.array_equal(beam_directions(d, SPEC)[:, 0], d)  # thin: the rays themselves
    cone = Spec(ray_cone_half_angle_deg=10.0)
    b = beam_directions(d, cone)
    assert b.shape == (25, 9, 3) and np.allclose(np.linalg.norm(b, axis=-1), 1.0)
    ang = np.degrees(np.arccos(np.clip(np.einsum("rsk,rk->rs", b, d), -1, 1)))
    assert np.allclose(ang[:, 0], 0.0, atol=1e-6) and np.allclose(ang[:, 1:], 10.0)


def test_cone_spec_hash_unchanged_at_zero():
    assert "ray_cone_half_angle_deg" not in DEFAULT_SPEC.to_json()
    c = Spec(ray_cone_half_angle_deg=5.0)
    assert Spec.from_json(c.to_json()) == c and c.hash() != DEFAULT_SPEC.hash()
    with pytest.raises(ValueError, match="ray_cone_half_angle_deg"):
        Spec(ray_cone_half_angle_deg=-1.0)


def test_depth_image_of_a_wall_in_the_optical_frame():
    # a 160 x 120 depth camera (90 deg horizontal field of view) 3 m from a wall across its axis;
    # the top third sees nothing (depth 0 = no depth): above 14 deg up
    w, h, f = 160, 120, 80.0
    depth = np.full((h, w), 3.0)
    depth[:40] = 0.0
    t = [0.0]
    src = PointCloudSource(SPEC, clock=lambda: t[0], frame="optical")
    fr = src.push_depth(depth, f, f, w / 2 - 0.5, h / 2 - 0.5, 0.0)
    assert fr.valid
    # inside the camera's view the reading is the wall along the ray: 3 / cos(angle to the axis)
    k_ahead = 12
    assert fr.range_m[k_ahead] == pytest.approx(3.0, abs=0.01)
    d = DIRS[13]  # 30 deg left, level: x = 3 m, y = tan(30) * 3
    assert fr.range_m[13] == pytest.approx(3.0 / d[0], rel=0.02)
    assert fr.range_m[0] == SPEC.range_max_m  # 60 deg right, 45 down: outside the camera's view
    assert fr.range_m[17] == SPEC.range_max_m  # 22.5 deg up: in view, but in the rows without depth
    assert fr.range_m[7] == pytest.approx(3.0 / DIRS[7][0], rel=0.02)  # 22.5 deg down: the wall
    with pytest.raises(ValueError, match="optical"):
        PointCloudSource(SPEC).push_depth(depth, f, f, 80, 60, 0.0)
