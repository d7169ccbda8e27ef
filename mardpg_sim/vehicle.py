"""How a multicopter answers a velocity + yaw setpoint: one pure-numpy response model.

Used by the mock autopilot (``hil/``) and, as an option, by the simulator
(:class:`mardpg_sim.core.SimConfig` ``response``). Pure numpy, no pybullet, so the
mock imports it cheaply. Frames: velocities in NED (m/s, z down), yaw from north
(rad, clockwise), as the autopilot sees them.

Per step of ``dt`` s, for ``n`` vehicles at once (:func:`response_step`):

1. the vertical setpoint is clamped to the climb/descent limits;
2. velocity follows the setpoint through a first-order lag (time constant
   ``vel_tau_s`` horizontally, ``vel_z_tau_s`` vertically; 0 = no lag), the change
   computed exactly for a constant setpoint over ``dt``;
3. that change is limited to the horizontal acceleration (norm) and the vertical
   up/down accelerations;
4. yaw follows the yaw setpoint through a first-order lag ``yaw_tau_s`` (or a yaw-rate
   setpoint is integrated), limited to ``yaw_rate_max_rad_s`` and, from the last
   rate, to ``yaw_acc_max_rad_s2``.

With no limits and one time constant τ for all three this is exactly the mock's
original motion (``v += (1 − e^(−dt/τ))·(v_sp − v)``, the same for yaw):
:data:`PRESETS` ``["ideal"]``.

Attitude: a multicopter tilts its thrust to accelerate, so :func:`tilt_rad` gives
roll/pitch from the acceleration the step produced (capped at ``tilt_max_rad``);
:func:`climb_rad` gives the flight-path angle from the velocity.

Presets (defaults of the named autopilot parameters; docs/HIL.md has the table):

* ``px4`` — OFFBOARD velocity setpoints go straight into the velocity controller
  (no trajectory smoothing in OFFBOARD), so the lag is 1/``MPC_XY_VEL_P_ACC`` and
  1/``MPC_Z_VEL_P_ACC``; the acceleration is capped by the tilt limit
  g·tan(``MPC_TILTMAX_AIR``); ``MPC_Z_VEL_MAX_UP/DN`` cap climb/descent; yaw follows
  ``MC_YAW_P`` capped by ``MC_YAWRATE_MAX``.
* ``arducopter`` — GUIDED velocity is shaped by the position controller's kinematic
  limits from WPNAV: ``WPNAV_ACCEL`` horizontally, ``WPNAV_ACCEL_Z`` vertically,
  ``WPNAV_SPEED_UP/DN``; the lag is the time to reach that acceleration at the
  shaping jerk ``PSC_JERK_XY`` / ``PSC_JERK_Z``; yaw in auto/guided is slewed at
  ``ATC_SLEW_YAW`` with ``ATC_ACCEL_Y_MAX`` and shaped by ``ATC_INPUT_TC``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from mardpg_core.spec import wrap_angle

G_M_S2 = 9.80665

_FIELDS = (
    "vel_tau_s",
    "vel_z_tau_s",
    "acc_xy_max_m_s2",
    "acc_up_max_m_s2",
    "acc_down_max_m_s2",
    "vel_up_max_m_s",
    "vel_down_max_m_s",
    "yaw_tau_s",
    "yaw_rate_max_rad_s",
    "yaw_acc_max_rad_s2",
    "tilt_max_rad",
    "latency_s",
)


@dataclass(frozen=True)
class VehicleResponse:
    """Response parameters of one vehicle (``math.inf`` = no limit, 0 s = no lag)."""

    name: str = "custom"
    vel_tau_s: float = 0.0
    """Horizontal velocity lag, s (time to 63 % of a velocity step)."""
    vel_z_tau_s: float = 0.0
    """Vertical velocity lag, s."""
    acc_xy_max_m_s2: float = math.inf
    """Horizontal acceleration limit (norm), m/s²."""
    acc_up_max_m_s2: float = math.inf
    """Upward acceleration limit, m/s²."""
    acc_down_max_m_s2: float = math.inf
    """Downward acceleration limit, m/s²."""
    vel_up_max_m_s: float = math.inf
    """Climb-rate limit, m/s."""
    vel_down_max_m_s: float = math.inf
    """Descent-rate limit, m/s."""
    yaw_tau_s: float = 0.0
    """Yaw lag, s (time to 63 % of a yaw step, below the rate limit)."""
    yaw_rate_max_rad_s: float = math.inf
    """Yaw-rate limit, rad/s."""
    yaw_acc_max_rad_s2: float = math.inf
    """Yaw angular-acceleration limit, rad/s²."""
    tilt_max_rad: float = math.pi / 2
    """Largest tilt reported (and, with g, the largest horizontal acceleration: g·tan)."""
    latency_s: float = 0.0
    """Setpoint latency, s: in the simulator the new setpoint acts this long after the decision
    (at most one decision period). The mock's link latency is ``mardpg hil --delay-ms``."""

    def __post_init__(self) -> None:
        for f in _FIELDS:
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and not math.isnan(v) and v >= 0):
                raise ValueError(
                    f"vehicle response {f} must be a number >= 0 (inf = no limit), got {v!r}"
                )
        for f in ("vel_tau_s", "vel_z_tau_s", "yaw_tau_s", "latency_s"):
            if not math.isfinite(getattr(self, f)):
                raise ValueError(f"vehicle response {f} must be finite, got {getattr(self, f)!r}")
        if not 0 < self.tilt_max_rad <= math.pi / 2:
            raise ValueError(
                f"vehicle response tilt_max_rad must be in (0, π/2], got {self.tilt_max_rad!r}"
            )

    @property
    def is_ideal(self) -> bool:
        """No limits and no latency: the mock's original first-order motion."""
        return all(math.isinf(getattr(self, f)) for f in _FIELDS[2:7] + _FIELDS[8:10]) and (
            self.latency_s == 0 and self.tilt_max_rad == math.pi / 2
        )

    @property
    def acc_xy_limit_m_s2(self) -> float:
        """The horizontal acceleration limit with the tilt limit's g·tan(tilt_max) folded in."""
        tilt = G_M_S2 * math.tan(self.tilt_max_rad) if self.tilt_max_rad < math.pi / 2 else math.inf
        return min(self.acc_xy_max_m_s2, tilt)

    def replace(self, **kw) -> VehicleResponse:
        return dataclasses.replace(self, **kw)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def first_order(tau_s: float, name: str = "ideal") -> VehicleResponse:
    """No limits, one lag τ for velocity and yaw: the mock's original motion."""
    return VehicleResponse(name=name, vel_tau_s=tau_s, vel_z_tau_s=tau_s, yaw_tau_s=tau_s)


_DEG = math.pi / 180.0

# Parameter defaults (value, parameter) — the source of every preset number.
PX4_PARAMS = {
    "MPC_XY_VEL_P_ACC": (1.8, "horizontal velocity P gain, (m/s²)/(m/s)"),
    "MPC_Z_VEL_P_ACC": (4.0, "vertical velocity P gain, (m/s²)/(m/s)"),
    "MPC_TILTMAX_AIR": (45.0, "maximum tilt in air, deg"),
    "MPC_Z_VEL_MAX_UP": (3.0, "maximum ascent velocity (manual and offboard), m/s"),
    "MPC_Z_VEL_MAX_DN": (1.5, "maximum descent velocity (manual and offboard), m/s"),
    "MC_YAW_P": (2.8, "yaw angle P gain, (rad/s)/rad"),
    "MC_YAWRATE_MAX": (200.0, "maximum yaw rate, deg/s"),
}
ARDUCOPTER_PARAMS = {
    "WPNAV_ACCEL": (250.0, "horizontal acceleration, cm/s²"),
    "WPNAV_ACCEL_Z": (100.0, "vertical acceleration, cm/s²"),
    "WPNAV_SPEED_UP": (250.0, "climb speed, cm/s"),
    "WPNAV_SPEED_DN": (150.0, "descent speed, cm/s"),
    "PSC_JERK_XY": (5.0, "horizontal shaping jerk, m/s³"),
    "PSC_JERK_Z": (5.0, "vertical shaping jerk, m/s³"),
    "ATC_SLEW_YAW": (6000.0, "yaw target slew rate in auto/guided, cdeg/s"),
    "ATC_ACCEL_Y_MAX": (27000.0, "yaw acceleration limit, cdeg/s²"),
    "ATC_INPUT_TC": (0.15, "attitude input shaping time constant, s"),
    "ANGLE_MAX": (3000.0, "maximum lean angle, cdeg"),
}


def _px4() -> VehicleResponse:
    p = {k: v for k, (v, _) in PX4_PARAMS.items()}
    return VehicleResponse(
        name="px4",
        vel_tau_s=1.0 / p["MPC_XY_VEL_P_ACC"],
        vel_z_tau_s=1.0 / p["MPC_Z_VEL_P_ACC"],
        tilt_max_rad=p["MPC_TILTMAX_AIR"] * _DEG,
        acc_xy_max_m_s2=math.inf,  # tilt caps it: g·tan 45°
        vel_up_max_m_s=p["MPC_Z_VEL_MAX_UP"],
        vel_down_max_m_s=p["MPC_Z_VEL_MAX_DN"],
        yaw_tau_s=1.0 / p["MC_YAW_P"],
        yaw_rate_max_rad_s=p["MC_YAWRATE_MAX"] * _DEG,
    )


def _arducopter() -> VehicleResponse:
    p = {k: v for k, (v, _) in ARDUCOPTER_PARAMS.items()}
    acc, acc_z = p["WPNAV_ACCEL"] / 100.0, p["WPNAV_ACCEL_Z"] / 100.0
    return VehicleResponse(
        name="arducopter",
        vel_tau_s=acc / p["PSC_JERK_XY"],
        vel_z_tau_s=acc_z / p["PSC_JERK_Z"],
        acc_xy_max_m_s2=acc,
        acc_up_max_m_s2=acc_z,
        acc_down_max_m_s2=acc_z,
        vel_up_max_m_s=p["WPNAV_SPEED_UP"] / 100.0,
        vel_down_max_m_s=p["WPNAV_SPEED_DN"] / 100.0,
        yaw_tau_s=p["ATC_INPUT_TC"],
        yaw_rate_max_rad_s=p["ATC_SLEW_YAW"] / 100.0 * _DEG,
        yaw_acc_max_rad_s2=p["ATC_ACCEL_Y_MAX"] / 100.0 * _DEG,
        tilt_max_rad=p["ANGLE_MAX"] / 100.0 * _DEG,
    )


PRESETS: dict[str, VehicleResponse] = {
    "ideal": first_order(0.05),  # the mock's original motion (lock-step HIL passes τ = 0)
    "px4": _px4(),
    "arducopter": _arducopter(),
    # the vehicle of the wall-crossing check: 0.3 s lag on velocity and yaw, 200 °/s yaw cap
    "lag03": VehicleResponse(
        name="lag03", vel_tau_s=0.3, vel_z_tau_s=0.3, yaw_tau_s=0.3, yaw_rate_max_rad_s=200.0 * _DEG
    ),
}
RESPONSE_NAMES = tuple(PRESETS)


def preset(name: str) -> VehicleResponse:
    """The named preset; ValueError naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(
            f"vehicle response must be one of {', '.join(RESPONSE_NAMES)}, got {name!r}"
        ) from None


# Per-episode randomisation for training (uniform per UAV; see docs/SIMULATOR.md).
RANDOM_RANGES: dict[str, tuple[float, float]] = {
    "vel_tau_s": (0.1, 0.6),
    "vel_z_tau_s": (0.1, 0.4),
    "acc_xy_max_m_s2": (2.5, 10.0),
    "vel_up_max_m_s": (2.5, 4.0),
    "vel_down_max_m_s": (1.5, 3.0),
    "yaw_tau_s": (0.1, 0.4),
    "yaw_rate_max_rad_s": (60.0 * _DEG, 300.0 * _DEG),
    "latency_s": (0.0, 0.1),
}


class ResponseParams:
    """The parameters of ``n`` vehicles as ``(n,)`` arrays (one per :class:`VehicleResponse`
    field)."""

    def __init__(self, responses: VehicleResponse | list[VehicleResponse], n: int | None = None):
        rs = [responses] * (n or 1) if isinstance(responses, VehicleResponse) else list(responses)
        if n is not None and len(rs) != n:
            raise ValueError(f"{len(rs)} vehicle responses for {n} vehicles")
        self.n = len(rs)
        self.responses = rs
        for f in _FIELDS:
            setattr(self, f, np.array([getattr(r, f) for r in rs], dtype=np.float64))
        self.acc_xy_limit_m_s2 = np.array([r.acc_xy_limit_m_s2 for r in rs], dtype=np.float64)
        self._lag_dt: float | None = None  # the last step's lag factors, reused while dt repeats

    def subset(self, idx: np.ndarray) -> ResponseParams:
        """The parameters of vehicles ``idx`` (cached: the flying set changes rarely)."""
        key = tuple(int(i) for i in idx)
        cache = self.__dict__.setdefault("_subsets", {})
        if key not in cache:
            cache[key] = ResponseParams([self.responses[i] for i in key])
        return cache[key]

    def lag_factors(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """((n, 3) velocity factors [xy, xy, z], (n,) yaw factor) for a step of ``dt`` s."""
        if dt != self._lag_dt:
            a_xy, a_z = _lag_factor(dt, self.vel_tau_s), _lag_factor(dt, self.vel_z_tau_s)
            self._lag_v = np.stack([a_xy, a_xy, a_z], axis=-1)
            self._lag_y = _lag_factor(dt, self.yaw_tau_s)
            self._lag_dt = dt
        return self._lag_v, self._lag_y

    @classmethod
    def sample(
        cls,
        rng: np.random.Generator,
        n: int,
        base: VehicleResponse | None = None,
        ranges: dict[str, tuple[float, float]] | None = None,
    ) -> ResponseParams:
        """``n`` vehicles with each ranged field drawn U(lo, hi) per vehicle (others from
        ``base``)."""
        base = base or PRESETS["px4"]
        ranges = RANDOM_RANGES if ranges is None else ranges
        draws = {k: rng.uniform(lo, hi, size=n) for k, (lo, hi) in ranges.items()}
        rs = [
            base.replace(name="random", **{k: float(v[i]) for k, v in draws.items()})
            for i in range(n)
        ]
        return cls(rs)


def _lag_factor(dt: float, tau: np.ndarray) -> np.ndarray:
    """1 − e^(−dt/τ) (1 where τ = 0): the share of a constant step's error removed in dt.

    ``math.exp`` per vehicle, not ``np.exp``: the two can differ in the last bit, and the
    ideal preset must reproduce the mock's original motion exactly."""
    return np.array([1.0 - math.exp(-dt / t) if t > 0 else 1.0 for t in tau.tolist()])


def response_step(
    p: ResponseParams,
    vel_ned: np.ndarray,
    yaw_rad: np.ndarray,
    yaw_rate_rad_s: np.ndarray,
    vel_sp_ned: np.ndarray,
    yaw_sp_rad: np.ndarray,
    dt: float,
    yaw_rate_sp_rad_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Advance ``n`` vehicles by ``dt`` s toward their setpoints.

    vel_ned, vel_sp_ned: (n, 3) NED m/s; yaw_rad, yaw_rate_rad_s, yaw_sp_rad: (n,) (a NaN yaw
    setpoint holds yaw, or integrates ``yaw_rate_sp_rad_s`` (n,) where that is finite).
    Returns (velocity (n, 3), yaw (n,) wrapped, yaw rate (n,), acceleration (n, 3) m/s²).
    """
    vel = np.asarray(vel_ned, dtype=np.float64)
    sp = np.array(vel_sp_ned, dtype=np.float64)
    # np.minimum/np.maximum, not np.clip: the same values, a fraction of the call overhead
    sp[:, 2] = np.minimum(np.maximum(sp[:, 2], -p.vel_up_max_m_s), p.vel_down_max_m_s)
    lag_v, lag_y = p.lag_factors(dt)
    dv = lag_v * (sp - vel)
    # acceleration limits: horizontal norm, vertical up (−z) / down (+z)
    lim = p.acc_xy_limit_m_s2 * dt
    h = np.hypot(dv[:, 0], dv[:, 1])
    over = h > lim
    if over.any():
        dv[over, :2] *= (lim[over] / h[over])[:, None]
    dv[:, 2] = np.minimum(np.maximum(dv[:, 2], -p.acc_up_max_m_s2 * dt), p.acc_down_max_m_s2 * dt)
    new_vel = vel + dv

    yaw = np.asarray(yaw_rad, dtype=np.float64)
    ysp = np.asarray(yaw_sp_rad, dtype=np.float64)
    has_yaw = np.isfinite(ysp)
    if has_yaw.all():
        step = lag_y * wrap_angle(ysp - yaw)
    else:
        step = np.zeros_like(yaw)
        step[has_yaw] = lag_y[has_yaw] * wrap_angle(ysp[has_yaw] - yaw[has_yaw])
        if yaw_rate_sp_rad_s is not None:
            rsp = np.asarray(yaw_rate_sp_rad_s, dtype=np.float64)
            use = ~has_yaw & np.isfinite(rsp)
            step[use] = rsp[use] * dt
    rate0 = np.asarray(yaw_rate_rad_s, dtype=np.float64)
    rmax = p.yaw_rate_max_rad_s * dt
    step = np.minimum(np.maximum(step, -rmax), rmax)
    dr = p.yaw_acc_max_rad_s2 * dt
    step = np.minimum(np.maximum(step, (rate0 - dr) * dt), (rate0 + dr) * dt)
    new_yaw = wrap_angle(yaw + step)
    return new_vel, new_yaw, step / dt, dv / dt


def tilt_rad(
    acc_ned: np.ndarray, yaw_rad: np.ndarray, p: ResponseParams
) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) (n,) rad of multicopters producing ``acc_ned`` (n, 3) at yaw (n,).

    The thrust vector is a − g; pitching the nose down accelerates forward, rolling right
    accelerates right. Both are capped at ``tilt_max_rad``.
    """
    a = np.asarray(acc_ned, dtype=np.float64)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    fwd = c * a[:, 0] + s * a[:, 1]
    right = -s * a[:, 0] + c * a[:, 1]
    up = np.maximum(G_M_S2 - a[:, 2], 1e-3)  # thrust's vertical share
    pitch = np.arctan2(-fwd, up)
    roll = np.arctan2(right * np.cos(pitch), up)
    return np.clip(roll, -p.tilt_max_rad, p.tilt_max_rad), np.clip(
        pitch, -p.tilt_max_rad, p.tilt_max_rad
    )


def climb_rad(vel_ned: np.ndarray, min_speed_m_s: float = 1e-6) -> np.ndarray:
    """Flight-path angle above the horizontal (n,) rad from NED velocities (n, 3); 0 when still."""
    v = np.asarray(vel_ned, dtype=np.float64)
    sp = np.linalg.norm(v, axis=-1)
    out = np.zeros(v.shape[:-1])
    m = sp > min_speed_m_s
    out[m] = np.arcsin(np.clip(-v[m, 2] / sp[m], -1.0, 1.0))
    return out
