"""Privileged planner (the stored-label expert): cost-to-go, avoidance, and its labels in training."""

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
    wall = {"shape": "box", "position": [40.0, 40.0, 30.0], "orientation": [0, 0, 0, 1],
            "half_extents": [1.0, 12.0, 30.0]}  # fmt: skip
    cfg = SimConfig(scene="custom", n_uavs=1, obstacles=(wall,), starts=((30.0, 40.0, 30.0),),
                    goals=((50.0, 40.0, 30.0),), max_steps=300)  # fmt: skip
    rec = evaluate_records(OraclePolicy(), cfg, [1], keep_trajectories=True)[0]
    assert rec.outcome[0] == ARRIVED
    assert np.abs(rec.trajectory_m[:, 0, 1] - 40.0).max() > 12.0  # round the wall's end
    assert evaluate_records(GreedyPolicy(), cfg, [1])[0].outcome[0] == COLLIDED


def test_oracle_flies_dense_pillars_without_collisions():
    """The reference the learned actors imitate: measured 100 % on 50 flights (seed 2, 10
    episodes, pillars 0.2, 5 UAVs) where the ray-gap expert gets 88 %."""
    cfg = SimConfig(scene="pillars", density=0.2, density_scale="volume", n_uavs=5)
    res = evaluate(make_baseline("oracle"), cfg, eval_seeds(2, 2))
    assert res["success_rate"] >= 0.9 and res["collision_rate"] == 0.0, res


def test_oracle_needs_the_simulator():
    with pytest.raises(RuntimeError, match="reset"):
        OraclePolicy().act(np.zeros((1, 30)))


@pytest.mark.parametrize("expert", ["oracle", "memplan"])
def test_collector_stores_the_expert_labels_of_the_visited_states(expert):
    """--expert oracle|memplan: each stored label equals the planner's action at that state,
    found by replaying the episode's actions in a fresh simulator."""
    from mardpg_train.collect import CollectorCore
    from mardpg_train.config import TrainConfig
    from mardpg_train.replay import EpisodeReplay

    cfg = TrainConfig(uavs=2, density=0.1, density_scale="volume", max_steps=40, n_envs=1, n_workers=0, actor_hidden=8,
                      critic_hidden=8, bc_weight=1.0, expert=expert, buffer_capacity=400)  # fmt: skip
    sc = cfg.sim_config()
    core = CollectorCore(cfg.to_dict(), sc, [0], 1, 0)
    try:
        eps, _, _ = core.collect(45, 0.3, None)
    finally:
        core.close()
    ep = eps[0]
    assert ep.expert is not None and ep.expert.shape == ep.act.shape
    sim, orc = MultiUAVSim(sc), make_baseline(expert, spec=sc.spec)
    try:
        obs = sim.reset(core.seed_of(0, episode=0))
        orc.reset(sim)
        for t in range(len(ep.act)):
            want = orc.act(obs, sim) * ep.active[t][:, None]
            np.testing.assert_allclose(ep.expert[t], want, atol=1e-6)
            obs, *_ = sim.step(ep.act[t].astype(np.float64))
    finally:
        sim.close()
    assert np.abs(ep.expert - ep.act).max() > 0.1  # labels are the expert's, not the actions
    rp = EpisodeReplay(400, 40, 2, sc.spec.obs_dim, 2, 8, expert=True)
    rp.add(ep)
    b = rp.sample(4, 6, 2, np.random.default_rng(0))
    assert b.expert is not None and b.expert.shape == b.act.shape
    with pytest.raises(ValueError, match="expert labels"):
        rp.add(ep._replace(expert=None))


def test_oracle_avoids_a_corner_outside_the_field_of_view_that_gap_turns_into():
    from mardpg_sim.baselines.gap import GapPolicy

    # a wall 1 m to the left ending at x = 20.4, outside the +-60 degree field of view
    wall = {"shape": "box", "position": [18.2, 23.3, 30.0], "orientation": [0, 0, 0, 1],
            "half_extents": [2.2, 0.3, 30.0]}  # fmt: skip
    cfg = SimConfig(scene="custom", n_uavs=1, obstacles=(wall,), starts=((20.0, 22.0, 30.0),),
                    goals=((20.0, 60.0, 30.0),))  # fmt: skip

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


def test_learner_trains_on_the_stored_labels():
    import torch

    from mardpg_train.config import TrainConfig
    from mardpg_train.learner import Learner
    from mardpg_train.replay import Episode, EpisodeReplay

    cfg = TrainConfig(uavs=2, actor_hidden=8, critic_hidden=8, batch_size=4, window=6, burn_in=2,
                      max_steps=20, buffer_capacity=200, bc_weight=3.0, expert="oracle")  # fmt: skip
    rng = np.random.default_rng(0)
    rp = EpisodeReplay(200, 20, 2, 30, 2, 8, expert=True)
    for _ in range(3):
        L = 15
        rp.add(Episode(rng.random((L + 1, 2, 30), dtype=np.float32),
                       rng.uniform(-1, 1, (L, 2, 2)).astype(np.float32),
                       rng.normal(size=(L, 2)).astype(np.float32), np.zeros((L, 2), bool),
                       np.ones((L, 2), bool), np.zeros((L, 2, 8), np.float32),
                       np.zeros((L, 2, 8), np.float32),
                       rng.uniform(-1, 1, (L, 2, 2)).astype(np.float32)))  # fmt: skip
    ln = Learner(cfg)
    b = rp.sample(4, 6, 2, ln.rng)
    with torch.no_grad():
        a_pi, _ = ln.actors(b.obs[:, : b.act.shape[1]], (b.h0, b.c0))
        valid = b.valid * b.loss_mask.unsqueeze(-1)
        want = float((((a_pi - b.expert) ** 2).sum(-1) * valid).sum() / valid.sum())
    assert ln.update(b)["bc_loss"] == pytest.approx(want, rel=1e-5)
    with pytest.raises(ValueError, match="stored expert labels"):
        ln.update(b._replace(expert=None))


def test_shield_labels_are_the_shielded_clean_actor_action():
    """--expert shield: each label is memplan's shield applied to the actor's own action without
    the exploration noise (its proposal where it passes, memplan's choice where it vetoes)."""
    import torch

    from mardpg_sim.baselines.memplan import SHIELD_PLANNER, MemoryPlannerPolicy
    from mardpg_train.collect import CollectorCore
    from mardpg_train.config import TrainConfig

    cfg = TrainConfig(uavs=2, density=0.2, density_scale="volume", max_steps=60, n_envs=1, n_workers=0, actor_hidden=8,
                      critic_hidden=8, bc_weight=1.0, expert="shield", buffer_capacity=600)  # fmt: skip
    sc = cfg.sim_config()
    core = CollectorCore(cfg.to_dict(), sc, [0], 1, 0)
    try:
        eps, _, _ = core.collect(65, 0.3, None)
        ep = eps[0]
        sim, shield = MultiUAVSim(sc), MemoryPlannerPolicy(sc.spec, **SHIELD_PLANNER)
        obs = sim.reset(core.seed_of(0, episode=0))
        shield.reset(sim)
        st, vetoed = None, 0
        for t in range(len(ep.act)):
            with torch.inference_mode():
                a, st = core.policy.step(torch.from_numpy(obs[None].astype(np.float32)), st)
            clean = a.numpy()[0].astype(np.float64)
            want, veto = shield.shield(clean, obs, sim.pos, sim.goal, sim.active,
                                       sim.world.bounds_m, sc.arrival_radius_m)  # fmt: skip
            vetoed += int(veto.sum())
            np.testing.assert_allclose(ep.expert[t], want * ep.active[t][:, None], atol=1e-5)
            obs, *_ = sim.step(ep.act[t].astype(np.float64))
        sim.close()
    finally:
        core.close()
    assert vetoed > 0  # the shield did intervene: labels are not just the actor's actions
    assert np.abs(ep.expert - ep.act).max() > 0.1  # nor the noisy flown actions


@pytest.mark.parametrize("expert", ["oracle", "memplan", "shield"])
def test_expert_labels_survive_a_collector_resume(expert):
    """A collector restored mid-episode (seed reset + replayed actions) labels the next states
    exactly as the uninterrupted one (the planner's memory is restored too: the oracle's last
    position, memplan's remembered hits and trail)."""
    from mardpg_train.collect import CollectorCore
    from mardpg_train.config import TrainConfig

    cfg = TrainConfig(uavs=3, density=0.1, density_scale="volume", max_steps=60, n_envs=1, n_workers=0, actor_hidden=8,
                      critic_hidden=8, bc_weight=1.0, expert=expert, buffer_capacity=600)  # fmt: skip
    sc = cfg.sim_config()
    a = CollectorCore(cfg.to_dict(), sc, [0], 1, 0)
    b = CollectorCore(cfg.to_dict(), sc, [0], 1, 0)
    try:
        actor = {k: v.clone() for k, v in a.policy.state_dict().items()}
        a.collect(7, 0.3, actor)
        assert b.load_state_dict(a.state_dict())
        for attr in ("prev_pos",) if expert == "oracle" else ("_hits", "_valid", "_trail"):
            np.testing.assert_array_equal(
                getattr(b.labellers[0], attr), getattr(a.labellers[0], attr)
            )
        a.collect(5, 0.3, actor)
        b.collect(5, 0.3, actor)
        la, lb = np.stack(a.bufs[0]["exp"]), np.stack(b.bufs[0]["exp"])
        assert la.shape == (12, 3, 2)
        np.testing.assert_array_equal(la, lb)
    finally:
        a.close()
        b.close()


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
        wall = {"shape": "box", "position": [40.0, 40.0, 30.0], "orientation": [0, 0, 0, 1],
                "half_extents": [1.0, 40.0, half_z]}  # fmt: skip
        return SimConfig(scene="custom", n_uavs=1, obstacles=(wall,), starts=((20.0, 40.0, 30.0),),
                         goals=((60.0, 40.0, 30.0),))  # fmt: skip

    assert passable_pairs(world(30.0), [0], cell_m=2.0) == (0, 1)  # wall to wall, floor to ceiling
    assert passable_pairs(world(25.0), [0], cell_m=2.0) == (1, 1)  # 5 m over and under it
