"""Rays against the analytic torus: random, grazing and near-surface rays within 1 cm of an
independent reference (dense sampling of the signed distance along the ray + bisection)."""

import numpy as np
import pytest

from mardpg_core.spec import DEFAULT_SPEC, ray_directions_world
from mardpg_sim.geometry import obstacle_sdf, quat_xyzw_to_matrix
from mardpg_sim.torus import TorusSet
from mardpg_sim.world import RAY_START_RADII, World

TOL_M = 0.01


def _random_tori(rng, n):
    tori = []
    for _ in range(n):
        q = rng.normal(size=4)
        tori.append(
            {
                "shape": "torus",
                "position": rng.uniform(-6, 6, 3).tolist(),
                "orientation": (q / np.linalg.norm(q)).tolist(),
                "major_radius": float(rng.uniform(2.0, 7.5)),
                "minor_radius": float(rng.uniform(0.3, 1.75)),
            }
        )
    return tori


def _surface_points(rng, torus, n):
    """(n, 3) points on the torus surface and their outward normals, world frame."""
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    R, r = torus["major_radius"], torus["minor_radius"]
    nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], -1)
    ring = np.stack([R * np.cos(u), R * np.sin(u), np.zeros(n)], -1)
    rot = quat_xyzw_to_matrix(np.asarray(torus["orientation"]))
    return (ring + r * nrm) @ rot.T + torus["position"], nrm @ rot.T


def _reference_first_hit(sdf, start, dirs, length, step):
    """First t in [0, length] with sdf <= 0 by sampling every ``step`` then 50 bisections;
    also the samples (t, sdf) for the depth checks."""
    ts = np.arange(0.0, length + step, step)
    ts[-1] = length
    vals = sdf((start[:, None, :] + ts[None, :, None] * dirs[:, None, :]).reshape(-1, 3))
    vals = vals.reshape(len(start), len(ts))
    neg = vals <= 0.0
    has = neg.any(axis=1)
    j = np.argmax(neg, axis=1)
    out = np.full(len(start), np.inf)
    out[has & (j == 0)] = 0.0
    idx = np.flatnonzero(has & (j > 0))
    lo, hi = ts[j[idx] - 1], ts[j[idx]]
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        inside = sdf(start[idx] + mid[:, None] * dirs[idx]) <= 0.0
        hi = np.where(inside, mid, hi)
        lo = np.where(inside, lo, mid)
    out[idx] = hi
    return out, ts, vals


def _check_against_reference(got, ref, ts, vals, surface_sdf):
    """The three conditions of "rays agree with the analytic surface within 1 cm"; returns the
    number of rays where the reference stepped over a graze the exact test found."""
    # 1. a reading is never more than 1 cm beyond a point where the ray is 1 cm deep
    before = ts[None, :] < got[:, None] - TOL_M
    deepest = np.where(before, vals, np.inf).min(axis=1)
    assert deepest.min() > -TOL_M, f"{(deepest <= -TOL_M).sum()} rays read past a surface"
    # 2. every reading lies on the surface (within 1 cm)
    hit = np.isfinite(got)
    assert np.abs(surface_sdf[hit]).max() < TOL_M
    # 3. readings agree with the reference, except grazes between its samples (read earlier,
    #    on the surface by 2.)
    with np.errstate(invalid="ignore"):  # inf - inf
        same = (np.abs(got - ref) < TOL_M) | (np.isinf(got) & np.isinf(ref))
    early = got < ref - TOL_M
    assert np.all(same | early)
    return int(early.sum())


def _rays(rng, tori, n_each):
    """Random rays, grazing rays (tangent at a surface point, offset ±5 mm along the normal)
    and rays starting 0–2 cm off the surface (outside and inside)."""
    starts, dirs, kinds = [], [], []
    for t in tori:
        s = rng.uniform(-12, 12, (n_each, 3)) + t["position"]
        d = rng.normal(size=(n_each, 3))
        starts.append(s)
        dirs.append(d)
        kinds.append(np.zeros(n_each, int))
        p, nrm = _surface_points(rng, t, n_each)
        tang = np.cross(nrm, rng.normal(size=(n_each, 3)))
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        back = rng.uniform(0.5, 8.0, n_each)
        starts.append(p - back[:, None] * tang + rng.uniform(-0.005, 0.005, (n_each, 1)) * nrm)
        dirs.append(tang)
        kinds.append(np.ones(n_each, int))
        p, nrm = _surface_points(rng, t, n_each)
        starts.append(p + rng.uniform(-0.02, 0.02, (n_each, 1)) * nrm)
        dirs.append(rng.normal(size=(n_each, 3)))
        kinds.append(np.full(n_each, 2))
    d = np.concatenate(dirs)
    return (
        np.concatenate(starts),
        d / np.linalg.norm(d, axis=1, keepdims=True),
        np.concatenate(kinds),
    )


def test_torus_rays_match_sdf_reference_within_1cm():
    rng = np.random.default_rng(3)
    tori = _random_tori(rng, 8)
    ts = TorusSet(tori)
    start, dirs, kind = _rays(rng, tori, 70)
    length = 9.49

    def sdf(pts):
        return np.min([obstacle_sdf(t, pts) for t in tori], axis=0)

    got = ts.first_hit_rays(start, dirs, length)
    ref, ts_, vals = _reference_first_hit(sdf, start, dirs, length, 0.02)
    both = np.isfinite(got) & np.isfinite(ref)
    assert both.sum() > 700 and (both & (kind == 1)).sum() > 250  # many hits, grazing included
    hit = np.isfinite(got)
    on = np.full(len(got), np.nan)
    on[hit] = sdf(start[hit] + got[hit, None] * dirs[hit])
    on[hit & (got == 0.0)] = 0.0  # started inside: reads 0
    assert np.all(sdf(start[got == 0.0]) <= 1e-9)
    early = _check_against_reference(got, ref, ts_, vals, on)
    assert early <= 0.01 * (kind == 1).sum()
    assert np.abs(on[hit & (got > 0)]).max() < 1e-6  # exact, not just within 1 cm


def test_torus_groups_give_the_same_ranges_as_single_rays():
    rng = np.random.default_rng(4)
    tori = _random_tori(rng, 8)
    ts = TorusSet(tori)
    origins = rng.uniform(-10, 10, (40, 3))
    dirs = rng.normal(size=(40, 25, 3))
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    grouped = ts.first_hit(origins, dirs, 0.51, 10.0)
    flat_o = np.repeat(origins, 25, axis=0)
    single = ts.first_hit(flat_o, dirs.reshape(-1, 1, 3), 0.51, 10.0).reshape(40, 25)
    assert np.array_equal(grouped, single)
    assert np.isfinite(grouped).sum() > 100
    # the offset start: same as casting from origin + 0.51 d over 9.49 m
    shifted = ts.first_hit_rays(flat_o + 0.51 * dirs.reshape(-1, 3), dirs.reshape(-1, 3), 9.49)
    a, b = shifted + 0.51, grouped.reshape(-1)
    assert np.array_equal(np.isinf(a), np.isinf(b))
    assert np.abs(a[np.isfinite(b)] - b[np.isfinite(b)]).max() < 1e-6


def test_ray_on_torus_axis_and_through_the_hole():
    torus = {
        "shape": "torus",
        "position": [0.0, 0.0, 0.0],
        "orientation": [0, 0, 0, 1],
        "major_radius": 4.0,
        "minor_radius": 1.0,
    }
    ts = TorusSet([torus])
    start = np.array(
        [
            [0.0, 0.0, -5.0],
            [-9.0, 0.0, 0.0],
            [-9.0, 0.0, 1.0],
            [-9.0, 0.0, 1.0 + 1e-6],
            [4.0, 0.0, 0.5],
            [-9.0, 0.0, 0.0],
        ]
    )
    dirs = np.array([[0, 0, 1.0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    got = ts.first_hit_rays(start, dirs, 20.0)
    assert got[0] == np.inf  # up the axis, through the hole
    assert got[1] == pytest.approx(4.0, abs=1e-9)  # outer equator at x = -5
    assert got[2] == pytest.approx(5.0, abs=1e-6)  # tangent to the top circle at x = -4
    assert got[3] == np.inf  # 1 µm above it
    assert got[4] == 0.0  # starts inside the tube
    assert got[5] == np.inf  # pointing away


def test_bad_torus_named():
    with pytest.raises(ValueError, match="major_radius > minor_radius"):
        TorusSet(
            [
                {
                    "position": [0, 0, 0],
                    "orientation": [0, 0, 0, 1],
                    "major_radius": 1.0,
                    "minor_radius": 1.0,
                }
            ]
        )


def test_ring_world_rays_agree_with_collision_sdf():
    """World.cast_rays in a generated rings world against the clearance SDF it collides on."""
    rng = np.random.default_rng(11)
    w = World.generate("rings", 0.1, 2, rng)
    rmax, r0 = DEFAULT_SPEC.range_max_m, DEFAULT_SPEC.uav_radius_m * RAY_START_RADII
    pts = rng.uniform([5, 5, 2], [75, 75, 58], (6000, 3))
    # near the tori: the rays this test is about
    pts = pts[
        (w.clearance_m(pts) > 0.6)
        & (w.tori.first_hit_rays(pts, np.tile([1.0, 0, 0], (6000, 1)), 30.0) < np.inf)
    ][:500]
    dirs = rng.normal(size=pts.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    got = w.cast_rays(pts, dirs, np.zeros(len(pts), dtype=int))
    start = pts + r0 * dirs
    ref, ts_, vals = _reference_first_hit(w.clearance_m, start, dirs, rmax - r0, 0.05)
    assert (ref < rmax - r0).sum() > 120
    t = np.where(got < rmax, got - r0, np.inf)
    on = np.full(len(t), np.nan)
    on[t < np.inf] = w.clearance_m(start[t < np.inf] + t[t < np.inf, None] * dirs[t < np.inf])
    ref = np.where(ref < rmax - r0, ref, np.inf)
    assert _check_against_reference(t, ref, ts_, vals, on) <= 2
    w.close()


def _digest_rays():
    rng = np.random.default_rng(5)
    tori = _random_tori(rng, 8)
    ts = TorusSet(tori)
    start, dirs, _ = _rays(rng, tori, 70)
    origins = rng.uniform(-10, 10, (60, 3))
    gdirs = rng.normal(size=(60, 25, 3))
    gdirs /= np.linalg.norm(gdirs, axis=2, keepdims=True)
    return ts, start, dirs, origins, gdirs


def _torus_digest(method: str) -> str:
    """sha256 of first_hit over random, grazing and near-surface rays, grouped and single."""
    import hashlib

    ts, start, dirs, origins, gdirs = _digest_rays()
    cast = getattr(ts, method)
    h = hashlib.sha256()
    h.update(cast(start[:, None, :], dirs[:, None, :], 0.0, 9.49).tobytes())
    h.update(cast(origins, gdirs, 0.51, 10.0).tobytes())
    return h.hexdigest()


def test_torus_ranges_bit_identical():
    """The numpy reference is pinned on the first analytic implementation (faster culls may
    drop only pairs that cannot hit, the surviving pairs' arithmetic is unchanged); the
    compiled kernel is pinned on its own first version."""
    assert (
        _torus_digest("first_hit_numpy")
        == "63aa27e78609522d19e5f55bd4c29b6b4bc4c948e59010171216c735d0c32ea3"
    )
    assert _torus_digest("first_hit") == (
        "813df6675fc28fda6ec43cd8bd442e7d4757d37b307c0c7d26133fa7c19fbcbf"
    )


def test_compiled_kernel_agrees_with_numpy_reference():
    """Same hits and misses as the vectorised reference, ranges within 1e-9 m, on the pinned
    rays (grazing and near-surface ones included) and on the rangefinder fans of ring worlds."""
    ts, start, dirs, origins, gdirs = _digest_rays()
    cases = [(ts, start[:, None, :], dirs[:, None, :], 0.0, 9.49), (ts, origins, gdirs, 0.51, 10.0)]
    for seed in range(4):
        rng = np.random.default_rng(seed)
        w = World.generate("rings", 0.05 + 0.1 * seed, 10, rng)
        o = np.concatenate([w.starts, rng.uniform(w.starts.min(0), w.goals.max(0), (60, 3))])
        fan = ray_directions_world(rng.uniform(-np.pi, np.pi, len(o)), DEFAULT_SPEC)
        cases.append((w.tori, o, fan, 0.51, 10.0))
        w.close()
    hits = 0
    for tori, o, d, t0, t1 in cases:
        got, ref = tori.first_hit(o, d, t0, t1), tori.first_hit_numpy(o, d, t0, t1)
        assert np.array_equal(np.isinf(got), np.isinf(ref))
        fin = np.isfinite(ref)
        hits += fin.sum()
        assert np.abs(got[fin] - ref[fin]).max() < 1e-9
    assert hits > 3000
