"""HIL bridge pieces without processes: the advance() code path and the fault injector."""

from __future__ import annotations

import numpy as np
import pytest

from hil.faults import DOWNLINK, UPLINK, FaultConfig, LinkFaults
from mardpg_core.spec import step_kinematics

pytest.importorskip("pybullet")


def test_advance_reproduces_step():
    """HilSim.advance(step_kinematics(a)) == MultiUAVSim.step(a): same events, rewards, rays."""
    from hil.bridge import HilSim
    from mardpg_sim.core import MultiUAVSim, SimConfig

    cfg = SimConfig(uavs=4, density=0.2, density_scale="volume", max_steps=60)
    a, b = MultiUAVSim(cfg), HilSim(cfg)
    rng = np.random.default_rng(0)
    try:
        a.reset(1234)
        b.reset(1234)
        while not a.all_done:
            act = np.where(a.active[:, None], rng.uniform(-1, 1, (4, 2)), 0.0)
            pos, h, c = step_kinematics(b.pos, b.heading, b.climb, act, b.spec)
            _, ra, ea, _ = a.step(act)
            rb, eb = b.advance(pos, h, c)
            np.testing.assert_array_equal(ea, eb)
            np.testing.assert_allclose(ra, rb, rtol=0, atol=1e-12)
            np.testing.assert_allclose(a.ranges_m, b.ranges_m, atol=1e-9)
        assert b.all_done
        np.testing.assert_array_equal(a.outcome, b.outcome)
        np.testing.assert_allclose(a.path_length_m, b.path_length_m)
    finally:
        a.close()
        b.close()


class _Msg:
    def __init__(self, kind: str):
        self.kind = kind

    def get_type(self) -> str:
        return self.kind


def test_drop_rate_and_seeded():
    def run(seed):
        lf = LinkFaults(FaultConfig(drop=0.3), np.random.default_rng(seed))
        for _ in range(4000):
            lf.submit(UPLINK, _Msg("X"), 0.0)
        return len(lf.due(0.0))

    n = run(1)
    assert 0.27 < 1 - n / 4000 < 0.33
    assert run(1) == n  # seeded


def test_delay_jitter_and_order():
    lf = LinkFaults(FaultConfig(delay_ms=100, jitter_ms=20), np.random.default_rng(0))
    for k in range(50):
        lf.submit(DOWNLINK, _Msg("ATTITUDE"), k * 0.01)
    assert lf.due(0.099) == []
    got = lf.due(0.5 + 0.12)
    assert len(got) == 50 and lf.pending == 0


def test_outage_window_both_ways():
    lf = LinkFaults(FaultConfig(outage_s=2.0, outage_at_s=3.0), np.random.default_rng(0))
    lf.episode_t0 = 10.0
    for t in np.arange(10.0, 17.0, 0.1):
        lf.submit(UPLINK, _Msg("X"), t)
        lf.submit(DOWNLINK, _Msg("Y"), t)
    assert lf.counts["up_outage"] == lf.counts["down_outage"] == 20
    assert not lf.in_outage(12.99) and lf.in_outage(13.0) and not lf.in_outage(15.0)


def test_sensor_dropout_only_distance_sensor():
    lf = LinkFaults(FaultConfig(sensor_dropout=0.5), np.random.default_rng(0))
    for _ in range(1000):
        lf.submit(DOWNLINK, _Msg("DISTANCE_SENSOR"), 0.0)
        lf.submit(DOWNLINK, _Msg("ATTITUDE"), 0.0)
        lf.submit(UPLINK, _Msg("DISTANCE_SENSOR"), 0.0)
    kinds = [(d, m.get_type()) for d, m in lf.due(0.0)]
    assert kinds.count((DOWNLINK, "ATTITUDE")) == 1000
    assert kinds.count((UPLINK, "DISTANCE_SENSOR")) == 1000
    assert 400 < kinds.count((DOWNLINK, "DISTANCE_SENSOR")) < 600


def test_bad_fault_config():
    with pytest.raises(ValueError, match="--drop must be a probability"):
        FaultConfig(drop=1.5)
    with pytest.raises(ValueError, match="--delay-ms"):
        FaultConfig(delay_ms=-1)
