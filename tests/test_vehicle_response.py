"""The vehicle response model: step responses against its parameters, presets, the mock's use of it."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from mardpg_sim.spec import wrap_angle  # noqa: E402
from mardpg_sim.vehicle import (  # noqa: E402
    ARDUCOPTER_PARAMS,
    G_M_S2,
    PRESETS,
    PX4_PARAMS,
    RANDOM_RANGES,
    ResponseParams,
    VehicleResponse,
    climb_rad,
    first_order,
    preset,
    response_step,
    tilt_rad,
)

NAN = np.array([math.nan])


def fly(resp, vel_sp, seconds, dt=0.01, vel0=(0.0, 0.0, 0.0), yaw0=0.0, yaw_sp=math.nan):
    """Hold one setpoint for ``seconds``; returns per-step (t, vel (3,), yaw, rate, acc (3,))."""
    p = ResponseParams(resp)
    vel = np.array([vel0], dtype=float)
    yaw, rate = np.array([yaw0]), np.zeros(1)
    out = []
    for k in range(int(round(seconds / dt))):
        vel, yaw, rate, acc = response_step(p, vel, yaw, rate, np.array([vel_sp], float), np.array([yaw_sp]), dt)
        out.append(((k + 1) * dt, vel[0].copy(), float(yaw[0]), float(rate[0]), acc[0].copy()))
    return out


def test_velocity_step_reaches_63_percent_at_its_time_constant():
    for tau in (0.3, PRESETS["px4"].vel_tau_s):
        r = VehicleResponse(vel_tau_s=tau, vel_z_tau_s=tau)
        for dt in (0.01, 0.02):
            trace = fly(r, (5.0, 0.0, 0.0), 3 * tau, dt=dt)
            v_at_tau = np.interp(tau, [t for t, *_ in trace], [v[0] for _, v, *_ in trace])
            assert abs(v_at_tau / 5.0 - (1 - math.exp(-1))) < 0.01, (tau, dt, v_at_tau)
    # exactly on a step boundary the discretisation is exact
    tr = fly(VehicleResponse(vel_tau_s=0.3), (5.0, 0.0, 0.0), 0.3, dt=0.01)
    assert tr[-1][1][0] == pytest.approx(5.0 * (1 - math.exp(-1)), abs=1e-12)


def test_horizontal_acceleration_never_exceeds_the_limit():
    ac = PRESETS["arducopter"]
    assert ac.acc_xy_max_m_s2 == pytest.approx(2.5)
    # full reversal 5 -> -5 m/s: limited to 2.5 m/s² the whole way, so it takes >= 4 s
    trace = fly(ac, (-5.0, 0.0, 0.0), 6.0, vel0=(5.0, 0.0, 0.0))
    acc = np.array([np.hypot(a[0], a[1]) for *_, a in trace])
    assert acc.max() <= 2.5 + 1e-9 and acc.max() > 2.49
    t_done = next(t for t, v, *_ in trace if v[0] < -4.95)
    assert t_done >= 4.0
    # px4: the tilt limit g·tan(MPC_TILTMAX_AIR) caps a lag that would ask for more
    px4 = PRESETS["px4"]
    assert px4.acc_xy_limit_m_s2 == pytest.approx(G_M_S2 * math.tan(math.radians(45.0)))
    trace = fly(px4.replace(vel_tau_s=0.05), (-5.0, 0.0, 0.0), 2.0, vel0=(5.0, 0.0, 0.0))
    acc = np.array([np.hypot(a[0], a[1]) for *_, a in trace])
    assert acc.max() <= px4.acc_xy_limit_m_s2 + 1e-9 and acc.max() > 0.99 * px4.acc_xy_limit_m_s2


def test_climb_and_descent_limits_and_vertical_acceleration():
    px4 = PRESETS["px4"]
    up = fly(px4, (0.0, 0.0, -5.0), 3.0)
    dn = fly(px4, (0.0, 0.0, 5.0), 3.0)
    assert up[-1][1][2] == pytest.approx(-PX4_PARAMS["MPC_Z_VEL_MAX_UP"][0], abs=1e-3)
    assert dn[-1][1][2] == pytest.approx(PX4_PARAMS["MPC_Z_VEL_MAX_DN"][0], abs=1e-3)
    assert min(v[2] for _, v, *_ in up) >= -3.0 - 1e-12
    ac = PRESETS["arducopter"]
    tr = fly(ac, (0.0, 0.0, -5.0), 5.0)
    assert tr[-1][1][2] == pytest.approx(-2.5, abs=1e-3)
    assert max(abs(a[2]) for *_, a in tr) <= 1.0 + 1e-9  # WPNAV_ACCEL_Z


def test_yaw_rate_is_capped_and_yaw_lags():
    r = PRESETS["lag03"]
    target = math.radians(170.0)
    trace = fly(r, (0.0, 0.0, 0.0), 3.0, yaw_sp=target)
    rates = np.array([rt for _, _, _, rt, _ in trace])
    assert np.abs(rates).max() <= math.radians(200.0) + 1e-9
    assert np.abs(rates).max() > math.radians(199.0)  # the cap binds on a large step
    t_90 = next(t for t, _, y, *_ in trace if y >= math.radians(153.0))
    assert t_90 >= 153.0 / 200.0
    assert abs(wrap_angle(trace[-1][2] - target)) < 1e-3
    # a small step stays below the cap: first-order, 63 % at τ
    small = fly(r, (0.0, 0.0, 0.0), 0.3, yaw_sp=math.radians(10.0))
    assert small[-1][2] == pytest.approx(math.radians(10.0) * (1 - math.exp(-1)), abs=1e-9)
    # the yaw acceleration limit (ArduCopter ATC_ACCEL_Y_MAX) ramps the rate up
    ac = PRESETS["arducopter"]
    tr = fly(ac, (0.0, 0.0, 0.0), 2.0, yaw_sp=math.radians(90.0))
    r_ = np.array([x[3] for x in tr])
    assert np.diff(np.concatenate([[0.0], r_])).max() <= ac.yaw_acc_max_rad_s2 * 0.01 + 1e-9
    assert np.abs(r_).max() <= ac.yaw_rate_max_rad_s + 1e-9
    # the short way round: +170° -> -170° turns 20°, not 340°
    tr = fly(first_order(0.0), (0, 0, 0), 0.01, yaw0=math.radians(170.0), yaw_sp=math.radians(-170.0))
    assert tr[-1][2] == pytest.approx(math.radians(-170.0))


def test_ideal_is_the_original_first_order_motion_bit_for_bit():
    rng = np.random.default_rng(0)
    for tau in (0.0, 0.05):
        p = ResponseParams(first_order(tau))
        vel, yaw = rng.normal(size=3), 0.3
        for _ in range(50):
            dt = float(rng.uniform(0.001, 0.1))
            v_t, yaw_t = rng.normal(size=3) * 3, float(rng.uniform(-3, 3))
            a = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0
            old_vel = vel + a * (v_t - vel)
            old_yaw = float(wrap_angle(yaw + a * float(wrap_angle(yaw_t - yaw))))
            nv, ny, _, _ = response_step(p, vel[None], np.array([yaw]), np.zeros(1), v_t[None],
                                         np.array([yaw_t]), dt)  # fmt: skip
            assert np.array_equal(nv[0], old_vel) and float(ny[0]) == old_yaw
            vel, yaw = nv[0], float(ny[0])
    assert PRESETS["ideal"].is_ideal and not PRESETS["px4"].is_ideal


def test_vectorised_over_vehicles_equals_one_by_one():
    rs = [PRESETS["px4"], PRESETS["arducopter"], PRESETS["lag03"], PRESETS["ideal"]]
    rng = np.random.default_rng(1)
    vel, sp = rng.normal(size=(4, 3)), rng.normal(size=(4, 3)) * 4
    yaw, ysp = rng.uniform(-3, 3, 4), rng.uniform(-3, 3, 4)
    rate = rng.normal(size=4)
    allv = response_step(ResponseParams(rs), vel, yaw, rate, sp, ysp, 0.02)
    for i, r in enumerate(rs):
        one = response_step(ResponseParams(r), vel[i : i + 1], yaw[i : i + 1], rate[i : i + 1],
                            sp[i : i + 1], ysp[i : i + 1], 0.02)  # fmt: skip
        for a, b in zip(allv, one, strict=True):
            np.testing.assert_allclose(a[i], b[0], rtol=0, atol=1e-15)


def test_tilt_follows_acceleration_and_climb_follows_velocity():
    p = ResponseParams(PRESETS["px4"])
    a30 = G_M_S2 * math.tan(math.radians(30.0))
    roll, pitch = tilt_rad(np.array([[a30, 0.0, 0.0]]), np.array([0.0]), p)  # forward, facing north
    assert pitch[0] == pytest.approx(-math.radians(30.0)) and roll[0] == pytest.approx(0.0, abs=1e-12)
    roll, pitch = tilt_rad(np.array([[a30, 0.0, 0.0]]), np.array([-math.pi / 2]), p)  # facing west: north is right
    assert roll[0] == pytest.approx(math.radians(30.0)) and pitch[0] == pytest.approx(0.0, abs=1e-12)
    roll, pitch = tilt_rad(np.array([[100.0, 0.0, 0.0]]), np.array([0.0]), p)
    assert pitch[0] == pytest.approx(-math.radians(45.0))  # MPC_TILTMAX_AIR
    c = climb_rad(np.array([[3.0, 0.0, -3.0], [0.0, 0.0, 0.0]]))
    assert c[0] == pytest.approx(math.radians(45.0)) and c[1] == 0.0


def test_presets_come_from_named_parameter_defaults():
    px4, ac = PRESETS["px4"], PRESETS["arducopter"]
    assert px4.vel_tau_s == pytest.approx(1 / PX4_PARAMS["MPC_XY_VEL_P_ACC"][0])
    assert px4.yaw_rate_max_rad_s == pytest.approx(math.radians(PX4_PARAMS["MC_YAWRATE_MAX"][0]))
    assert px4.yaw_tau_s == pytest.approx(1 / PX4_PARAMS["MC_YAW_P"][0])
    assert ac.yaw_rate_max_rad_s == pytest.approx(math.radians(ARDUCOPTER_PARAMS["ATC_SLEW_YAW"][0] / 100))
    assert ac.vel_down_max_m_s == pytest.approx(ARDUCOPTER_PARAMS["WPNAV_SPEED_DN"][0] / 100)


def test_bad_parameters_and_names_are_one_line_errors():
    with pytest.raises(ValueError, match="vel_tau_s must be a number >= 0"):
        VehicleResponse(vel_tau_s=-0.1)
    with pytest.raises(ValueError, match="yaw_tau_s must be finite"):
        VehicleResponse(yaw_tau_s=math.inf)
    with pytest.raises(ValueError, match="must be one of ideal, px4, arducopter"):
        preset("betaflight")


def test_sampled_parameters_lie_in_their_ranges():
    p = ResponseParams.sample(np.random.default_rng(3), 64)
    for k, (lo, hi) in RANDOM_RANGES.items():
        v = getattr(p, k)
        assert v.shape == (64,) and v.min() >= lo and v.max() <= hi and v.std() > 0
    q = ResponseParams.sample(np.random.default_rng(3), 64)
    assert np.array_equal(p.vel_tau_s, q.vel_tau_s)  # the generator decides


def test_mock_reports_the_vehicles_yaw_and_tilt_not_the_command():
    from pymavlink.dialects.v20 import common as mavlink

    from deploy import mavlink_io as mio
    from hil.mock_autopilot import MockVehicle

    class Wire:
        def __init__(self):
            self.parser, self.msgs = mavlink.MAVLink(None), []

        def write(self, buf):
            self.msgs += self.parser.parse_buffer(bytes(buf)) or []

    t = [0.0]
    wire = Wire()
    veh = MockVehicle(mavlink.MAVLink(wire, srcSystem=1, srcComponent=1), clock=lambda: t[0],
                      response="lag03", start_ned=(0.0, 0.0, -5.0))  # fmt: skip
    veh.home_ned = np.zeros(3)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def sp(yaw):
        m = gcs.set_position_target_local_ned_encode(0, 1, 1, 1, mio.TYPE_MASK_VEL_YAW, 0, 0, 0,
                                                     0.0, 5.0, 0.0, 0, 0, 0, yaw, 0)  # fmt: skip
        m.pack(gcs)
        return m

    veh.armed, veh.custom_mode = True, mio.PX4_OFFBOARD
    for _ in range(10):  # 0.1 s of a 90° yaw command while accelerating east
        t[0] += 0.01
        veh.handle(sp(math.pi / 2))
        veh.step_physics(0.01)
    veh.send_state()
    att = [m for m in wire.msgs if m.get_type() == "ATTITUDE"][-1]
    assert att.yaw == pytest.approx(veh.yaw_rad, abs=1e-6)
    assert 0.0 < att.yaw <= math.radians(20.0) + 1e-6  # 200 °/s × 0.1 s, far from the 90° commanded
    assert att.yawspeed == pytest.approx(math.radians(200.0), rel=1e-3)
    assert abs(att.roll) > math.radians(5.0) or abs(att.pitch) > math.radians(5.0)  # tilting to accelerate
    assert 0.5 < veh.vel_ned[1] < 2.0  # 0.3 s lag: about 28 % of 5 m/s after 0.1 s
    ideal = MockVehicle(mavlink.MAVLink(Wire(), srcSystem=1, srcComponent=1), clock=lambda: 0.0)
    assert ideal.response.is_ideal and ideal.response.vel_tau_s == 0.05
