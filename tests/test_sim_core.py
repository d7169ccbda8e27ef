"""Kinematics, reward, events, observation builder, PettingZoo API, collectors, bad input."""

import math
import subprocess
import sys

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from mardpg_core.spec import DEFAULT_SPEC, add_range_noise, build_observation, step_kinematics
from mardpg_sim import make_env
from mardpg_sim.collector import ProcVecSim, VecSim
from mardpg_sim.core import (
    EVENT_ARRIVED,
    EVENT_COLLIDED,
    EVENT_TRAPPED,
    HIT_BOUNDS,
    HIT_NONE,
    HIT_OBSTACLE,
    HIT_UAV,
    MultiUAVSim,
    RewardConfig,
    SimConfig,
)
from mardpg_sim.world import SCENES

SPEC = DEFAULT_SPEC


def test_equation_1_step_by_step():
    pos = np.array([[1.0, 2.0, 3.0]])
    th, ph = np.array([0.3]), np.array([0.1])
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, (1, 2)) * 0.5
        p2, th2, ph2 = step_kinematics(pos, th, ph, a, SPEC)
        rho, tau = a[0] * math.pi / 6
        t_exp = (th[0] + rho + math.pi) % (2 * math.pi) - math.pi
        f_exp = th[0] * 0 + ph[0] + tau
        v = SPEC.speed_m_s * SPEC.step_dt_s
        x = pos[0, 0] + v * math.cos(th[0] + rho) * math.cos(f_exp)
        y = pos[0, 1] + v * math.sin(th[0] + rho) * math.cos(f_exp)
        z = pos[0, 2] + v * math.sin(f_exp)
        assert th2[0] == pytest.approx(t_exp)
        assert ph2[0] == pytest.approx(f_exp)
        np.testing.assert_allclose(p2[0], [x, y, z], atol=1e-12)
        pos, th, ph = p2, th2, ph2


def test_climb_clipped_and_actions_validated():
    p2, _, ph = step_kinematics(
        np.zeros((1, 3)), np.zeros(1), np.array([0.7]), np.array([[0, 1.0]])
    )
    assert ph[0] == pytest.approx(SPEC.max_climb_rad)
    with pytest.raises(ValueError, match="NaN"):
        step_kinematics(np.zeros((1, 3)), np.zeros(1), np.zeros(1), np.array([[np.nan, 0]]))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        step_kinematics(np.zeros((1, 3)), np.zeros(1), np.zeros(1), np.array([[1.5, 0]]))


def _custom(obstacles, starts, goals, **kw):
    n = len(starts)
    cfg = SimConfig(
        scene="custom",
        uavs=n,
        obstacles=tuple(obstacles),
        starts=tuple(map(tuple, starts)),
        goals=tuple(map(tuple, goals)),
        **kw,
    )
    sim = MultiUAVSim(cfg)
    sim.reset(0)
    return sim


def test_reward_terms_hand_computed():
    # one UAV heading +x, a wall 3.0 m ahead of the centre after the step
    wall = {
        "shape": "box",
        "position": [23.0 + 0.5, 20.0, 20.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [0.5, 5.0, 5.0],
    }
    sim = _custom([wall], [[19.5, 20.0, 20.0]], [[19.5, 60.0, 20.0]])
    sim.heading[:] = 0.0
    d0 = np.linalg.norm(sim.goal - sim.pos, axis=1)[0]
    sim.dist_goal[:] = d0
    _, r, ev, _ = sim.step(np.zeros((1, 2)))
    # after the step: x = 20.0, wall face at 23.0 -> obstacle clearance 3.0 - R
    d1 = np.linalg.norm(sim.goal - sim.pos, axis=1)[0]
    dmin = 3.0 - SPEC.uav_radius_m
    rc = RewardConfig()
    free = 0.0  # the forward ray hits the wall (3 m < 10 m)
    expected = (
        0.45 * rc.alpha * (d0 - d1)
        + 0.3 * (-rc.lam * math.exp(-rc.sigma * dmin))
        + 0.15 * rc.r_free * free
        + 0.1 * rc.r_step
    )
    assert r[0] == pytest.approx(expected, abs=1e-9)
    assert ev[0] == 0
    assert sim.ranges_m[0, 12] == pytest.approx(3.0, abs=0.01)


def test_reward_free_space_and_transfer():
    sim = _custom([], [[20.0, 20.0, 30.0]], [[60.0, 20.0, 30.0]])
    _, r, _, _ = sim.step(np.zeros((1, 2)))  # flying straight at the goal, 0.5 m closer
    rc = RewardConfig()
    dmin = 30.0 - 0.5  # floor/ceiling at 30 m
    expected = (
        0.45 * rc.alpha * 0.5
        + 0.3 * (-rc.lam * math.exp(-rc.sigma * dmin))
        + 0.15 * rc.r_free
        + 0.1 * rc.r_step
    )
    assert r[0] == pytest.approx(expected, abs=1e-9)


def test_events_arrive_collide_trap():
    wall = {
        "shape": "box",
        "position": [30.0, 40.0, 20.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [0.5, 5.0, 5.0],
    }
    starts = [[20.0, 20.0, 20.0], [27.0, 40.0, 20.0], [10.0, 70.0, 20.0]]
    goals = [[23.0, 20.0, 20.0], [45.0, 40.0, 20.0], [10.0, 10.0, 20.0]]
    sim = _custom(
        [wall],
        starts,
        goals,
        max_steps=12,
        reward=RewardConfig(arrival_bonus=10.0, collision_penalty=-7.0),
    )
    events = {}
    total = np.zeros(3)
    while not sim.all_done:
        _, r, ev, done = sim.step(np.zeros((3, 2)))
        total += r
        for i in np.flatnonzero(ev):
            events[i] = (int(ev[i]), sim.t, r[i])
    assert events[0][0] == EVENT_ARRIVED  # 3 m to go, arrival radius 2 m -> 2 steps
    assert events[0][1] == 2 and events[0][2] > 9.0
    assert events[1][0] == EVENT_COLLIDED  # wall face at 29.5, R = 0.5 -> collides at x > 29.0
    assert events[1][2] < -6.0
    assert events[2][0] == EVENT_TRAPPED and events[2][1] == 12
    assert sim.path_length_m[2] == pytest.approx(12 * 0.5)
    np.testing.assert_array_equal(sim.outcome, [EVENT_ARRIVED, EVENT_COLLIDED, EVENT_TRAPPED])
    np.testing.assert_array_equal(sim.hit, [HIT_NONE, HIT_OBSTACLE, HIT_NONE])


def test_uav_uav_collision_and_out_of_bounds():
    sim = _custom(
        [], [[20.0, 20.0, 20.0], [21.4, 20.0, 20.0]], [[60.0, 20.0, 20.0], [60.0, 22.0, 20.0]]
    )
    sim.heading[:] = [0.0, math.pi]  # head-on, 1.4 m apart: after one step 0.4 m < 2R
    _, _, ev, _ = sim.step(np.zeros((2, 2)))
    assert (ev == EVENT_COLLIDED).all()
    np.testing.assert_array_equal(sim.hit, [HIT_UAV, HIT_UAV])
    sim = _custom([], [[0.3, 20.0, 20.0]], [[60.0, 20.0, 20.0]])
    sim.heading[:] = math.pi
    _, _, ev, _ = sim.step(np.zeros((1, 2)))
    assert ev[0] == EVENT_COLLIDED and sim.hit[0] == HIT_BOUNDS
    sim.reset(0)
    assert sim.hit[0] == HIT_NONE


def test_noise_symmetric_and_clipped():
    rng = np.random.default_rng(0)
    r = np.full((2000, 25), 5.0)
    n = add_range_noise(r, 0.5, rng)
    assert abs((n - r).mean()) < 0.01 and abs((n - r).std() - 0.5) < 0.02
    edge = add_range_noise(
        np.tile([0.0, 10.0], (5000, 1)),
        0.5,
        rng,
        SPEC.__class__(ray_yaw_deg=(0.0,), ray_pitch_deg=(0.0, 1.0)),
    )
    assert edge.min() >= 0.0 and edge.max() <= 10.0
    assert (edge[:, 0] > 0).mean() > 0.4 and (edge[:, 1] < 10).mean() > 0.4


def test_observation_builder_rejects_bad_input():
    ok = dict(
        heading_rad=np.zeros(1),
        climb_rad=np.zeros(1),
        ranges_m=np.full((1, 25), 10.0),
        pos_m=np.zeros((1, 3)),
        goal_m=np.ones((1, 3)),
    )
    o = build_observation(**ok)
    assert o.shape == (1, 30) and o.dtype == np.float32
    with pytest.raises(ValueError, match="ranges_m"):
        build_observation(**{**ok, "ranges_m": np.full((1, 25), np.nan)})
    with pytest.raises(ValueError, match="ranges_m must lie"):
        build_observation(**{**ok, "ranges_m": np.full((1, 25), 11.0)})


@pytest.mark.integration
def test_observation_builder_imports_without_pybullet():
    code = (
        "import sys, mardpg_sim, mardpg_core.spec, mardpg_core.frames;"
        "print('pybullet' in sys.modules, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"scene": "desert"}, "scene"),
        ({"density": 0.7}, "density"),
        ({"density": -0.1}, "density"),
        ({"uavs": 0}, "uavs"),
        ({"range_sigma": -1.0}, "range_sigma"),
    ],
)
def test_bad_arguments_name_the_argument(kw, match):
    with pytest.raises(ValueError, match=match):
        make_env(**kw)


def test_bad_actions_name_the_problem():
    env = make_env(scene="pillars", density=0.1, uavs=2, seed=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step({"uav_0": np.array([np.nan, 0.0]), "uav_1": np.zeros(2)})
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.step({"uav_0": np.array([2.0, 0.0]), "uav_1": np.zeros(2)})
    env.close()


@pytest.mark.parametrize("scene", SCENES)
def test_pettingzoo_parallel_api(scene):
    env = make_env(scene=scene, density=0.1, uavs=3, seed=1, max_steps=40)
    parallel_api_test(env, num_cycles=50)
    obs, infos = env.reset(seed=3)
    info = infos["uav_0"]
    assert set(info) >= {
        "position",
        "heading",
        "climb",
        "goal",
        "ranges_m",
        "ray_dirs",
        "event",
        "path_length_m",
    }
    assert info["ray_dirs"].shape == (25, 3)
    np.testing.assert_allclose(np.linalg.norm(info["ray_dirs"], axis=1), 1.0)
    np.testing.assert_allclose(obs["uav_0"][2:27], info["ranges_m"] / 10.0, atol=1e-6)
    assert len(env.unwrapped.world.obstacles) > 0
    env.close()


def test_env_deterministic_per_seed():
    runs = []
    for _ in range(2):
        env = make_env(scene="all", density=0.2, uavs=3, seed=0, max_steps=30)
        obs, _ = env.reset(seed=42)
        traj = [np.stack(list(obs.values()))]
        while env.agents:
            obs, r, *_ = env.step({a: np.array([0.3, -0.1]) for a in env.agents})
            traj.append(np.array(list(r.values())))
        runs.append(traj)
        env.close()
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


@pytest.mark.integration
def test_vec_and_process_collectors_agree():
    cfg = SimConfig(scene="pillars", density=0.1, uavs=3, max_steps=25)
    v = VecSim(cfg, 3, seed=0)
    pv = ProcVecSim(cfg, 3, seed=0, n_workers=2)
    try:
        np.testing.assert_array_equal(v.reset(), pv.reset())
        rng = np.random.default_rng(0)
        resets = 0
        for _ in range(60):
            a = rng.uniform(-1, 1, (3, 3, 2))
            r1, r2 = v.step(a), pv.step(a)
            for x, y in zip(r1, r2):
                np.testing.assert_array_equal(x, y)
            resets += r1[5].sum()  # episode_done
        assert resets >= 3  # auto-reset happened
        obs, *_, ep_done, final_obs = r1
        assert final_obs.shape == obs.shape
    finally:
        pv.close()
        v.close()


def test_step_actions_within_tolerance_clip_and_finished_rows_are_ignored():
    """The compiled step validates only the flying UAVs' actions: 1 + 1e-7 flies as 1.0 (the
    1e-6 tolerance of validate_action), a NaN in a finished UAV's row is ignored, a NaN in a
    flying row raises and leaves the state as it was."""
    cfg = SimConfig(scene="pillars", density=0.1, uavs=3)
    a, b = MultiUAVSim(cfg), MultiUAVSim(cfg)
    a.reset(4)
    b.reset(4)
    act = np.array([[1.0 + 1e-7, -0.2], [0.3, -1.0 - 1e-7], [0.0, 0.5]])
    oa, ra, _, _ = a.step(act)
    ob, rb, _, _ = b.step(np.clip(act, -1.0, 1.0))
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)
    np.testing.assert_array_equal(a.pos, b.pos)
    a.active[2] = False  # as if UAV 2 had finished
    before = (a.pos.copy(), a.path_length_m.copy(), a.t)
    with pytest.raises(ValueError, match="NaN"):
        a.step(np.array([[np.nan, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(a.pos, before[0])
    np.testing.assert_array_equal(a.path_length_m, before[1])
    assert a.t == before[2]
    pos2 = a.pos[2].copy()
    a.step(np.array([[0.0, 0.0], [0.0, 0.0], [np.nan, np.nan]]))
    np.testing.assert_array_equal(a.pos[2], pos2)
    assert a.t == before[2] + 1
