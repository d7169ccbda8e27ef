"""Frames, one module: simulator world (x east, y north, z up) <-> MAVLink local NED.

north = y, east = x, down = -z; yaw_ned = π/2 − ϑ (wrapped). Body frames: the
simulator's level body frame is FLU (x forward, y left, z up); MAVLink's is FRD.
"""

from __future__ import annotations

import numpy as np

from .spec import DEFAULT_SPEC, Spec, ray_directions_body, wrap_angle


def sim_to_ned(p_sim: np.ndarray) -> np.ndarray:
    """(..., 3) world (E, N, U) -> NED (N, E, D)."""
    p = np.asarray(p_sim, dtype=np.float64)
    return np.stack([p[..., 1], p[..., 0], -p[..., 2]], axis=-1)


def ned_to_sim(p_ned: np.ndarray) -> np.ndarray:
    """(..., 3) NED (N, E, D) -> world (E, N, U)."""
    p = np.asarray(p_ned, dtype=np.float64)
    return np.stack([p[..., 1], p[..., 0], -p[..., 2]], axis=-1)


def heading_to_yaw_ned(heading_rad: np.ndarray | float) -> np.ndarray:
    """Simulator heading ϑ (from east, CCW) -> NED yaw (from north, CW)."""
    return wrap_angle(np.pi / 2 - np.asarray(heading_rad))


def yaw_ned_to_heading(yaw_ned_rad: np.ndarray | float) -> np.ndarray:
    return wrap_angle(np.pi / 2 - np.asarray(yaw_ned_rad))


def attitude_to_heading_climb(yaw_ned_rad: float, pitch_rad: float) -> tuple[float, float]:
    """ATTITUDE yaw (NED, from north, CW) and pitch (FRD, nose up > 0) -> the simulator's heading ϑ
    (from east, CCW) and climb φ (up > 0) of the airframe, i.e. of the rays fixed to it."""
    return float(yaw_ned_to_heading(yaw_ned_rad)), float(pitch_rad)


def velocity_ned(
    heading_rad: np.ndarray | float, climb_rad: np.ndarray | float, speed_m_s: float
) -> np.ndarray:
    """Velocity setpoint v·(cosγ·cosψ, cosγ·sinψ, −sinγ) in NED for heading ϑ, climb γ."""
    yaw = heading_to_yaw_ned(heading_rad)
    c = np.cos(np.asarray(climb_rad, dtype=np.float64))
    return speed_m_s * np.stack(
        [c * np.cos(yaw), c * np.sin(yaw), -np.sin(np.asarray(climb_rad, dtype=np.float64))],
        axis=-1,
    )


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def ray_quaternions_frd(spec: Spec = DEFAULT_SPEC) -> np.ndarray:
    """(n_rays, 4) quaternions (w, x, y, z) rotating body FRD +x onto each ray's direction.

    These are the DISTANCE_SENSOR ``quaternion`` values for ``orientation`` = 100
    (MAV_SENSOR_ROTATION_CUSTOM), in the spec's ray order.
    """
    pitch = np.deg2rad(np.asarray(spec.ray_pitch_deg))[:, None]
    yaw_frd = -np.deg2rad(np.asarray(spec.ray_yaw_deg))[
        None, :
    ]  # FLU left-positive -> FRD right-positive
    pitch, yaw_frd = np.broadcast_arrays(pitch, yaw_frd)
    cz, sz = np.cos(yaw_frd / 2), np.sin(yaw_frd / 2)
    cy, sy = np.cos(pitch / 2), np.sin(pitch / 2)
    q = np.stack([cz * cy, -sz * sy, cz * sy, cy * sz], axis=-1)  # q_z(yaw) ⊗ q_y(pitch)
    return q.reshape(-1, 4)


def quat_forward_frd(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> the rotated FRD +x axis, (..., 3)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)


def ray_directions_frd(spec: Spec = DEFAULT_SPEC) -> np.ndarray:
    """(n_rays, 3) the spec's ray directions in body FRD."""
    return flu_to_frd(ray_directions_body(spec))
