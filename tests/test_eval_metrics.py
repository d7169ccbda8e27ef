"""Metrics on hand-built episodes with known outcomes (no simulator needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mardpg_sim.metrics import (
    ARRIVED,
    COLLIDED,
    HIT_UAV,
    METRIC_KEYS,
    TRAPPED,
    EpisodeRecord,
    compute_metrics,
    condition_result,
    paired_difference,
    without_timing,
)


def _episode(outcome, start, goal, path, steps, ret, calc=(1.0, 2.0, 3.0)):
    return EpisodeRecord(
        seed=0,
        scene="custom",
        outcome=np.array(outcome, dtype=np.int8),
        start_m=np.array(start, dtype=float),
        goal_m=np.array(goal, dtype=float),
        path_length_m=np.array(path, dtype=float),
        steps=np.array(steps),
        episode_return=np.array(ret, dtype=float),
        calc_ms=np.array(calc, dtype=float),
        step_dt_s=0.1,
    )


def test_one_arrives_one_collides_one_trapped():
    # agent 0 flies a 3-4-5 detour (path 14 for a straight 10), 1 collides after 2 m, 2 times out
    rec = _episode(
        [ARRIVED, COLLIDED, TRAPPED],
        start=[[0, 0, 0], [0, 10, 0], [0, 20, 0]],
        goal=[[10, 0, 0], [10, 10, 0], [10, 20, 0]],
        path=[14.0, 2.0, 200.0],
        steps=[28, 4, 400],
        ret=[30.0, -3.0, -12.0],
    )
    m = compute_metrics([rec])
    assert set(m) == set(METRIC_KEYS)
    assert m["success_rate"] == pytest.approx(1 / 3)
    assert m["collision_rate"] == pytest.approx(1 / 3)
    assert m["trapped_rate"] == pytest.approx(1 / 3)
    assert m["success_rate"] + m["collision_rate"] + m["trapped_rate"] == pytest.approx(1.0)
    assert m["path_efficiency"] == pytest.approx(30.0 / 216.0)  # all agents, paper VI.C e)
    assert m["mean_reward"] == pytest.approx(5.0)
    assert m["flight_distance_m"] == pytest.approx(14.0)  # arrived agents only
    assert m["flight_time_s"] == pytest.approx(2.8)
    assert m["calc_time_ms"]["median"] == pytest.approx(2.0)
    assert m["episodes"] == 1


def test_known_detour_path_efficiency():
    # straight 10 m, flown around a square obstacle: 5 + 5·√2 + ... = two legs of a right isosceles
    # triangle
    leg = 5 * math.sqrt(2)
    rec = _episode([ARRIVED], [[0, 0, 0]], [[10, 0, 0]], [2 * leg], [29], [1.0])
    assert compute_metrics([rec])["path_efficiency"] == pytest.approx(10 / (2 * leg))


def test_pooling_is_per_agent_not_per_episode():
    a = _episode([ARRIVED], [[0, 0, 0]], [[10, 0, 0]], [10], [20], [1.0])
    b = _episode([COLLIDED] * 3, [[0, 0, 0]] * 3, [[10, 0, 0]] * 3, [1, 1, 1], [2, 2, 2], [0.0] * 3)
    m = compute_metrics([a, b])
    assert m["success_rate"] == pytest.approx(0.25)
    assert m["collision_rate"] == pytest.approx(0.75)
    assert m["episodes"] == 2


def test_no_arrivals_gives_null_flight_metrics_and_valid_json():
    import json

    rec = _episode([COLLIDED, TRAPPED], [[0, 0, 0]] * 2, [[5, 0, 0]] * 2, [1, 1], [1, 1], [0, 0])
    m = compute_metrics([rec])
    assert m["flight_distance_m"] is None and m["flight_time_s"] is None
    json.loads(json.dumps(m, allow_nan=False))


def test_unfinished_agent_and_empty_input_are_errors():
    rec = _episode([0, ARRIVED], [[0, 0, 0]] * 2, [[5, 0, 0]] * 2, [1, 5], [1, 10], [0, 0])
    with pytest.raises(ValueError, match="no final outcome"):
        compute_metrics([rec])
    with pytest.raises(ValueError, match="no episodes"):
        compute_metrics([])


def test_condition_result_shape_and_without_timing():
    rec = _episode([ARRIVED], [[0, 0, 0]], [[10, 0, 0]], [10], [20], [1.0])
    cond = {"policy": "greedy", "scene": "pillars", "density": 0.1, "uavs": 1, "range_sigma": 0.0}
    r = condition_result(cond, [rec])
    assert list(r)[:5] == ["policy", "scene", "density", "uavs", "range_sigma"]
    assert set(r["calc_time_ms"]) == {"median", "p99"}
    assert "calc_time_ms" not in without_timing({"conditions": [r], "overall": r})["overall"]


def test_uav_collision_rate_counts_the_collisions_with_another_uav():
    kw = dict(
        start=[[0, 0, 0]] * 4,
        goal=[[10, 0, 0]] * 4,
        path=[10.0] * 4,
        steps=[20] * 4,
        ret=[0.0] * 4,
    )
    a = _episode([ARRIVED, COLLIDED, COLLIDED, COLLIDED], **kw)
    a.hit = np.array([0, 1, HIT_UAV, HIT_UAV], dtype=np.int8)  # one obstacle, two UAV-UAV
    b = _episode([ARRIVED, ARRIVED, COLLIDED, TRAPPED], **kw)
    b.hit = np.array([0, 0, 3, 0], dtype=np.int8)  # left the world
    m = compute_metrics([a, b])
    assert m["collision_rate"] == 4 / 8 and m["uav_collision_rate"] == 2 / 8
    assert compute_metrics([a.light(), b.light()])["uav_collision_rate"] == 2 / 8
    b.hit = None  # a source that does not say what its UAVs hit
    assert compute_metrics([a, b])["uav_collision_rate"] is None


def test_event_codes_match_the_simulator():
    core = pytest.importorskip("mardpg_sim.core")
    assert (core.EVENT_ARRIVED, core.EVENT_COLLIDED, core.EVENT_TRAPPED) == (
        ARRIVED,
        COLLIDED,
        TRAPPED,
    )
    assert core.HIT_UAV == HIT_UAV


def _outcomes(n_arrived: int, n: int = 5):
    out = [ARRIVED] * n_arrived + [COLLIDED] * (n - n_arrived)
    z = np.zeros((n, 3))
    return _episode(out, z, z + [10, 0, 0], [10.0] * n, [20] * n, [0.0] * n)


def test_confidence_interval_brackets_the_rate_and_shrinks_with_episodes():
    # episodes alternate 5/5 and 3/5 arrived: rate 0.8
    few = [_outcomes(5), _outcomes(3)] * 5
    many = few * 10
    m_few, m_many = compute_metrics(few), compute_metrics(many)
    for m in (m_few, m_many):
        lo, hi = m["success_ci95"]
        assert m["success_rate"] == pytest.approx(0.8)
        assert lo < m["success_rate"] < hi
        clo, chi = m["collision_ci95"]
        assert clo < m["collision_rate"] < chi
    w_few = m_few["success_ci95"][1] - m_few["success_ci95"][0]
    w_many = m_many["success_ci95"][1] - m_many["success_ci95"][0]
    # the half-width falls about as 1/sqrt(episodes): 10x the episodes, ~1/3.2 the width
    assert 0.2 < w_many / w_few < 0.45
    # per-episode clustering: the s.d. of an episode's rate is 0.2, so 10 episodes give a
    # half-width near 1.96 * 0.2 / sqrt(10) = 0.124, wider than 50 independent agents would (0.11)
    assert w_few / 2 == pytest.approx(1.96 * 0.2 / math.sqrt(10), rel=0.2)
    # deterministic: the same records give the same interval
    assert compute_metrics(few)["success_ci95"] == m_few["success_ci95"]


def test_confidence_interval_is_degenerate_for_identical_episodes_and_none_for_few():
    same = [_outcomes(4)] * 6
    assert compute_metrics(same)["success_ci95"] == pytest.approx([0.8, 0.8])
    assert compute_metrics([_outcomes(4)])["success_ci95"] is None
    assert compute_metrics([_outcomes(4), _outcomes(2)] * 2)["success_ci95"] is None  # 4 worlds
    assert (
        compute_metrics([_outcomes(4), _outcomes(2)] * 2 + [_outcomes(3)])["success_ci95"]
        is not None
    )


def _seeded(rec, seed):
    rec.seed = seed
    return rec


def test_paired_difference_cancels_world_difficulty():
    # worlds alternate easy and hard for both policies; B gets one more UAV home in every world
    a = [_seeded(_outcomes(4 if k % 2 else 1), k) for k in range(10)]
    b = [_seeded(_outcomes(5 if k % 2 else 2), k) for k in range(10)]
    d = paired_difference(a, b)
    assert d["success_diff"] == pytest.approx(0.2)
    assert d["success_diff_ci95"] == pytest.approx([0.2, 0.2])  # the same +1 in every world
    assert d["collision_diff"] == pytest.approx(-0.2)
    # unpaired, the same rates overlap: the worlds' spread swamps the difference
    ca, cb = compute_metrics(a)["success_ci95"], compute_metrics(b)["success_ci95"]
    assert cb[0] < ca[1]
    assert paired_difference(a, a)["success_diff_ci95"] == pytest.approx([0.0, 0.0])


def test_paired_difference_needs_the_same_worlds():
    a = [_seeded(_outcomes(4), k) for k in range(3)]
    b = [_seeded(_outcomes(4), k + 1) for k in range(3)]
    with pytest.raises(ValueError, match="same seeds"):
        paired_difference(a, b)
    c = [
        _seeded(
            _episode(
                [ARRIVED] * 3, np.zeros((3, 3)), np.ones((3, 3)), [1.0] * 3, [5] * 3, [0.0] * 3
            ),
            k,
        )
        for k in range(3)
    ]
    with pytest.raises(ValueError, match="same team size"):
        paired_difference(a, c)
