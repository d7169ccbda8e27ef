"""Reactive ray-gap baseline (the demonstration expert): it avoids what greedy hits."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402
from mardpg_sim.baselines import GapPolicy, GreedyPolicy, make_baseline  # noqa: E402
from mardpg_sim.core import SimConfig  # noqa: E402
from mardpg_sim.evaluation import eval_seeds, evaluate, evaluate_records  # noqa: E402
from mardpg_sim.metrics import ARRIVED, COLLIDED  # noqa: E402


def _wall_config():
    wall = {
        "shape": "box",
        "position": [40.0, 40.0, 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [1.0, 6.0, 30.0],
    }
    return SimConfig(
        scene="custom",
        uavs=1,
        obstacles=(wall,),
        starts=((20.0, 40.0, 30.0),),
        goals=((60.0, 40.0, 30.0),),
        max_steps=300,
    )


def test_gap_goes_round_a_wall_that_greedy_hits():
    cfg = _wall_config()
    rec = evaluate_records(GapPolicy(), cfg, [1], keep_trajectories=True)[0]
    assert rec.outcome[0] == ARRIVED
    assert np.abs(rec.trajectory_m[:, 0, 1] - 40.0).max() > 6.0  # it went round the wall's end
    assert evaluate_records(GreedyPolicy(), cfg, [1])[0].outcome[0] == COLLIDED


def test_free_space_action_is_the_greedy_action():
    """No obstacle in range: the expert steers straight at the goal, like greedy."""
    rng = np.random.default_rng(0)
    obs = np.zeros((16, DEFAULT_SPEC.obs_dim))
    obs[:, 2 : 2 + DEFAULT_SPEC.n_rays] = 1.0  # every ray reads max range
    obs[:, -3] = 0.8
    obs[:, -2] = rng.uniform(-0.3, 0.3, 16)  # bearing/pi, within the field of view
    obs[:, -1] = rng.uniform(-0.1, 0.1, 16)
    np.testing.assert_allclose(GapPolicy().act(obs), GreedyPolicy().act(obs), atol=1e-12)


def test_blocked_front_turns_toward_the_open_side():
    s = DEFAULT_SPEC
    rows, cols = s.grid_shape
    ranges = np.full((rows, cols), s.range_max_m)
    ranges[:, : cols // 2 + 1] = 2.0  # left half and the centre column blocked at 2 m
    obs = np.zeros((1, s.obs_dim))
    obs[0, 2 : 2 + s.n_rays] = ranges.ravel() / s.range_max_m
    obs[0, -3] = 0.8  # goal straight ahead
    a = GapPolicy().act(obs)
    assert a.shape == (1, 2) and a[0, 0] > 0.5  # hard toward the free (positive-yaw) side
    assert np.all(np.abs(a) <= 1.0)


def test_vectorised_over_uavs_equals_one_at_a_time():
    rng = np.random.default_rng(3)
    obs = rng.uniform(-1, 1, (40, DEFAULT_SPEC.obs_dim))
    obs[:, 2 : 2 + DEFAULT_SPEC.n_rays] = rng.uniform(0.05, 1.0, (40, DEFAULT_SPEC.n_rays))
    obs[:, -3] = rng.uniform(0, 1, 40)
    p = GapPolicy()
    batch = p.act(obs)
    single = np.concatenate([p.act(obs[i : i + 1]) for i in range(40)])
    np.testing.assert_array_equal(batch, single)


def test_gap_beats_greedy_on_pillars():
    cfg = SimConfig(scene="pillars", density=0.1, density_scale="volume", uavs=3)
    seeds = eval_seeds(3, 4)
    gap = evaluate(make_baseline("gap"), cfg, seeds)
    greedy = evaluate(make_baseline("greedy"), cfg, seeds)
    assert gap["success_rate"] >= 0.6
    assert gap["success_rate"] > greedy["success_rate"] + 0.2
