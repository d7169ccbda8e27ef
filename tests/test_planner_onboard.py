"""memplan on the aircraft (deploy.planner) and as a learned policy's safety shield."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("onnxruntime")

from deploy.planner import OnboardPlanner, load_runtime_policy, parse_geofence  # noqa: E402
from deploy.policy import OnnxPolicy  # noqa: E402
from mardpg_core.frames import sim_to_ned  # noqa: E402
from mardpg_core.planner import (  # noqa: E402
    SHIELD_PLANNER,
    MemoryPlannerPolicy,
    ShieldedPolicy,
)
from mardpg_sim.baselines.greedy import GreedyPolicy  # noqa: E402
from mardpg_sim.core import MultiUAVSim, SimConfig  # noqa: E402
from mardpg_sim.evaluation import evaluate_records  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "onnx_models" / "mardpg"


def _wall_world(n=1):
    """A wall across the straight line from start to goal (5 m thick, 16 m wide and tall)."""
    wall = {
        "shape": "box",
        "position": [40.0, 40.0 + 3.0 * (n - 1), 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [2.5, 8.0 + 3.0 * n, 8.0],
    }
    starts = tuple((20.0, 40.0 + 6.0 * i, 30.0) for i in range(n))
    goals = tuple((62.0, 40.0 + 6.0 * i, 30.0) for i in range(n))
    return SimConfig(
        scene="custom", uavs=n, obstacles=(wall,), starts=starts, goals=goals, max_steps=300
    )


@pytest.mark.integration
def test_deploy_planner_imports_without_pybullet():
    code = "import sys, deploy.planner, deploy.runtime; print('pybullet' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        check=True,
    )
    assert out.stdout.strip() == "False"


def test_onboard_planner_flies_as_the_simulators_memplan():
    """Fed each step's observation, position and goal (one UAV per runtime), the onboard
    planner gives the simulator policy's actions exactly."""
    cfg = SimConfig(scene="pillars", uavs=3, density=0.2, density_scale="volume")
    sim, ref = MultiUAVSim(cfg), MemoryPlannerPolicy(cfg.spec)
    try:
        obs = sim.reset(11)
        ref.reset(sim)
        fence = sim.world.bounds_m
        onboard = [OnboardPlanner(None, fence, cfg.arrival_radius_m) for _ in range(3)]
        for p in onboard:
            p.reset_n(1)
        for _ in range(60):
            a = ref.act(obs, sim)
            for i in np.flatnonzero(sim.active):
                b = onboard[i].step(
                    obs[i : i + 1],
                    np.array([0]),
                    pos_m=sim.pos[i : i + 1],
                    goal_m=sim.goal[i : i + 1],
                )
                np.testing.assert_allclose(b[0], a[i], atol=1e-6)
            obs, *_ = sim.step(np.where(sim.active[:, None], a, 0.0))
            if sim.all_done:
                break
    finally:
        sim.close()


def test_shield_vetoes_a_path_into_a_remembered_wall():
    cfg = _wall_world()
    sim, planner = MultiUAVSim(cfg), MemoryPlannerPolicy(cfg.spec)
    try:
        obs = sim.reset(0)
        planner.reset(sim)
        straight = np.zeros((1, 2))
        for _ in range(60):  # fly straight at the wall until the shield says no
            planner.act(obs, sim)
            ok = planner.check(straight, obs, sim.pos, sim.active, sim.world.bounds_m)
            if not ok[0]:
                break
            obs, *_ = sim.step(straight)
        assert not ok[0], "flying straight into the wall was never vetoed"
        gap = 37.5 - 0.5 - sim.pos[0, 0]  # wall face minus R
        assert 0.3 < gap < 10.0, gap  # vetoed before contact, after the wall was seen
        # the planner's own choice passes its check
        choice = planner.plan(obs, sim.pos, sim.goal, sim.active, sim.world.bounds_m, 2.0)
        assert planner.check(choice, obs, sim.pos, sim.active, sim.world.bounds_m)[0]
        # a non-finite proposal never passes
        assert not planner.check(np.full((1, 2), np.nan), obs, sim.pos, sim.active)[0]
    finally:
        sim.close()


def test_shielded_goal_seeker_gets_round_the_wall():
    cfg = _wall_world(n=2)
    alone = evaluate_records(GreedyPolicy(), cfg, [0])[0]
    assert (alone.outcome == 2).all()  # straight at the goal, into the wall
    pol = ShieldedPolicy(GreedyPolicy())
    shielded = evaluate_records(pol, cfg, [0])[0]
    assert (shielded.outcome == 1).all(), shielded.outcome
    assert 0 < pol.vetoes < pol.decisions


def test_shield_passes_a_proposal_that_arrives_before_the_wall():
    """A goal 2 m before a wall: flying straight at it arrives first, so it passes the check
    given the goal, and fails it without (the held path runs on into the wall)."""
    wall = {
        "shape": "box",
        "position": [40.0, 40.0, 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [2.5, 11.0, 8.0],
    }
    cfg = SimConfig(
        scene="custom",
        uavs=1,
        obstacles=(wall,),
        starts=((24.0, 40.0, 30.0),),
        goals=((35.5, 40.0, 30.0),),
        max_steps=100,
    )
    sim, planner = MultiUAVSim(cfg), MemoryPlannerPolicy(cfg.spec)
    try:
        obs = sim.reset(0)
        planner.reset(sim)
        straight = np.zeros((1, 2))
        while np.linalg.norm(sim.goal[0] - sim.pos[0]) > 4.0:
            planner.observe(obs, sim.pos, sim.active)
            obs, *_ = sim.step(straight)
        planner.observe(obs, sim.pos, sim.active)
        box = sim.world.bounds_m
        assert planner.check(straight, obs, sim.pos, sim.active, box, sim.goal, 2.0)[0]
        assert not planner.check(straight, obs, sim.pos, sim.active, box)[0]
    finally:
        sim.close()


def test_seen_free_space_is_what_the_rays_swept():
    """Seen-free voxels: along each ray short of its reading, and where the UAV is; not past
    a hit, not behind the fan."""
    mp = MemoryPlannerPolicy(**SHIELD_PLANNER)
    s = mp.spec
    mp.reset_n(1)
    obs = np.zeros((1, s.obs_dim), np.float32)
    ranges = np.full(s.n_rays, s.range_max_m)
    centre = s.ray_pitch_deg.index(0.0) * len(s.ray_yaw_deg) + s.ray_yaw_deg.index(0.0)
    ranges[centre] = 4.0  # the ray straight ahead hits at 4 m
    obs[0, 2 : 2 + s.n_rays] = ranges / s.range_max_m
    mp.observe(obs, np.zeros((1, 3)), np.array([True]))
    c30, s30 = np.cos(np.pi / 6), np.sin(np.pi / 6)
    pts = np.array(
        [
            [
                [2.0, 0.2, 0.2],  # ahead, short of the hit
                [6.0 * c30, 6.0 * s30, 0.2],  # along the free 30° ray
                [0.1, 0.1, 0.1],  # where the UAV is
                [7.0, 0.2, 0.2],  # past the hit, between the rays
                [-5.0, 0.2, 0.2],
            ]
        ]
    )  # behind the fan
    assert mp._seen(np.array([0]), pts)[0].tolist() == [True, True, True, False, False]
    # forgotten with the hits: memory_steps later, flying elsewhere, none of it is seen any more
    for t in range(1, 400):
        mp.observe(obs, np.array([[0.0, 100.0 + 0.5 * t, 0.0]]), np.array([True]))
        if t == mp.memory_steps:
            assert not mp._seen(np.array([0]), pts)[0].any()
    assert len(mp._seen_at[0]) < 4096 + 2 * s.n_rays * mp._free_s.size  # pruned, not growing
    with pytest.raises(ValueError, match="seen_frac"):
        MemoryPlannerPolicy(seen_frac=1.5)


def test_shield_takes_readings_near_max_range_as_no_return_under_noise():
    """With the sensor's sigma known, a reading within 3 sigma of the maximum range (where noise
    puts open-space rays) is no hit; nearer ones are hits; at sigma 0 only the maximum is free."""
    s = MemoryPlannerPolicy().spec
    obs = np.zeros((1, s.obs_dim), np.float32)
    ranges = np.full(s.n_rays, s.range_max_m)
    ranges[:3] = (s.range_max_m - 0.2, s.range_max_m - 1.4, s.range_max_m - 1.6)
    obs[0, 2 : 2 + s.n_rays] = ranges / s.range_max_m
    hits = {}
    for sigma in (0.0, 0.5):
        mp = MemoryPlannerPolicy(range_sigma_m=sigma, **SHIELD_PLANNER)
        mp.reset_n(1)
        mp.observe(obs, np.zeros((1, 3)), np.array([True]))
        hits[sigma] = np.flatnonzero(mp._valid[0, 0]).tolist()
    assert hits == {0.0: [0, 1, 2], 0.5: [2]}
    plain = MemoryPlannerPolicy(range_sigma_m=0.5)  # memplan alone: no band
    plain.reset_n(1)
    plain.observe(obs, np.zeros((1, 3)), np.array([True]))
    assert np.flatnonzero(plain._valid[0, 0]).tolist() == [0, 1, 2]
    # the simulator's noise reaches the shield at reset; the onboard one takes --range-sigma
    sim = MultiUAVSim(
        SimConfig(scene="pillars", uavs=1, density=0.1, density_scale="volume", range_sigma=0.3)
    )
    try:
        sim.reset(3)
        sh = ShieldedPolicy(GreedyPolicy())
        sh.reset(sim)
        assert sh.planner.range_sigma == 0.3
    finally:
        sim.close()
    onboard = load_runtime_policy(str(SHIPPED), shield=True, range_sigma_m=0.5)
    assert onboard.planner.range_sigma == 0.5 and onboard.metadata["range_sigma_m"] == 0.5
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="range sigma must be >= 0"):
            MemoryPlannerPolicy(range_sigma_m=bad)


def test_seen_space_shield_avoids_the_hits_only_shields_dead_ends():
    """Pillars worlds where the hits-only shield flies a UAV into a dead end: with turning
    circles required in seen-free space (the shipped shield) no UAV collides."""
    cfg = SimConfig(scene="pillars", uavs=5, density=0.2, density_scale="volume")
    seeds = [10**6 + k for k in (1, 6, 16)]  # Table I evaluation worlds
    collided = {}
    for name, kw in (("hits-only", {}), ("seen", SHIELD_PLANNER)):
        pol = ShieldedPolicy(OnnxPolicy(SHIPPED), MemoryPlannerPolicy(cfg.spec, **kw))
        collided[name] = sum(int((r.outcome == 2).sum()) for r in evaluate_records(pol, cfg, seeds))
    assert collided["seen"] == 0 < collided["hits-only"], collided


def test_onboard_shield_matches_the_simulator_shield():
    cfg = SimConfig(scene="pillars", uavs=2, density=0.2, density_scale="volume")
    sim = MultiUAVSim(cfg)
    try:
        obs = sim.reset(4)
        ref = ShieldedPolicy(OnnxPolicy(SHIPPED))
        ref.reset(sim)
        onboard = [OnboardPlanner(OnnxPolicy(SHIPPED), sim.world.bounds_m) for _ in range(2)]
        for i, p in enumerate(onboard):
            p.reset_n(i + 1)  # the runtime of UAV i: actor file i % k, one row
        for _ in range(80):
            a = ref.act(obs, sim)
            for i in np.flatnonzero(sim.active):
                b = onboard[i].step(
                    obs[i : i + 1],
                    np.array([i]),
                    pos_m=sim.pos[i : i + 1],
                    goal_m=sim.goal[i : i + 1],
                )
                np.testing.assert_allclose(b[0], a[i], atol=1e-5)
            obs, *_ = sim.step(np.where(sim.active[:, None], a, 0.0))
            if sim.all_done:
                break
        assert sum(p.vetoes for p in onboard) == ref.vetoes
    finally:
        sim.close()


def test_geofence_and_model_arguments_are_checked():
    lo, hi = parse_geofence("10,0,-2,0,20,-50")
    np.testing.assert_allclose(lo, [0.0, 0.0, 2.0])
    np.testing.assert_allclose(hi, [20.0, 10.0, 50.0])
    np.testing.assert_allclose(
        np.sort(sim_to_ned(np.stack([lo, hi])), axis=0), [[0.0, 0.0, -50.0], [10.0, 20.0, -2.0]]
    )
    assert parse_geofence(None) is None
    for bad in ("1,2,3", "0,0,0,1,1,nan", "0,0,0,0,5,5", "a,b,c,d,e,f"):
        with pytest.raises(ValueError, match="--geofence"):
            parse_geofence(bad)
    with pytest.raises(ValueError, match="--shield needs a learned"):
        load_runtime_policy("memplan", shield=True)
    assert isinstance(load_runtime_policy("memplan"), OnboardPlanner)
    assert isinstance(load_runtime_policy(str(SHIPPED)), OnnxPolicy)
    sh = load_runtime_policy(str(SHIPPED), shield=True)
    assert isinstance(sh, OnboardPlanner) and sh.learned is not None
    assert sh.metadata["planner"] == "memplan-shield" and sh.recurrent


@pytest.mark.integration
@pytest.mark.parametrize(
    "model,shield,offset", [("memplan", False, 400), ("goal_seeker", True, 420)]
)
def test_hil_flies_memplan_and_the_shield_over_mavlink(tmp_path, model, shield, offset):
    """memplan alone, and the shield round a goal seeker that would fly into the wall."""
    from fixture_models import export_goal_seeker

    from hil.launcher import HilConfig, run_hil

    w = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    wi = int(w[2:]) if w.startswith("gw") and w[2:].isdigit() else 0
    cfg = _wall_world(n=2)
    path = "memplan" if model == "memplan" else str(export_goal_seeker(tmp_path / "gs.onnx"))
    rep = run_hil(
        HilConfig(
            model=path,
            uavs=2,
            episodes=1,
            base_port=21000 + 1000 * wi + offset,
            obstacles=cfg.obstacles,
            starts=cfg.starts,
            goals=cfg.goals,
            shield=shield,
            log_dir=str(tmp_path),
        )
    )
    ep = rep["hil"]["episodes"][0]
    (overall,) = rep["overall"].values()  # one policy
    assert overall["success_rate"] == 1.0, ep
    assert all(rt["final_state"] == "ARRIVED" for rt in ep["runtimes"])
    if shield:
        assert overall["policy"].endswith("+shield")
        # lock-step is deterministic: the shield decides every policy step and its vetoes
        # (flying at the wall) are exact
        for rt in ep["runtimes"]:
            assert rt["counts"]["shield_decisions"] == rt["policy_ticks"]
        assert [rt["counts"]["shield_vetoes"] for rt in ep["runtimes"]] == [46, 39]


def test_eval_cli_shields_the_learned_policies_only(tmp_path):
    import json

    from mardpg_nav.cli import main

    out = tmp_path / "r.json"
    rc = main(
        [
            "eval",
            "--policy",
            str(SHIPPED),
            "--policy",
            "greedy",
            "--shield",
            "--uavs",
            "2",
            "--episodes",
            "1",
            "--max-steps",
            "60",
            "--workers",
            "1",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    names = {c["policy"] for c in json.loads(out.read_text())["conditions"]}
    assert names == {"mardpg+shield", "greedy"}
    assert main(["eval", "--policy", "memplan", "--shield", "--episodes", "1", "--quiet"]) != 0
