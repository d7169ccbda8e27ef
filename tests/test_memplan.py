"""Sensed-memory planner: what it remembers, that memory steers it, its own-sensing contract."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from mardpg_core.planner import MemoryPlannerPolicy  # noqa: E402
from mardpg_sim.baselines import make_baseline  # noqa: E402
from mardpg_sim.core import MultiUAVSim, SimConfig  # noqa: E402
from mardpg_sim.evaluation import eval_seeds, evaluate  # noqa: E402


def _open_world(n=1, goal=(60.0, 40.0, 30.0)):
    starts = tuple((20.0, 40.0 + 6.0 * i, 30.0) for i in range(n))
    goals = tuple((goal[0], goal[1] + 6.0 * i, goal[2]) for i in range(n))
    return SimConfig(scene="custom", uavs=n, obstacles=(), starts=starts, goals=goals)


def test_remembered_hits_lie_on_the_obstacles():
    cfg = SimConfig(scene="pillars", uavs=3, density=0.2, density_scale="volume")
    sim, pol = MultiUAVSim(cfg), MemoryPlannerPolicy(cfg.spec)
    try:
        obs = sim.reset(5)
        pol.reset(sim)
        for _ in range(30):
            obs, *_ = sim.step(pol.act(obs, sim))
        pts = pol._hits[pol._valid]
        assert len(pts) > 50
        # each hit is on a surface: an obstacle or the floor/ceiling (rays stop there)
        assert np.abs(sim.world.clearance_m(pts)).max() < 0.05
    finally:
        sim.close()


def test_a_remembered_wall_turns_it_and_an_empty_memory_flies_straight():
    cfg = _open_world()
    sim, pol = MultiUAVSim(cfg), MemoryPlannerPolicy(cfg.spec)
    try:
        obs = sim.reset(0)
        pol.reset(sim)
        a_free = pol.act(obs, sim)
        np.testing.assert_allclose(a_free, 0.0, atol=1e-9)  # goal straight ahead, nothing seen
        pol.reset(sim)  # slot 0 takes the next observation; slots 1.. hold a wall 4 m ahead
        y, z = np.meshgrid(np.arange(34.0, 46.01, 0.4), np.arange(24.0, 36.01, 0.4))
        wall = np.stack([np.full(y.size, 24.0), y.ravel(), z.ravel()], axis=1)
        k, r = pol.memory_steps - 1, cfg.spec.n_rays
        assert len(wall) <= k * r
        pol._hits[0, 1:] = np.vstack([wall, np.repeat(wall[:1], k * r - len(wall), 0)]).reshape(
            k, r, 3
        )
        pol._valid[0, 1:] = True
        a_wall = pol.act(obs, sim)
        assert np.abs(a_wall[0]).max() > 0.4  # it steers off the remembered wall
        for _ in range(20):  # and flies round it (the world itself is empty)
            obs, *_ = sim.step(pol.act(obs, sim))
            assert np.abs(sim.pos[0, 0] - 24.0) > 0.5 + 0.3 or not (
                34.0 <= sim.pos[0, 1] <= 46.0 and 24.0 <= sim.pos[0, 2] <= 36.0
            )
    finally:
        sim.close()


def test_each_uav_acts_on_its_own_sensing_only():
    cfg = SimConfig(scene="pillars", uavs=3, density=0.2, density_scale="volume")
    sim = MultiUAVSim(cfg)
    try:
        obs = sim.reset(7)
        a, b = MemoryPlannerPolicy(cfg.spec), MemoryPlannerPolicy(cfg.spec)
        a.reset(sim)
        b.reset(sim)
        other = obs.copy()
        other[1:, 2:27] = 0.05  # the other UAVs' rangefinders read walls everywhere
        np.testing.assert_array_equal(a.act(obs, sim)[0], b.act(other, sim)[0])
    finally:
        sim.close()


def test_turning_circles_are_flyable():
    s = MemoryPlannerPolicy().spec
    pol = MemoryPlannerPolicy(s)
    pts = np.zeros((1, 2, 1, 3))
    pts[0, 1, 0] = [s.step_length_m, 0.0, 5.0]  # last step along +x at z = 5
    pts[0, 0, 0, 2] = 5.0
    circ = pol._loiter_points(pts, np.zeros((1, 3)))[0, :, :, 0]  # (2, L, 3)
    for side, sg in enumerate((1.0, -1.0)):
        c = circ[side]
        path = np.vstack([pts[0, 1, 0], c])
        step = np.linalg.norm(np.diff(path, axis=0), axis=1)
        np.testing.assert_allclose(step, s.step_length_m, rtol=1e-9)  # one step each
        assert np.all(np.sign(c[:3, 1]) == sg)  # left circle bends to +y, right to -y
        np.testing.assert_allclose(c[-1], pts[0, 1, 0], atol=1e-9)  # closes on itself
        assert np.all(c[:, 2] == 5.0)


def test_it_flies_pillars_with_fewer_collisions_than_gap():
    cfg = SimConfig(scene="pillars", uavs=5, density=0.2, density_scale="volume")
    seeds = eval_seeds(2, 2)
    mem = evaluate(make_baseline("memplan"), cfg, seeds)
    gap = evaluate(make_baseline("gap"), cfg, seeds)
    assert mem["success_rate"] >= 0.8
    assert mem["collision_rate"] <= gap["collision_rate"]


def test_it_still_flies_with_sigma_half_a_metre_noise():
    """Noisy readings scatter hits up to a metre in front of the surfaces, and every primitive
    can be blocked at once. The fallback must then steer away from the hits, not at the goal
    (with the old fallback, straight at the goal, it got 37 % at σ = 0.5, 6 UAVs, 10 worlds)."""
    cfg = SimConfig(scene="pillars", uavs=5, density=0.2, density_scale="volume", range_sigma=0.5)
    assert evaluate(make_baseline("memplan"), cfg, eval_seeds(2, 2))["success_rate"] >= 0.6


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="memplan"):
        MemoryPlannerPolicy(horizon=0)
    with pytest.raises(RuntimeError, match="reset"):
        MemoryPlannerPolicy().act(np.zeros((1, 30)))
