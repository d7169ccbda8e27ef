"""The vehicle response model: step responses against its parameters, presets, the mock's use of
it."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from mardpg_core.spec import wrap_angle  # noqa: E402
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
        vel, yaw, rate, acc = response_step(
            p, vel, yaw, rate, np.array([vel_sp], float), np.array([yaw_sp]), dt
        )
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
    tr = fly(
        first_order(0.0), (0, 0, 0), 0.01, yaw0=math.radians(170.0), yaw_sp=math.radians(-170.0)
    )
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
            nv, ny, _, _ = response_step(
                p, vel[None], np.array([yaw]), np.zeros(1), v_t[None], np.array([yaw_t]), dt
            )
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
        one = response_step(
            ResponseParams(r),
            vel[i : i + 1],
            yaw[i : i + 1],
            rate[i : i + 1],
            sp[i : i + 1],
            ysp[i : i + 1],
            0.02,
        )
        for a, b in zip(allv, one, strict=True):
            np.testing.assert_allclose(a[i], b[0], rtol=0, atol=1e-15)


def test_tilt_follows_acceleration_and_climb_follows_velocity():
    p = ResponseParams(PRESETS["px4"])
    a30 = G_M_S2 * math.tan(math.radians(30.0))
    roll, pitch = tilt_rad(np.array([[a30, 0.0, 0.0]]), np.array([0.0]), p)  # forward, facing north
    assert pitch[0] == pytest.approx(-math.radians(30.0)) and roll[0] == pytest.approx(
        0.0, abs=1e-12
    )
    roll, pitch = tilt_rad(
        np.array([[a30, 0.0, 0.0]]), np.array([-math.pi / 2]), p
    )  # facing west: north is right
    assert roll[0] == pytest.approx(math.radians(30.0)) and pitch[0] == pytest.approx(
        0.0, abs=1e-12
    )
    roll, pitch = tilt_rad(np.array([[100.0, 0.0, 0.0]]), np.array([0.0]), p)
    assert pitch[0] == pytest.approx(-math.radians(45.0))  # MPC_TILTMAX_AIR
    c = climb_rad(np.array([[3.0, 0.0, -3.0], [0.0, 0.0, 0.0]]))
    assert c[0] == pytest.approx(math.radians(45.0)) and c[1] == 0.0


def test_presets_come_from_named_parameter_defaults():
    px4, ac = PRESETS["px4"], PRESETS["arducopter"]
    assert px4.vel_tau_s == pytest.approx(1 / PX4_PARAMS["MPC_XY_VEL_P_ACC"][0])
    assert px4.yaw_rate_max_rad_s == pytest.approx(math.radians(PX4_PARAMS["MC_YAWRATE_MAX"][0]))
    assert px4.yaw_tau_s == pytest.approx(1 / PX4_PARAMS["MC_YAW_P"][0])
    assert ac.yaw_rate_max_rad_s == pytest.approx(
        math.radians(ARDUCOPTER_PARAMS["ATC_SLEW_YAW"][0] / 100)
    )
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
    veh = MockVehicle(
        mavlink.MAVLink(wire, srcSystem=1, srcComponent=1),
        clock=lambda: t[0],
        response="lag03",
        start_ned=(0.0, 0.0, -5.0),
    )
    veh.home_ned = np.zeros(3)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def sp(yaw):
        m = gcs.set_position_target_local_ned_encode(
            0, 1, 1, 1, mio.TYPE_MASK_VEL_YAW, 0, 0, 0, 0.0, 5.0, 0.0, 0, 0, 0, yaw, 0
        )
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
    assert abs(att.roll) > math.radians(5.0) or abs(att.pitch) > math.radians(
        5.0
    )  # tilting to accelerate
    assert 0.5 < veh.vel_ned[1] < 2.0  # 0.3 s lag: about 28 % of 5 m/s after 0.1 s
    ideal = MockVehicle(mavlink.MAVLink(Wire(), srcSystem=1, srcComponent=1), clock=lambda: 0.0)
    assert ideal.response.is_ideal and ideal.response.vel_tau_s == 0.05


# ---------------------------------------------------------------- the simulator option
def _free_world(n=2):
    starts = tuple((5.0 + 3 * i, 5.0, 5.0) for i in range(n))
    goals = tuple((5.0 + 3 * i, 45.0, 5.0) for i in range(n))
    return dict(scene="custom", obstacles=(), starts=starts, goals=goals, uavs=n, max_steps=60)


def _fly(cfg, actions, seed=0):
    from mardpg_sim.core import MultiUAVSim

    sim = MultiUAVSim(cfg)
    out = [sim.reset(seed)]
    hs = [sim.heading.copy()]
    for a in actions:
        obs, *_ = sim.step(a)
        out.append(obs)
        hs.append(sim.heading.copy())
        if sim.all_done:
            break
    pos = sim.pos.copy()
    sim.close()
    return np.array(out), np.array(hs), pos


def test_sim_default_response_is_equation_1_bit_for_bit():
    from mardpg_sim.core import SimConfig

    rng = np.random.default_rng(0)
    acts = [rng.uniform(-1, 1, size=(2, 2)) for _ in range(30)]
    base = SimConfig(**_free_world())
    o1, h1, p1 = _fly(base, acts)
    o2, h2, p2 = _fly(base.replace(response="none"), acts)
    assert np.array_equal(o1, o2) and np.array_equal(p1, p2)
    # a lagging vehicle turns more slowly than it is told to: the heading trails eq. (1)
    o3, h3, _ = _fly(base.replace(response="lag03"), [np.array([[1.0, 0.0], [1.0, 0.0]])] * 6)
    o4, h4, _ = _fly(base, [np.array([[1.0, 0.0], [1.0, 0.0]])] * 6)
    turned_lag = wrap_angle(h3[-1] - h3[0])
    turned_eq1 = wrap_angle(h4[-1] - h4[0])
    assert np.all(turned_lag > 0) and np.all(turned_lag < turned_eq1 - 0.1)
    # the observation's heading is the vehicle's (measured) one
    assert np.allclose(o3[-1][:, 0], wrap_angle(h3[-1]) / np.pi, atol=1e-6)


def test_sim_response_starts_hovering_and_honours_latency():
    from mardpg_sim.core import SimConfig

    cfg = SimConfig(**_free_world(1), response="lag03", action_latency_s=0.1)
    fwd = [np.zeros((1, 2))] * 3
    from mardpg_sim.core import MultiUAVSim

    sim = MultiUAVSim(cfg)
    sim.reset(0)
    y0 = sim.pos[0, 1]
    sim.step(fwd[0])  # the first setpoint arrives 0.1 s late: the vehicle still hovers
    assert sim.pos[0, 1] == pytest.approx(y0, abs=1e-12)
    sim.step(fwd[1])
    moved = sim.pos[0, 1] - y0
    assert 0.0 < moved < 0.5 * 5.0 * 0.1  # lagging: well short of v·dt
    sim.close()
    with pytest.raises(ValueError, match="action_latency_s must be in"):
        SimConfig(action_latency_s=0.5)
    with pytest.raises(ValueError, match="response must be one of"):
        SimConfig(response="jet")


def test_sim_random_response_is_drawn_per_episode_from_the_seed():
    from mardpg_sim.core import MultiUAVSim, SimConfig

    cfg = SimConfig(**_free_world(3), response="random")
    sim = MultiUAVSim(cfg)
    sim.reset(5)
    a = sim.response.vel_tau_s.copy()
    sim.reset(6)
    b = sim.response.vel_tau_s.copy()
    sim.reset(5)
    assert np.array_equal(a, sim.response.vel_tau_s) and not np.array_equal(a, b)
    assert len(set(a.tolist())) == 3  # per UAV
    sim.close()


def test_train_config_response_choices_match_the_simulator():
    from mardpg_sim.core import RESPONSE_CHOICES
    from mardpg_sim.vehicle import RESPONSE_NAMES
    from mardpg_train.config import RESPONSES, TrainConfig

    assert RESPONSES == RESPONSE_CHOICES == ("none", "random") + RESPONSE_NAMES
    sc = TrainConfig(response="random", action_latency_s=0.05).validate().sim_config()
    assert sc.response == "random" and sc.action_latency_s == 0.05
    with pytest.raises(ValueError, match="unknown response"):
        TrainConfig(response="jet").validate()


# ---------------------------------------------------------------- through the HIL chain
def _hil_port(offset: int) -> int:
    w = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    wi = int(w[2:]) if w.startswith("gw") and w[2:].isdigit() else 0
    return 27000 + 100 * wi + offset


def test_hil_lockstep_with_a_slow_vehicle_flies_its_response(tmp_path):
    """A straight flight in free space: the px4 vehicle starts from a hover and lags, so it
    takes longer than eq. (1); ideal stays eq. (1) (the same steps as the simulator)."""
    pytest.importorskip("pybullet")
    pytest.importorskip("onnxruntime")
    pytest.importorskip("torch")
    from fixture_models import export_goal_seeker

    from hil.launcher import HilConfig, run_hil

    model = str(export_goal_seeker(tmp_path / "gs.onnx"))
    w = dict(
        obstacles=(), starts=((20.0, 20.0, 30.0),), goals=((20.0, 45.0, 30.0),), scene="custom"
    )
    steps = {}
    for k, resp in enumerate(("ideal", "px4")):
        rep = run_hil(
            HilConfig(
                model=model,
                uavs=1,
                density=0.0,
                base_port=_hil_port(k),
                response=resp,
                log_dir=str(tmp_path / resp),
                max_steps=200,
                **w,
            )
        )
        (overall,) = rep["overall"].values()  # one policy
        assert overall["success_rate"] == 1.0 and rep["meta"]["response"] == resp
        steps[resp] = int(rep["_records"][0].steps[0])
    assert steps["ideal"] == math.ceil(
        (25.0 - 2.0) / 0.5
    )  # v·dt = 0.5 m per step to the 2 m radius
    assert steps["px4"] > steps["ideal"]


@pytest.mark.slow
def test_bench_wall_counts_touches_from_the_flights(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "wall.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "bench",
            "wall",
            "--flights",
            "2",
            "--base-port",
            str(_hil_port(10)),
            "--log-dir",
            str(tmp_path / "logs"),
            "--json",
            str(out),
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert len(rep["flights"]) == 2 and rep["touched"] == sum(
        f["touched_wall"] for f in rep["flights"]
    )
    for f in rep["flights"]:
        assert f["touched_wall"] == (
            f["outcome"] == "collided" and f["min_wall_clearance_m"] < 0.05
        )
        assert f["max_heading_minus_yaw_deg"] is not None
    assert f"wall touched in {rep['touched']}/2 flights" in r.stdout


def test_cli_response_flags_parse_and_refuse_unknown_names(capsys):
    from mardpg_nav.cli import build_parser

    p = build_parser()
    assert p.parse_args(["mock-autopilot", "--response", "arducopter"]).response == "arducopter"
    assert p.parse_args(["hil", "--model", "m", "--response", "px4"]).response == "px4"
    assert p.parse_args(["hil", "--model", "m"]).response == "ideal"
    assert p.parse_args(["train", "--response", "random"]).response == "random"
    assert p.parse_args(["bench", "wall"]).response == "lag03"
    for argv in (["mock-autopilot", "--response", "jet"], ["train", "--response", "jet"]):
        with pytest.raises(SystemExit):
            p.parse_args(argv)
        assert "invalid choice: 'jet'" in capsys.readouterr().err


def test_eval_condition_carries_the_response():
    from mardpg_sim.evaluation import Condition

    c = Condition(response="px4")
    assert c.sim_config().response == "px4" and c.as_dict("p")["response"] == "px4"
    assert Condition.from_sim_config(c.sim_config()) == c
    assert "response" not in Condition().as_dict("p")  # default rows keep their shape


def test_trainer_fine_tunes_from_the_shipped_actors(tmp_path):
    pytest.importorskip("pybullet")
    torch = pytest.importorskip("torch")
    from pathlib import Path

    from mardpg_train.config import TrainConfig
    from mardpg_train.trainer import Trainer

    shipped = Path(__file__).resolve().parent.parent / "onnx_models" / "mardpg"
    kw = dict(
        uavs=5,
        density=0.0,
        max_steps=30,
        n_envs=1,
        n_workers=0,
        total_steps=60,
        learning_starts=60,
        batch_size=4,
        window=6,
        burn_in=2,
        eval_every=0,
        wall_minutes=0,
        buffer_capacity=600,
        response="random",
        init_actors=str(shipped),
    )
    with Trainer(
        TrainConfig(**kw).validate(), str(tmp_path / "run"), progress=False, tensorboard=False
    ) as tr:
        want = torch.load(shipped / "actors.pt", map_location="cpu", weights_only=False)["actors"]
        for k, v in tr.learner.actors.state_dict().items():
            assert torch.equal(v, want[k]), k
        for k, v in tr.learner.actors_targ.state_dict().items():
            assert torch.equal(v, want[k]), k
        tr.train()  # collects with the randomised vehicle
        assert tr.env_steps >= 60
    with pytest.raises(ValueError, match="do not fit this run: hidden_size 64"):
        Trainer(
            TrainConfig(**dict(kw, actor_hidden=32)).validate(),
            str(tmp_path / "run2"),
            progress=False,
            tensorboard=False,
        )
