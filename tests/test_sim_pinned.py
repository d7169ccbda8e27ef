"""Pinned rollouts: fixed worlds and seeds give exactly the same observations, rewards, events.

The worlds (tests/data/pinned_worlds.json) are generated worlds stored as custom obstacle
lists, so these digests pin the simulator's step (kinematics, clearance, rays, reward,
observation) independently of the world generator. The digests of the pillars, cylinders
and forest worlds were computed with the simulator as it stood before its per-step cost was
reduced and before ring rays became analytic; the rings digests are those of the compiled
ring-ray kernel, and the numpy reference of ring rays still gives the digests pinned before the
per-step cost was reduced (REFERENCE_RINGS): any change to what such a world returns, a reordered
floating-point operation included, changes them. numpy's SIMD math kernels differ in the last
bit between CPUs: the digests are those of its AVX2 (X86_V3) kernels, which the Makefile
selects on every machine (NPY_DISABLE_CPU_FEATURES).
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
    ): "05047c73cacb6891354c23fec3f8dd65de0d599ffa8336936a7a04bfbe915c27",
    (
        "pillars-10-6-0.3",
        6,
        0.0,
    ): "bd5527171c1400b76430a3e42db755a55e512ec873364dcdc248b2e9b01a6e63",
    (
        "cylinders-5-3-0.05",
        3,
        0.0,
    ): "d4c7f406033e255cf940064d8262b632a362ce08234c11a481fb22e96c5d2a5a",
    ("forest-10-4-0.1", 4, 0.1): "ec92a257a3ff46876eb05e64fb70530d47ea80521f2179942416f3d12d59580b",
    # rings: pinned on the compiled ring-ray kernel (REFERENCE_RINGS: the numpy reference's)
    ("rings-5-5-0.1", 5, 0.0): "9ec7b16325bb35c0301dbf8c2038efd95da9f7dce14dbdbb90779126179ee066",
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
    ): "324dde89d3d37fb2db48853d79d527c1295d7cf5e866666fd3d7bb640c4d9e85",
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
    ): "536d425e58f587f5e3837f5d32562c0a16eb68be44f3733744bff6f0ecccf479",
    (
        "rings",
        10,
        14,
        "none",
        0.0,
    ): "e8ac660924bec68701b8b7ca126346866af29e463cfc5c14e9ec555641badf2b",
    (
        "rings",
        5,
        15,
        "none",
        3.0,
    ): "c5a44a5350316cf5d79d838702aee3f287e1500037cddb223156c804176197b5",
    (
        "pillars",
        5,
        16,
        "random",
        0.0,
    ): "905c9201fef5044abbe6ce04a750dabb56e5c5c31c5f5255ca7ef650d09c7b9f",
    (
        "rings",
        5,
        17,
        "px4",
        0.0,
    ): "9703f04d9279f9ca3995c8fad9af8b7089b79b189e1e8ad15166f71f5416517a",
}
PINNED_ENV = {
    ("pillars", 5, 21): "8af580c601c63b86d94bca7f9dd8385a851a3dfd7552f294fc61bad2a8160b4d",
    ("rings", 5, 22): "7d7204fbc58e3e5b06fe48a3b83cca5e97ac080d0856987caad8e3f560bae007",
}


# The rings digests above are the compiled ring-ray kernel's. With the vectorised numpy
# reference (TorusSet.first_hit_numpy) the same rollouts give the digests pinned before the
# kernel: it changes only the last bits of ring ranges (every observation, reward and event of
# these rollouts is the same; test_torus_rays bounds the ranges' difference).
REFERENCE_RINGS = {
    (
        "rollout",
        "rings-5-5-0.1",
        5,
        0.0,
    ): "548e04d6cadb5bc4670eaa001c218af73993a74eeadd01993c311c1722233ffe",
    (
        "generated",
        "rings",
        10,
        14,
        "none",
        0.0,
    ): "6ecf213a305bfb0760c4ba174596f21d2f53ad5d6aa4077201848072b0cd1772",
    (
        "generated",
        "rings",
        5,
        15,
        "none",
        3.0,
    ): "031add28c93c81580c5fcf2e7da0ea98b94c1ab7a4a126c1e0dfd7eaffdec220",
    (
        "generated",
        "rings",
        5,
        17,
        "px4",
        0.0,
    ): "b2171005709586cc220bb21a9204dd27116ac38fd9ff1dafc9ffc0fc8ea1f2f5",
    ("env", "rings", 5, 22): "6a7f32aa5114aac58a064d441d2352636940f67c831a441600dc3a938366903d",
}


@pytest.mark.parametrize("key", sorted(REFERENCE_RINGS))
def test_rings_rollouts_with_numpy_reference_rays(key, monkeypatch):
    from mardpg_sim.torus import TorusSet

    monkeypatch.setattr(TorusSet, "first_hit", TorusSet.first_hit_numpy)
    digest = {"rollout": rollout_digest, "generated": generated_digest, "env": env_digest}
    assert digest[key[0]](*key[1:]) == REFERENCE_RINGS[key]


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
