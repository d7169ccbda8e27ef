"""ORCA-3D baseline on the real RVO2-3D library: geometry, steering, avoidance."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rvo23d")
pytest.importorskip("pybullet")

from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402
from mardpg_sim.baselines.orca import Orca3DPolicy, steer_towards  # noqa: E402
from mardpg_sim.baselines.surface_points import SurfacePoints  # noqa: E402
from mardpg_sim.core import SimConfig  # noqa: E402
from mardpg_sim.evaluation import evaluate_records  # noqa: E402
from mardpg_sim.geometry import obstacle_sdf  # noqa: E402
from mardpg_sim.metrics import ARRIVED, COLLIDED  # noqa: E402


def _random_obstacles(rng):
    q = lambda: list(rng.normal(size=4) / 1.0)  # noqa: E731
    obs = [{"shape": "box", "position": [0, 0, 0], "orientation": q(), "half_extents": [1, 2, 3]}]
    obs += [
        {
            "shape": "cylinder",
            "position": [3, 0, 0],
            "orientation": q(),
            "radius": 1.0,
            "height": 4.0,
        }
    ]
    obs += [{"shape": "sphere", "position": [0, 3, 0], "orientation": [0, 0, 0, 1], "radius": 2.0}]
    obs += [
        {
            "shape": "torus",
            "position": [0, 0, 2],
            "orientation": q(),
            "major_radius": 3.0,
            "minor_radius": 0.5,
        }
    ]
    return obs


def test_nearest_surface_points_agree_with_the_simulators_sdf():
    rng = np.random.default_rng(3)
    obs = _random_obstacles(rng)
    sp = SurfacePoints(obs)
    p = rng.uniform(-8, 8, size=(500, 3))
    pts, d = sp.nearest_points(p)
    order = [o for s in SurfacePoints.SHAPES for o in obs if o["shape"] == s]
    sdf = np.stack([obstacle_sdf(o, p) for o in order], axis=1)
    np.testing.assert_allclose(d, np.abs(sdf), atol=1e-9)
    on_surface = np.stack([obstacle_sdf(o, pts[:, k]) for k, o in enumerate(order)], axis=1)
    np.testing.assert_allclose(on_surface, 0.0, atol=1e-9)


def test_world_box_faces_are_surfaces():
    sp = SurfacePoints([], ((0, 0, 0), (80, 80, 60)))
    pts, d = sp.nearest_points(np.array([[1.0, 40.0, 30.0]]))
    assert d.min() == pytest.approx(1.0)
    np.testing.assert_allclose(pts[0, np.argmin(d[0])], [0.0, 40.0, 30.0])


def test_steering_respects_the_kinematic_limits():
    s = DEFAULT_SPEC
    a = steer_towards(
        np.array([[0.0, 5.0, 0.0], [5.0, 0.0, 5.0], [0.0, 0.0, 0.0]]), np.zeros(3), np.zeros(3), s
    )
    assert a[0, 0] == pytest.approx(1.0)  # 90° left, clipped to the steering limit
    assert a[1, 1] == pytest.approx(1.0)  # 45° climb wanted, π/6 per step allowed
    np.testing.assert_allclose(a[2], 0.0)  # no command: keep heading and climb
    assert np.all(np.abs(a) <= 1.0)


def _head_on_config():
    # two UAVs flying straight at each other in free space (0.2 m lateral offset)
    starts = ((20.0, 40.0, 30.0), (60.0, 40.2, 30.0))
    goals = ((60.0, 40.0, 30.0), (20.0, 40.2, 30.0))
    return SimConfig(
        scene="custom", uavs=2, obstacles=(), starts=starts, goals=goals, max_steps=200
    )


def test_orca_avoids_a_head_on_pair_and_greedy_does_not():
    from mardpg_sim.baselines import GreedyPolicy

    cfg = _head_on_config()
    orca = evaluate_records(Orca3DPolicy(), cfg, [1], keep_trajectories=True)[0]
    assert list(orca.outcome) == [ARRIVED, ARRIVED]
    traj = orca.trajectory_m
    sep = np.linalg.norm(traj[:, 0] - traj[:, 1], axis=-1)
    assert sep.min() > 2 * DEFAULT_SPEC.uav_radius_m
    greedy = evaluate_records(GreedyPolicy(), cfg, [1])[0]
    assert list(greedy.outcome) == [COLLIDED, COLLIDED]


def test_orca_avoids_a_wall_that_greedy_hits():
    from mardpg_sim.baselines import GreedyPolicy

    wall = {
        "shape": "box",
        "position": [40.0, 40.0, 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [1.0, 6.0, 30.0],
    }
    cfg = SimConfig(
        scene="custom",
        uavs=1,
        obstacles=(wall,),
        starts=((20.0, 40.0, 30.0),),
        goals=((60.0, 40.0, 30.0),),
        max_steps=300,
    )
    assert evaluate_records(Orca3DPolicy(), cfg, [1])[0].outcome[0] == ARRIVED
    assert evaluate_records(GreedyPolicy(), cfg, [1])[0].outcome[0] == COLLIDED


def test_rays_obstacle_source_runs_and_bad_source_is_rejected():
    cfg = SimConfig(scene="pillars", density=0.1, density_scale="volume", uavs=2, max_steps=30)
    rec = evaluate_records(Orca3DPolicy(obstacle_source="rays"), cfg, [7])[0]
    assert rec.outcome.shape == (2,)
    with pytest.raises(ValueError, match="obstacle_source"):
        Orca3DPolicy(obstacle_source="lidar")
