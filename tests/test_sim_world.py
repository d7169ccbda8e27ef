"""World generation, density, rays against independent analytic intersections."""

import json

import numpy as np
import pytest

from mardpg_core.spec import DEFAULT_SPEC
from mardpg_sim.core import MultiUAVSim, SimConfig
from mardpg_sim.world import SCENES, World


def _quat_matrix(q):
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _ray_hit(o, d, ob):
    """Independent ray–primitive intersection: smallest t >= 0 or inf (origin outside)."""
    R = _quat_matrix(ob["orientation"])
    lo_ = R.T @ (o - np.asarray(ob["position"]))
    ld = R.T @ d
    s = ob["shape"]
    if s == "sphere":
        b = lo_ @ ld
        c = lo_ @ lo_ - ob["radius"] ** 2
        disc = b * b - c
        if disc < 0:
            return np.inf
        t = -b - np.sqrt(disc)
        return t if t >= 0 else np.inf
    if s == "box":
        h = np.asarray(ob["half_extents"])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-h - lo_) / ld, (h - lo_) / ld
        tmin = np.nanmax(np.minimum(t1, t2))
        tmax = np.nanmin(np.maximum(t1, t2))
        return tmin if (tmax >= tmin and tmin >= 0) else np.inf
    if s == "cylinder":
        r, hh = ob["radius"], ob["height"] / 2
        best = np.inf
        a = ld[0] ** 2 + ld[1] ** 2
        if a > 1e-12:
            b = lo_[0] * ld[0] + lo_[1] * ld[1]
            c = lo_[0] ** 2 + lo_[1] ** 2 - r * r
            disc = b * b - a * c
            if disc >= 0:
                t = (-b - np.sqrt(disc)) / a
                if t >= 0 and abs(lo_[2] + t * ld[2]) <= hh:
                    best = t
        if abs(ld[2]) > 1e-12:
            for zc in (-hh, hh):
                t = (zc - lo_[2]) / ld[2]
                p = lo_ + t * ld
                if t >= 0 and p[0] ** 2 + p[1] ** 2 <= r * r:
                    best = min(best, t)
        return best
    raise AssertionError(s)


def _analytic_ranges(origins, dirs, obstacles, height, rmax):
    out = np.full(len(origins), rmax)
    for k, (o, d) in enumerate(zip(origins, dirs)):
        t = np.inf
        for ob in obstacles:
            t = min(t, _ray_hit(o, d, ob))
        if d[2] < 0:
            t = min(t, -o[2] / d[2])
        if d[2] > 0:
            t = min(t, (height - o[2]) / d[2])
        out[k] = min(t, rmax)
    return out


def test_rays_match_analytic_primitives_within_1cm():
    rng = np.random.default_rng(7)
    obstacles = []
    for i in range(40):
        x, y, z = rng.uniform([5, 5, 5], [35, 35, 25])
        kind = ("box", "cylinder", "sphere")[i % 3]
        q = rng.normal(size=4)
        q = (q / np.linalg.norm(q)).tolist()
        if kind == "box":
            obstacles.append(
                {
                    "shape": "box",
                    "position": [x, y, z],
                    "orientation": q,
                    "half_extents": rng.uniform(0.5, 3, 3).tolist(),
                }
            )
        elif kind == "cylinder":
            obstacles.append(
                {
                    "shape": "cylinder",
                    "position": [x, y, z],
                    "orientation": q,
                    "radius": float(rng.uniform(0.5, 4)),
                    "height": float(rng.uniform(2, 20)),
                }
            )
        else:
            obstacles.append(
                {
                    "shape": "sphere",
                    "position": [x, y, z],
                    "orientation": [0, 0, 0, 1],
                    "radius": float(rng.uniform(0.5, 4)),
                }
            )
    w = World(obstacles, np.zeros((1, 3)), np.ones((1, 3)))
    # origins in free space (>= 1 m from everything) so the hit is never inside the start offset
    pts = rng.uniform([0, 0, 1], [40, 40, 30], (4000, 3))
    pts = pts[w.clearance_m(pts) > 1.0][:600]
    dirs = rng.normal(size=(len(pts), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    got = w.cast_rays(pts, dirs, np.zeros(len(pts), dtype=int))
    want = _analytic_ranges(pts, dirs, obstacles, w.cfg.height_m, DEFAULT_SPEC.range_max_m)
    hits = want < DEFAULT_SPEC.range_max_m
    assert hits.sum() > 100  # the test exercises many real hits
    err = np.abs(got - want)
    assert err.max() < 0.01, f"max ray error {err.max():.4f} m"
    w.close()


def test_other_uavs_visible_own_body_masked():
    starts = np.array([[10.0, 10.0, 20.0], [15.0, 10.0, 20.0]])
    w = World([], starts, starts + 30)
    w.set_uav_positions(starts, np.array([True, True]))
    fwd = np.array([[1.0, 0.0, 0.0]])
    r = w.cast_rays(starts[:1], fwd, np.array([0]))
    assert abs(r[0] - (5.0 - DEFAULT_SPEC.uav_radius_m)) < 0.01  # sees the other UAV's sphere
    back = w.cast_rays(starts[1:], -fwd, np.array([1]))
    assert abs(back[0] - 4.5) < 0.01
    w.set_uav_positions(starts, np.array([True, False]))  # a finished UAV disappears
    assert w.cast_rays(starts[:1], fwd, np.array([0]))[0] == DEFAULT_SPEC.range_max_m
    w.close()


def _mc_inside(obstacles, pts):
    inside = np.zeros(len(pts), dtype=bool)
    for ob in obstacles:
        R = _quat_matrix(ob["orientation"])
        loc = (pts - np.asarray(ob["position"])) @ R
        s = ob["shape"]
        if s == "box":
            inside |= np.all(np.abs(loc) <= np.asarray(ob["half_extents"]), axis=1)
        elif s == "cylinder":
            inside |= (np.hypot(loc[:, 0], loc[:, 1]) <= ob["radius"]) & (
                np.abs(loc[:, 2]) <= ob["height"] / 2
            )
        elif s == "sphere":
            inside |= np.linalg.norm(loc, axis=1) <= ob["radius"]
        else:
            a = np.hypot(loc[:, 0], loc[:, 1]) - ob["major_radius"]
            inside |= np.hypot(a, loc[:, 2]) <= ob["minor_radius"]
    return inside


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("density", [0.1, 0.3, 0.5])
def test_density_within_15_percent(scene, density):
    rng = np.random.default_rng(3)
    w = World.generate(scene, density, 5, rng)
    pts = np.random.default_rng(11).uniform([0, 0, 0], [80, 80, 60], (60_000, 3))
    measured = _mc_inside(w.obstacles, pts).mean()
    assert abs(measured - density) <= 0.15 * density, (scene, density, measured)
    # starts and goals keep their clearance
    assert (w.clearance_m(np.concatenate([w.starts, w.goals])) >= 2.99).all()
    json.dumps(w.obstacles)  # JSON-serialisable primitives
    w.close()


def test_starts_goals_far_apart_and_crossing():
    w = World.generate("pillars", 0.1, 5, np.random.default_rng(0))
    d = np.linalg.norm(w.goals - w.starts, axis=1)
    assert (d > 40).all()
    centre = np.array([40.0, 40.0])
    # every straight path passes within 15 m of the centre, so paths cross
    for s, g in zip(w.starts[:, :2], w.goals[:, :2]):
        t = np.clip(np.dot(centre - s, g - s) / np.dot(g - s, g - s), 0, 1)
        assert np.linalg.norm(s + t * (g - s) - centre) < 15
    w.close()


@pytest.mark.parametrize("scene", SCENES)
def test_world_deterministic_per_seed(scene):
    a = MultiUAVSim(SimConfig(scene=scene, density=0.2, uavs=3))
    b = MultiUAVSim(SimConfig(scene=scene, density=0.2, uavs=3))
    oa, ob = a.reset(5), b.reset(5)
    assert a.world.obstacles == b.world.obstacles
    np.testing.assert_array_equal(oa, ob)
    rng = np.random.default_rng(0)
    for _ in range(30):
        act = rng.uniform(-1, 1, (3, 2))
        ra, rb = a.step(act), b.step(act)
        for x, y in zip(ra, rb):
            np.testing.assert_array_equal(x, y)
    assert a.reset(6) is not None and a.world.obstacles != b.world.obstacles
    a.close()
    b.close()


@pytest.mark.parametrize("scene", SCENES)
def test_culled_group_cast_equals_the_full_cast(scene):
    """cast_groups sends Bullet only the rays of UAVs near a Bullet body; every range equals
    cast_rays' (all rays through Bullet), near the floor, the ceiling, obstacles and UAVs."""
    from mardpg_core.spec import ray_directions_world

    rng = np.random.default_rng(7)
    n = 12
    w = World.generate(scene, 0.15, n, rng)
    checked = 0
    for trial in range(30):
        pos = rng.uniform([-5, -5, 0.6], [85, 85, 59.4], (n, 3))
        if trial % 3 == 0:  # a cluster: UAVs within each other's reach
            pos[: n // 2] = pos[0] + rng.uniform(-6, 6, (n // 2, 3))
        active = rng.uniform(size=n) < 0.8
        w.set_uav_positions(pos, active)
        who = np.flatnonzero(active)
        dirs = ray_directions_world(rng.uniform(-np.pi, np.pi, who.size))
        got = w.cast_groups(pos[who], dirs, who)
        want = w.cast_rays(np.repeat(pos[who], 25, axis=0), dirs.reshape(-1, 3), np.repeat(who, 25))
        assert np.array_equal(got.reshape(-1), want)
        checked += int((want < DEFAULT_SPEC.range_max_m).sum())
    assert checked > 200  # many hits among the compared rays
    w.close()


@pytest.mark.parametrize("scene", ["pillars", "cylinders", "forest"])
def test_box_cull_sends_bullet_only_rays_near_obstacles(scene):
    """In worlds of Bullet obstacles, a ray goes to Bullet only if its segment crosses an
    obstacle's (grown) bounding box: fewer rays are sent, and every range, grazing rays from
    UAVs just outside the boxes' corners and edges included, equals the all-Bullet cast."""
    from mardpg_core.spec import ray_directions_world

    rng = np.random.default_rng(11)
    n = 10
    w = World.generate(scene, 0.3, n, rng)
    sent = []
    batch = w._ray_test_batch

    def counting(start, end, **kw):
        sent.append(len(start))
        return batch(start, end, **kw)

    w._ray_test_batch = counting
    lo, hi = w._box_lo, w._box_hi
    total = hits = 0
    for trial in range(40):
        if trial % 2:  # just outside a box: at a corner or an edge, rays graze it
            b = rng.integers(len(lo), size=n)
            corner = np.where(rng.uniform(size=(n, 3)) < 0.5, lo[b], hi[b])
            pos = corner + rng.choice([-1.0, 1.0], (n, 3)) * rng.uniform(0.3, 1.5, (n, 3))
            pos[:, 2] = np.clip(pos[:, 2], 12.0, 48.0)  # away from the floor and the ceiling
        else:
            pos = rng.uniform([0, 0, 12], [80, 80, 48], (n, 3))
        w.set_uav_positions(pos, np.ones(n, dtype=bool))
        who = np.arange(n)
        dirs = ray_directions_world(rng.uniform(-np.pi, np.pi, n))
        got = w.cast_groups(pos, dirs, who)
        want = w.cast_rays(np.repeat(pos, 25, axis=0), dirs.reshape(-1, 3), np.repeat(who, 25))
        assert np.array_equal(got.reshape(-1), want)
        total += want.size
        hits += int((want < DEFAULT_SPEC.range_max_m).sum())
    # cast_rays sends all of its rays; cast_groups sent the rest of `sent`
    culled_sent = sum(sent) - total
    assert hits > 300
    assert hits <= culled_sent < total
    w.close()


def test_ray_box_kernel_marks_crossing_segments_only():
    from mardpg_sim._cull_kernel import rays_near_boxes

    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    pos = np.array([[-1.0, 0.5, 0.5]])
    start = np.array(
        [
            [-1.0, 0.5, 0.5],  # along +x through the box
            [-1.0, 1.0, 0.5],  # along +x on its face y = 1 (touching counts)
            [-1.0, 1.01, 0.5],  # along +x just past it
            [-1.0, 0.5, 0.5],  # along -x, away from it
            [-1.0, 0.5, 0.5],  # stops short of it
            [0.5, 0.5, 2.0],  # along -z into it (two direction components are 0)
        ]
    )
    end = start + np.array(
        [[3, 0, 0], [3, 0, 0], [3, 0, 0], [-3, 0, 0], [0.9, 0, 0], [0, 0, -3]], dtype=float
    )
    need = np.empty(len(start), dtype=bool)
    uav_need = np.zeros(1, dtype=bool)
    pos1 = pos  # one UAV, its six rays
    n = rays_near_boxes(pos1, start, end, uav_need, lo, hi, 10.0, need)
    assert need.tolist() == [True, True, False, False, False, True] and n == 3
    # a UAV that must send everything (floor, ceiling or another UAV in reach) marks all
    n = rays_near_boxes(pos1, start, end, np.ones(1, dtype=bool), lo, hi, 10.0, need)
    assert need.all() and n == 6
    # boxes beyond reach of the UAV are not tested
    n = rays_near_boxes(pos1, start, end, uav_need, lo + 50, hi + 50, 10.0, need)
    assert not need.any() and n == 0
    # no UAV, no ray
    none = np.empty((0, 3))
    assert rays_near_boxes(none, none, none, uav_need[:0], lo, hi, 10.0, need[:0]) == 0


@pytest.mark.parametrize("scene", SCENES)
def test_compiled_grid_sdf_bit_identical_to_numpy_and_exact(scene):
    """The step's clearance (the compiled grid kernel) is bit-identical to the vectorised numpy
    reference, and equal to the brute-force SDF over every obstacle below the cutoff."""
    from mardpg_sim.world import CLEARANCE_CUTOFF_M

    rng = np.random.default_rng(7)
    w = World.generate(scene, 0.3, 5, rng)
    pts = rng.uniform([-8, -8, -4], [88, 88, 64], (4000, 3))  # outside the grid too
    oset = w.obstacle_set
    for cutoff in (CLEARANCE_CUTOFF_M, 1.5):
        got = oset.sdf(pts, cutoff)
        assert np.array_equal(got.view(np.int64), oset.sdf_numpy(pts, cutoff).view(np.int64))
        exact = oset.sdf(pts)  # no cutoff: every obstacle
        near = exact < cutoff
        assert 200 < near.sum() < len(pts)
        assert np.array_equal(got[near], exact[near])
        assert (got[~near] == cutoff).all()
    assert oset.sdf(pts[:0], CLEARANCE_CUTOFF_M).shape == (0,)
    w.close()
