"""Privileged planner (a reference, not deployable): cost-to-go, avoidance, passability."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from mardpg_sim.baselines import GreedyPolicy, make_baseline  # noqa: E402
from mardpg_sim.baselines.oracle import OraclePolicy, geodesic_cost_to_go  # noqa: E402
from mardpg_sim.core import MultiUAVSim, SimConfig  # noqa: E402
from mardpg_sim.evaluation import eval_seeds, evaluate, evaluate_records  # noqa: E402
from mardpg_sim.metrics import ARRIVED, COLLIDED  # noqa: E402


def _dijkstra(free, goal, cell):
    import heapq
    import itertools

    dist = np.full(free.shape, np.inf)
    dist[goal] = 0.0
    heap = [(0.0, goal)]
    offs = [o for o in itertools.product((-1, 0, 1), repeat=3) if o != (0, 0, 0)]
    while heap:
        d, p = heapq.heappop(heap)
        if d > dist[p]:
            continue
        for o in offs:
            q = tuple(a + b for a, b in zip(p, o, strict=True))
            if all(0 <= q[k] < free.shape[k] for k in range(3)) and free[q]:
                nd = d + cell * float(np.linalg.norm(o))
                if nd < dist[q]:
                    dist[q] = nd
                    heapq.heappush(heap, (nd, q))
    return dist


def test_cost_to_go_is_the_shortest_grid_path():
    rng = np.random.default_rng(0)
    free = rng.random((9, 8, 4)) > 0.35
    free[6, 1, 2] = True
    f = geodesic_cost_to_go(free, np.array([[6, 1, 2]]), cell_m=2.0)[0]
    ref = _dijkstra(free, (6, 1, 2), 2.0)
    np.testing.assert_allclose(f, ref)  # same inf pattern, same lengths
    assert np.isinf(f[~free]).all() and np.isfinite(f).sum() > 50
    wall = np.ones((7, 5, 1), bool)
    wall[3, :, 0] = False  # a full wall: the left side cannot reach the goal
    g = geodesic_cost_to_go(wall, np.array([[6, 0, 0]]), cell_m=1.0)[0]
    assert np.isinf(g[0, 0, 0]) and g[5, 0, 0] == pytest.approx(1.0)


def test_oracle_goes_round_a_wall_that_greedy_hits():
    wall = {
        "shape": "box",
        "position": [40.0, 40.0, 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [1.0, 12.0, 30.0],
    }
    cfg = SimConfig(
        scene="custom",
        uavs=1,
        obstacles=(wall,),
        starts=((30.0, 40.0, 30.0),),
        goals=((50.0, 40.0, 30.0),),
        max_steps=300,
    )
    rec = evaluate_records(OraclePolicy(), cfg, [1], keep_trajectories=True)[0]
    assert rec.outcome[0] == ARRIVED
    assert np.abs(rec.trajectory_m[:, 0, 1] - 40.0).max() > 12.0  # round the wall's end
    assert evaluate_records(GreedyPolicy(), cfg, [1])[0].outcome[0] == COLLIDED


def test_oracle_flies_dense_pillars_without_collisions():
    """The reference the learned actors imitate: measured 100 % on 50 flights (seed 2, 10
    episodes, pillars 0.2, 5 UAVs) where the ray-gap expert gets 88 %."""
    cfg = SimConfig(scene="pillars", density=0.2, density_scale="volume", uavs=5)
    res = evaluate(make_baseline("oracle"), cfg, eval_seeds(2, 2))
    assert res["success_rate"] >= 0.9 and res["collision_rate"] == 0.0, res


def test_oracle_needs_the_simulator():
    with pytest.raises(RuntimeError, match="reset"):
        OraclePolicy().act(np.zeros((1, 30)))


def test_oracle_avoids_a_corner_outside_the_field_of_view_that_gap_turns_into():
    from mardpg_sim.baselines.gap import GapPolicy

    # a wall 1 m to the left ending at x = 20.4, outside the +-60 degree field of view
    wall = {
        "shape": "box",
        "position": [18.2, 23.3, 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [2.2, 0.3, 30.0],
    }
    cfg = SimConfig(
        scene="custom",
        uavs=1,
        obstacles=(wall,),
        starts=((20.0, 22.0, 30.0),),
        goals=((20.0, 60.0, 30.0),),
    )

    def start(sim):
        sim.reset(0)
        sim.heading[:] = 0.0  # flying along the wall, goal 90 degrees to the left
        sim._sense(sim.active)
        return sim._observe()

    sim = MultiUAVSim(cfg)
    try:
        obs = start(sim)
        gap = GapPolicy(cfg.spec)
        assert gap.act(obs)[0, 0] > 0.5  # it sees nothing at +60 degrees and turns left
        for _ in range(3):
            obs, *_ = sim.step(gap.act(obs))
        assert sim.outcome[0] == COLLIDED  # into the wall's end
        obs = start(sim)
        orc = OraclePolicy(cfg.spec)
        orc.reset(sim)
        while not sim.all_done:
            obs, *_ = sim.step(orc.act(obs, sim))
        assert sim.outcome[0] == ARRIVED
    finally:
        sim.close()


def test_eval_cli_knows_the_oracle():
    from mardpg_nav.commands.eval import describe_policy, make_policy

    assert describe_policy("oracle")[1] == "oracle"
    assert isinstance(make_policy("oracle"), OraclePolicy)


def test_passability_sees_a_closed_wall_and_an_open_one():
    from mardpg_sim.passability import connected, passable_pairs

    free = np.ones((6, 4, 3), bool)
    free[3] = False
    assert not connected(free, (0, 0, 0), (5, 3, 2))
    free[3, 2, 1] = True  # one hole
    assert connected(free, (0, 0, 0), (5, 3, 2))

    def world(half_z):
        wall = {
            "shape": "box",
            "position": [40.0, 40.0, 30.0],
            "orientation": [0, 0, 0, 1],
            "half_extents": [1.0, 40.0, half_z],
        }
        return SimConfig(
            scene="custom",
            uavs=1,
            obstacles=(wall,),
            starts=((20.0, 40.0, 30.0),),
            goals=((60.0, 40.0, 30.0),),
        )

    assert passable_pairs(world(30.0), [0], cell_m=2.0) == (0, 1)  # wall to wall, floor to ceiling
    assert passable_pairs(world(25.0), [0], cell_m=2.0) == (1, 1)  # 5 m over and under it
