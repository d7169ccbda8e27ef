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
