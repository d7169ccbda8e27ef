"""Pinned rollouts: fixed worlds and seeds give exactly the same observations, rewards, events.

The worlds (tests/data/pinned_worlds.json) are generated worlds stored as custom obstacle
lists, so these digests pin the simulator's step (kinematics, clearance, rays, reward,
observation) independently of the world generator. The digests of the pillars, cylinders
and forest worlds were computed with the simulator as it stood before its per-step cost was
reduced and before ring rays became analytic, the rings digest with the analytic ring rays
before the per-step cost was reduced: any change to what such a world returns, a reordered
floating-point operation included, changes them.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from mardpg_sim.core import MultiUAVSim, SimConfig

WORLDS = json.loads((Path(__file__).parent / "data" / "pinned_worlds.json").read_text())["worlds"]


def rollout_digest(name: str, seed: int, noise: float = 0.0) -> str:
    """sha256 over a 200-step goal-seeking rollout with jittered actions (reset when all are
    done)."""
    w = WORLDS[name]
    n = len(w["starts"])
    cfg = SimConfig(
        uavs=n,
        range_sigma=noise,
        max_steps=130,
        obstacles=tuple(w["obstacles"]),
        starts=tuple(map(tuple, w["starts"])),
        goals=tuple(map(tuple, w["goals"])),
    )
    sim = MultiUAVSim(cfg)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    obs = sim.reset(seed)
    h.update(obs.tobytes())
    for t in range(200):
        if sim.all_done:
            obs = sim.reset(seed + 1000 + t)
            h.update(obs.tobytes())
        a = np.clip(3.0 * obs[:, -2:].astype(np.float64) + rng.normal(0, 0.2, (n, 2)), -1, 1)
        obs, reward, event, done = sim.step(a)
        for arr in (obs, reward, event, done, sim.ranges_m, sim.ray_dirs, sim.pos, sim.clearance()):
            h.update(np.ascontiguousarray(arr).tobytes())
    sim.close()
    return h.hexdigest()


PINNED = {
    (
        "pillars-5-1-0.05",
        1,
        0.0,
    ): "a3ef269cb89371fa1126139478b316f6f033c74bf4dbfc97c76e86b1d39319c7",
    (
        "pillars-10-2-0.1",
        2,
        0.0,
    ): "c82dbe5bbe720090062b163fe3a4e1b7830712cf92069da4748c7accf734ec42",
    (
        "pillars-10-6-0.3",
        6,
        0.0,
    ): "8ff397d2b467abe5e1cc9af5b0d913e34fc65cb6243141764d06d96603dd9a5c",
    (
        "cylinders-5-3-0.05",
        3,
        0.0,
    ): "9a2bc95fd92107ce5563855906745981726f5fe3203ec9cd89d6ae7a41bba71f",
    ("forest-10-4-0.1", 4, 0.1): "ec92a257a3ff46876eb05e64fb70530d47ea80521f2179942416f3d12d59580b",
    # rings: pinned once ring rays were analytic (the mesh gave other readings)
    ("rings-5-5-0.1", 5, 0.0): "b5607788c0436f73edc78accf8216c76b09686dfdeac53ff48c722f5538ce846",
}


@pytest.mark.parametrize("key", sorted(PINNED))
def test_rollout_bit_identical(key):
    assert rollout_digest(*key) == PINNED[key]


def generated_digest(
    scene: str, n: int, seed: int, response: str = "none", cone_deg: float = 0.0
) -> str:
    """sha256 over a 160-step rollout in generated worlds (volume scale: the generator's own
    axis), with a vehicle response or cone beams where asked: the step's other code paths."""
    from mardpg_core.spec import Spec

    cfg = SimConfig(
        scene=scene,
        density=0.1,
        density_scale="volume",
        uavs=n,
        max_steps=90,
        response=response,
        spec=Spec(ray_cone_half_angle_deg=cone_deg),
    )
    sim = MultiUAVSim(cfg)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    obs = sim.reset(seed)
    h.update(obs.tobytes())
    for t in range(160):
        if sim.all_done:
            obs = sim.reset(seed + 1000 + t)
            h.update(obs.tobytes())
        a = np.clip(3.0 * obs[:, -2:].astype(np.float64) + rng.normal(0, 0.3, (n, 2)), -1, 1)
        obs, reward, event, done = sim.step(a)
        for arr in (obs, reward, event, done, sim.ranges_m, sim.ray_dirs, sim.pos, sim.clearance()):
            h.update(np.ascontiguousarray(arr).tobytes())
    sim.close()
    return h.hexdigest()


def env_digest(scene: str, n: int, seed: int) -> str:
    """sha256 over a PettingZoo rollout: observations, rewards, flags and infos per agent."""
    from mardpg_sim.env import make_env

    env = make_env(scene=scene, density=0.1, density_scale="volume", uavs=n, max_steps=60)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    obs, infos = env.reset(seed=seed)
    for _t in range(120):
        if not env.agents:
            obs, infos = env.reset()
        act = {
            a: np.clip(3.0 * obs[a][-2:] + rng.normal(0, 0.3, 2), -1, 1).astype(np.float32)
            for a in env.agents
        }
        obs, rew, term, trunc, infos = env.step(act)
        for a in sorted(obs):
            h.update(a.encode())
            h.update(obs[a].tobytes())
            h.update(np.float64(rew[a]).tobytes())
            h.update(bytes([term[a], trunc[a]]))
            i = infos[a]
            for k in ("position", "goal", "ranges_m", "ray_dirs"):
                h.update(np.ascontiguousarray(i[k]).tobytes())
            h.update(repr((i["heading"], i["climb"], i["event"], i["path_length_m"])).encode())
    env.close()
    return h.hexdigest()


# computed on the simulator before the per-step cost and the ring-ray pass were batched
PINNED_GENERATED = {
    (
        "pillars",
        10,
        11,
        "none",
        0.0,
    ): "8b2820a2cab66b467218d7dd674d5391824a95aaea1d7cb45d5ffcc94e09f43d",
    (
        "cylinders",
        10,
        12,
        "none",
        0.0,
    ): "475457672e5f8e421576debf90503f976ffac12dfe68ccdecc8536eeb446dcb6",
    (
        "forest",
        10,
        13,
        "none",
        0.0,
    ): "a4fd8afd3d4b7e3e344b9721686ca60439ff12a1fbf23528f36dc597ac138cf5",
    (
        "rings",
        10,
        14,
        "none",
        0.0,
    ): "40ea87afd1dc89c82ba920f71fe2a03b984a623bc0fbf58e601ca7831b555ce1",
    (
        "rings",
        5,
        15,
        "none",
        3.0,
    ): "0c6842a835bd3c1eddbd0170f5bc402a8adeea8b82be670be694c45ca9d3a45c",
    (
        "pillars",
        5,
        16,
        "random",
        0.0,
    ): "7fce0d0ecf21361f78d76f309fd9dab25f7a6293734eaf093cea4b75c5389d57",
    (
        "rings",
        5,
        17,
        "px4",
        0.0,
    ): "82940dfe2506567722a04a822e5f6be53f1e9e3b4616f59de06198e0f8d55430",
}
PINNED_ENV = {
    ("pillars", 5, 21): "0e908b3fd303233bb4e55079c2dd6d00fb85e5edfe4b8e6050e6284c7c05f3c0",
    ("rings", 5, 22): "921f8a25b3cef5355801db684e5e32b626b7de497e12ebb3cb99909f38478db6",
}


@pytest.mark.parametrize("key", sorted(PINNED_GENERATED))
def test_generated_rollout_bit_identical(key):
    assert generated_digest(*key) == PINNED_GENERATED[key]


@pytest.mark.parametrize("key", sorted(PINNED_ENV))
def test_env_rollout_bit_identical(key):
    assert env_digest(*key) == PINNED_ENV[key]


def _episode_trace(sim: MultiUAVSim, seed: int, steps: int = 12) -> list[bytes]:
    """Everything a reset and the first ``steps`` steps return, as bytes."""
    obs = sim.reset(seed)
    w = sim.world
    out = [sim.scene.encode(), repr(w.obstacles).encode(), w.starts.tobytes(), w.goals.tobytes()]
    out.append(obs.tobytes())
    rng = np.random.default_rng(seed)
    for _t in range(steps):
        a = np.clip(
            3.0 * obs[:, -2:].astype(np.float64) + rng.normal(0, 0.3, (sim.n_uavs, 2)), -1, 1
        )
        obs, reward, event, done = sim.step(a)
        for arr in (obs, reward, event, done, sim.ranges_m, sim.pos, sim.clearance()):
            out.append(np.ascontiguousarray(arr).tobytes())
    return out


def test_consecutive_resets_of_one_sim_match_fresh_sims():
    """One sim reset again and again (its Bullet client reused, families switching under
    scene 'all') gives exactly what a fresh sim gives for each seed."""
    cfg = SimConfig(scene="all", density=0.3, uavs=5, max_steps=50)
    reused = MultiUAVSim(cfg)
    scenes = set()
    for seed in (3, 11, 1, 4, 0, 9):  # rings, pillars, cylinders, forest, rings, cylinders
        got = _episode_trace(reused, seed)
        scenes.add(reused.scene)
        fresh = MultiUAVSim(cfg)
        assert got == _episode_trace(fresh, seed), seed
        fresh.close()
    reused.close()
    assert scenes == {"pillars", "cylinders", "forest", "rings"}  # every family, switching
