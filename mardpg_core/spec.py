"""The one observation/action spec and the one observation builder.

Everything that must agree between the simulator, the trainer, the exported ONNX
file and the onboard runtime lives here: the rangefinder grid, ranges, speed,
steering limits, the observation layout and its normalisation. This module is
pure numpy (no pybullet, no torch) so that ``deploy/`` can import it on a
companion computer.

Observation layout (paper Section IV.B, ``o = [ϑ, φ, ψ, ξ]``), 30 values, all
normalised by :func:`build_observation`:

====== ===================== ============================ ===============
index  symbol                raw meaning                  policy input
====== ===================== ============================ ===============
0      ϑ  heading            rad from +x (east), wrapped  ϑ / π
1      φ  climb              rad above the horizontal     φ / π
2..26  ψ  25 rangefinders    m in [0, range_max_m]        ψ / range_max_m
27     d  goal distance      m                            min(d / goal_dist_scale_m, goal_dist_clip)
28     ϖ  goal bearing       rad, goal azimuth − ϑ        ϖ / π
29     ϖ_z goal elevation    rad, goal elevation − φ      ϖ_z / π
====== ===================== ============================ ===============

Ray grid: 5 pitch rows × 5 yaw columns, index ``k = row * 5 + col``; rows run
from the lowest pitch to the highest, columns from the rightmost yaw (negative,
FLU) to the leftmost. Directions are relative to the *level* heading frame (yaw
ϑ only): the sensors are fixed to the airframe, and a multicopter flying
velocity setpoints stays close to level, so the same body-frame directions are
valid on the aircraft. With the default ±45° vertical fan and the climb limit of
45°, the direction of travel is always inside the fan.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from dataclasses import dataclass, field

import numpy as np

SPEC_VERSION = 1


@dataclass(frozen=True)
class Spec:
    """Observation/action contract shared by sim, trainer, ONNX export and runtime."""

    ray_yaw_deg: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0)
    """Horizontal fan: yaw offsets of the ray columns from the heading, deg, left positive."""
    ray_pitch_deg: tuple[float, ...] = (-45.0, -22.5, 0.0, 22.5, 45.0)
    """Vertical fan: pitch offsets of the ray rows from the horizontal, deg, up positive."""
    range_max_m: float = 10.0
    """Rangefinder range, m. No hit reads this value."""
    range_min_m: float = 0.0
    """Smallest valid reading, m."""
    speed_m_s: float = 5.0
    """Constant airspeed v, m/s."""
    step_dt_s: float = 0.1
    """Decision period, s (10 Hz). One step of equation (1) moves v·dt = 0.5 m."""
    max_steer_rad: float = math.pi / 6
    """Steering limit per step for ρ and τ, rad (paper: π/6); action ±1 maps to ±this."""
    max_climb_rad: float = math.pi / 4
    """Climb angle φ is clipped to ±this, rad (keeps travel inside the vertical ray fan)."""
    uav_radius_m: float = 0.5
    """UAV sphere radius R, m."""
    goal_dist_scale_m: float = 50.0
    """Goal distance normalisation, m."""
    goal_dist_clip: float = 3.0
    """Upper clip of the normalised goal distance."""
    ray_cone_half_angle_deg: float = 0.0
    """Half-angle of each rangefinder's beam, deg: a reading is the nearest hit inside the
    cone (0 = a thin ray). The simulator casts :func:`beam_directions`; the point-cloud
    source reduces by the same cone. Left out of the JSON (and hash) when 0."""
    version: int = SPEC_VERSION

    # derived, not serialised
    n_rays: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_rays", len(self.ray_yaw_deg) * len(self.ray_pitch_deg))
        if self.range_max_m <= self.range_min_m:
            raise ValueError(
                f"range_max_m={self.range_max_m} must exceed range_min_m={self.range_min_m}"
            )
        if not 0.0 <= self.ray_cone_half_angle_deg < 45.0:
            raise ValueError(
                "ray_cone_half_angle_deg must be in [0, 45) deg, got "
                f"{self.ray_cone_half_angle_deg}"
            )

    @property
    def obs_dim(self) -> int:
        return 2 + self.n_rays + 3

    @property
    def act_dim(self) -> int:
        return 2

    @property
    def step_length_m(self) -> float:
        return self.speed_m_s * self.step_dt_s

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) = (pitch, yaw) of the rangefinder map."""
        return (len(self.ray_pitch_deg), len(self.ray_yaw_deg))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        d["ray_yaw_deg"] = list(self.ray_yaw_deg)
        d["ray_pitch_deg"] = list(self.ray_pitch_deg)
        if (
            d["ray_cone_half_angle_deg"] == 0.0
        ):  # thin rays: the spec (and its hash) as before cones
            del d["ray_cone_half_angle_deg"]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def hash(self) -> str:
        """Short content hash of the spec; travels inside every exported model."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    @classmethod
    def from_json(cls, text: str) -> Spec:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"spec JSON is not valid JSON: {e}") from None
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"spec JSON has unknown fields {sorted(unknown)}")
        if d.get("version", SPEC_VERSION) != SPEC_VERSION:
            raise ValueError(
                f"spec version {d.get('version')} is not supported (expected {SPEC_VERSION})"
            )
        for k in ("ray_yaw_deg", "ray_pitch_deg"):
            if k in d:
                d[k] = tuple(float(x) for x in d[k])
        return cls(**d)


DEFAULT_SPEC = Spec()


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap radians to [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def ray_directions_body(spec: Spec = DEFAULT_SPEC) -> np.ndarray:
    """(n_rays, 3) unit ray directions in the level body frame FLU (x forward, y left, z up)."""
    pitch = np.deg2rad(np.asarray(spec.ray_pitch_deg, dtype=np.float64))[:, None]
    yaw = np.deg2rad(np.asarray(spec.ray_yaw_deg, dtype=np.float64))[None, :]
    d = np.stack(
        np.broadcast_arrays(
            np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)
        ),
        axis=-1,
    )
    return d.reshape(-1, 3)


@functools.lru_cache(maxsize=8)
def _body_dirs_cached(spec: Spec) -> np.ndarray:
    d = ray_directions_body(spec)
    d.setflags(write=False)
    return d


def ray_directions_world(heading_rad: np.ndarray, spec: Spec = DEFAULT_SPEC) -> np.ndarray:
    """(n, n_rays, 3) world-frame ray directions for UAVs with headings ``(n,)``."""
    body = _body_dirs_cached(spec)
    h = np.asarray(heading_rad, dtype=np.float64).reshape(-1, 1)
    c, s = np.cos(h), np.sin(h)
    out = np.empty((h.shape[0], body.shape[0], 3))
    out[..., 0] = c * body[:, 0] - s * body[:, 1]
    out[..., 1] = s * body[:, 0] + c * body[:, 1]
    out[..., 2] = body[:, 2]
    return out


BEAM_RIM_RAYS = 8
"""Sub-rays on a beam's rim (45° apart) around its centre ray: 1 + 8 per beam."""


def beam_directions(dirs: np.ndarray, spec: Spec = DEFAULT_SPEC) -> np.ndarray:
    """(..., 3) unit ray directions -> (..., n_sub, 3) sub-rays of each ray's cone beam.

    With ``spec.ray_cone_half_angle_deg`` = 0 the bundle is the ray itself (n_sub 1);
    otherwise the centre ray and :data:`BEAM_RIM_RAYS` rays on the cone's rim. A beam's
    reading is the minimum over its sub-rays (the nearest hit).
    """
    d = np.asarray(dirs, dtype=np.float64)
    a = math.radians(spec.ray_cone_half_angle_deg)
    if a == 0.0:
        return d[..., None, :]
    # an orthonormal pair (e1, e2) perpendicular to each direction: e1 horizontal
    e1 = np.stack([-d[..., 1], d[..., 0], np.zeros(d.shape[:-1])], axis=-1)
    n1 = np.linalg.norm(e1, axis=-1, keepdims=True)
    e1 = np.where(n1 > 1e-9, e1 / np.maximum(n1, 1e-12), np.array([0.0, 1.0, 0.0]))
    e2 = np.cross(d, e1)
    phi = np.arange(BEAM_RIM_RAYS) * (2 * np.pi / BEAM_RIM_RAYS)
    rim = math.cos(a) * d[..., None, :] + math.sin(a) * (
        np.cos(phi)[:, None] * e1[..., None, :] + np.sin(phi)[:, None] * e2[..., None, :]
    )
    return np.concatenate([d[..., None, :], rim], axis=-2)


def validate_action(action: np.ndarray, name: str = "action") -> np.ndarray:
    """Return ``action`` as float64 ``(n, 2)``; raise ValueError on NaN/inf or values outside [-1,
    1]."""
    a = np.asarray(action, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n_uavs, 2), got {a.shape}")
    if a.size == 0 or (a.min() >= -1.0 - 1e-6 and a.max() <= 1.0 + 1e-6):  # NaN, inf fail here
        return np.clip(a, -1.0, 1.0)
    if not np.all(np.isfinite(a)):
        raise ValueError(
            f"{name} contains NaN or inf: {a[~np.isfinite(a).all(axis=1)][:3].tolist()}"
        )
    if np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"{name} must lie in [-1, 1], got max |a| = {np.abs(a).max():.4g}")
    return np.clip(a, -1.0, 1.0)


def step_kinematics(
    pos_m: np.ndarray,
    heading_rad: np.ndarray,
    climb_rad: np.ndarray,
    action: np.ndarray,
    spec: Spec = DEFAULT_SPEC,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Equation (1) for ``n`` UAVs: ϑ' = ϑ + ρ, φ' = φ + τ, p' = p + v·dt·dir(ϑ', φ').

    ``action`` (n, 2) in [-1, 1] scales to ρ, τ = action × max_steer_rad. ϑ' is
    wrapped to [-π, π); φ' is clipped to ±max_climb_rad. Returns (pos', ϑ', φ').
    """
    a = validate_action(action)
    heading = wrap_angle(np.asarray(heading_rad, dtype=np.float64) + a[:, 0] * spec.max_steer_rad)
    climb = np.clip(
        np.asarray(climb_rad, dtype=np.float64) + a[:, 1] * spec.max_steer_rad,
        -spec.max_climb_rad,
        spec.max_climb_rad,
    )
    step = spec.step_length_m
    cp = np.cos(climb)
    d = np.empty((heading.shape[0], 3))
    d[:, 0] = np.cos(heading) * cp
    d[:, 1] = np.sin(heading) * cp
    d[:, 2] = np.sin(climb)
    return np.asarray(pos_m, dtype=np.float64) + step * d, heading, climb


def goal_geometry(
    pos_m: np.ndarray, goal_m: np.ndarray, heading_rad: np.ndarray, climb_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ξ = [d, ϖ, ϖ_z]: goal distance (m), bearing and elevation relative to ϑ, φ (rad)."""
    delta = np.asarray(goal_m, dtype=np.float64) - np.asarray(pos_m, dtype=np.float64)
    horiz = np.hypot(delta[..., 0], delta[..., 1])
    dist = np.sqrt(horiz**2 + delta[..., 2] ** 2)
    bearing = wrap_angle(np.arctan2(delta[..., 1], delta[..., 0]) - heading_rad)
    elev = wrap_angle(np.arctan2(delta[..., 2], horiz) - climb_rad)
    return dist, bearing, elev


def build_observation(
    heading_rad: np.ndarray,
    climb_rad: np.ndarray,
    ranges_m: np.ndarray,
    pos_m: np.ndarray,
    goal_m: np.ndarray,
    spec: Spec = DEFAULT_SPEC,
) -> np.ndarray:
    """The one observation builder: raw readings of ``n`` UAVs -> policy input ``(n, obs_dim)``
    float32.

    heading_rad, climb_rad: (n,); ranges_m: (n, n_rays) in [range_min_m, range_max_m];
    pos_m, goal_m: (n, 3) in the simulator world frame (x east, y north, z up).
    Raises ValueError on non-finite inputs or readings outside the valid range:
    bad data is the caller's to handle (the runtime holds), never clipped here.
    """
    heading = np.asarray(heading_rad, dtype=np.float64).reshape(-1)
    climb = np.asarray(climb_rad, dtype=np.float64).reshape(-1)
    ranges = np.asarray(ranges_m, dtype=np.float64)
    n = heading.shape[0]
    if ranges.shape != (n, spec.n_rays):
        raise ValueError(f"ranges_m must have shape ({n}, {spec.n_rays}), got {ranges.shape}")
    pos = np.asarray(pos_m, dtype=np.float64).reshape(n, 3)
    goal = np.asarray(goal_m, dtype=np.float64).reshape(n, 3)
    # one finite test on the sum (NaN and inf propagate into it); the per-array test only if it
    # fails
    if not math.isfinite(heading.sum() + climb.sum() + ranges.sum() + pos.sum() + goal.sum()):
        bad = [
            nm
            for nm, arr in (
                ("heading_rad", heading),
                ("climb_rad", climb),
                ("ranges_m", ranges),
                ("pos_m", pos),
                ("goal_m", goal),
            )
            if not np.isfinite(arr).all()
        ]
        if bad:  # else the sum merely overflowed
            raise ValueError(f"{', '.join(bad)} contains NaN or inf")
    if ranges.min() < spec.range_min_m - 1e-9 or ranges.max() > spec.range_max_m + 1e-9:
        raise ValueError(
            f"ranges_m must lie in [{spec.range_min_m}, {spec.range_max_m}] m, "
            f"got [{ranges.min():.4g}, {ranges.max():.4g}]"
        )
    return observation_unchecked(heading, climb, ranges, pos, goal, spec)


def observation_unchecked(
    heading: np.ndarray,
    climb: np.ndarray,
    ranges: np.ndarray,
    pos: np.ndarray,
    goal: np.ndarray,
    spec: Spec = DEFAULT_SPEC,
) -> np.ndarray:
    """:func:`build_observation`'s arithmetic without its checks, for callers whose inputs are
    float64 arrays of the right shapes known to be valid (the simulator's own state)."""
    dist, bearing, elev = goal_geometry(pos, goal, heading, climb)
    obs = np.empty((heading.shape[0], spec.obs_dim), dtype=np.float32)
    obs[:, 0] = wrap_angle(heading) / np.pi
    obs[:, 1] = climb / np.pi
    obs[:, 2 : 2 + spec.n_rays] = ranges / spec.range_max_m
    obs[:, -3] = np.minimum(dist / spec.goal_dist_scale_m, spec.goal_dist_clip)
    obs[:, -2] = bearing / np.pi
    obs[:, -1] = elev / np.pi
    return obs


def add_range_noise(
    ranges_m: np.ndarray, sigma_m: float, rng: np.random.Generator, spec: Spec = DEFAULT_SPEC
) -> np.ndarray:
    """Zero-mean Gaussian sensor noise σ (m) on the readings, clipped to [range_min_m,
    range_max_m]."""
    if sigma_m <= 0.0:
        return ranges_m
    noisy = ranges_m + rng.normal(0.0, sigma_m, size=ranges_m.shape)
    return np.clip(noisy, spec.range_min_m, spec.range_max_m)
