"""Cone beams in the simulator: sub-ray bundles reduced by the nearest hit; thin rays unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from mardpg_core.spec import DEFAULT_SPEC, Spec, beam_directions, ray_directions_world  # noqa: E402
from mardpg_sim.core import MultiUAVSim, SimConfig  # noqa: E402

# a thin pole 4 m ahead of the UAV (heading +x), between the forward ray and its neighbours
POLE = {
    "shape": "box",
    "position": [24.0, 21.0, 30.0],
    "orientation": [0, 0, 0, 1],
    "half_extents": [0.2, 0.2, 30.0],
}


def _sim(spec: Spec) -> MultiUAVSim:
    cfg = SimConfig(
        scene="custom",
        uavs=1,
        obstacles=(POLE,),
        starts=((20.0, 20.0, 30.0),),
        goals=((60.0, 20.0, 30.0),),
        spec=spec,
    )
    sim = MultiUAVSim(cfg)
    sim.reset(0)
    return sim


def test_beams_see_what_thin_rays_miss():
    thin = _sim(DEFAULT_SPEC)
    cone = Spec(ray_cone_half_angle_deg=15.0)
    wide = _sim(cone)
    heading = float(thin.heading[0])
    r_thin, r_wide = thin.ranges_m[0], wide.ranges_m[0]
    # the pole is 14 deg left of ahead (atan(1/4)): no thin ray meets it, the forward beam does
    assert np.all(r_thin == DEFAULT_SPEC.range_max_m), r_thin
    assert r_wide[12] < 4.5 and np.all(r_wide <= r_thin)
    # the beam reading is the nearest of its 9 sub-ray hits, cast here by hand
    sub = beam_directions(ray_directions_world(np.array([heading]), cone), cone)[0]  # (25, 9, 3)
    pos = np.broadcast_to(wide.pos[0], sub.shape).reshape(-1, 3)
    hits = wide.world.cast_rays(pos, sub.reshape(-1, 3), np.zeros(len(pos), dtype=np.int64))
    assert np.array_equal(hits.reshape(25, 9).min(axis=1), r_wide)
    assert math.isclose(float(wide.heading[0]), heading)
    thin.close()
    wide.close()
