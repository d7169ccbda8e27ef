"""Motion primitives shared by the planners (pure numpy: the onboard runtime imports it).

A primitive is "steer at the maximum rate toward heading + ``dyaw`` and climb angle ``pitch``,
then hold it", flown with the simulator's own kinematics (equation (1)). The oracle
(:mod:`mardpg_sim.baselines.oracle`) judges them on the true map, memplan (:mod:`.planner`) on
its remembered ray hits.
"""

from __future__ import annotations

import numpy as np

from .spec import DEFAULT_SPEC, Spec


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def primitive_grid(n_yaw: int, pitch_deg) -> tuple[np.ndarray, np.ndarray]:
    """The primitives' targets: ``n_yaw`` heading offsets over the full circle × the climb
    angles ``pitch_deg``, as flat (m,) arrays (dyaw, pitch) in rad."""
    yaw = np.linspace(-np.pi, np.pi, int(n_yaw), endpoint=False)
    pitch = np.deg2rad(np.asarray(pitch_deg, dtype=np.float64))
    return np.repeat(yaw, pitch.size), np.tile(pitch, yaw.size)


def primitive_outcomes(
    clr: np.ndarray, pts: np.ndarray, goal: np.ndarray, margin_m: float, arrival_radius_m: float
):
    """Judge primitives from their clearance ``clr`` (k, H, m) and points ``pts`` (k, H, m, 3)
    for UAVs with goals ``goal`` (k, 3). Returns (safe, t_bad, t_goal, reaches) each (k, m)
    and the end's goal distance (k, m): a primitive is safe when it keeps ``margin_m``
    throughout, or reaches the goal before it first does not."""
    H = pts.shape[1]
    bad = clr < margin_m
    t_bad = np.where(bad.any(axis=1), bad.argmax(axis=1), H)
    dgoal = np.linalg.norm(goal[:, None, None, :] - pts, axis=-1)  # (k, H, m)
    at_goal = dgoal <= arrival_radius_m
    t_goal = np.where(at_goal.any(axis=1), at_goal.argmax(axis=1), H + 1)
    reaches = t_goal < t_bad
    return (t_bad == H) | reaches, t_bad, t_goal, reaches, dgoal[:, -1]


def rollout_primitives(
    pos: np.ndarray,
    heading: np.ndarray,
    climb: np.ndarray,
    dyaw: np.ndarray,
    pitch: np.ndarray,
    horizon: int,
    spec: Spec = DEFAULT_SPEC,
) -> tuple[np.ndarray, np.ndarray]:
    """Motion primitives "steer at the maximum rate toward heading + ``dyaw`` and climb angle
    ``pitch``, then hold it" for ``k`` UAVs at pos (k, 3), heading, climb (k,), flown ``horizon``
    steps with equation (1). dyaw, pitch: (m,). Returns points (k, H, m, 3) and first
    actions (k, m, 2) in [-1, 1]."""
    s = spec
    m, H, st, cl = dyaw.size, int(horizon), s.max_steer_rad, s.max_climb_rad
    k = pos.shape[0]
    h = np.repeat(np.asarray(heading, dtype=np.float64)[:, None], m, axis=1)
    c = np.repeat(np.asarray(climb, dtype=np.float64)[:, None], m, axis=1)
    p = np.repeat(np.asarray(pos, dtype=np.float64)[:, None, :], m, axis=1)
    ty = h + dyaw[None]
    tp = np.broadcast_to(pitch[None], (k, m))
    pts = np.empty((k, H, m, 3))
    first = np.zeros((k, m, 2))
    for t in range(H):
        dh = np.clip(wrap(ty - h), -st, st)
        dc = np.clip(tp - c, -st, st)
        if t == 0:
            first = np.stack([dh / st, dc / st], axis=-1)
        h = wrap(h + dh)
        c = np.clip(c + dc, -cl, cl)
        cc = np.cos(c)
        p = p + s.step_length_m * np.stack([np.cos(h) * cc, np.sin(h) * cc, np.sin(c)], -1)
        pts[:, t] = p
    return pts, first


def in_box(points: np.ndarray, bounds_m) -> np.ndarray:
    """(...) bool: points (..., 3) inside the box ``bounds_m`` = (lo (3,), hi (3,)), edges
    included; everything when ``bounds_m`` is None (no geofence)."""
    if bounds_m is None:
        return np.ones(np.shape(points)[:-1], dtype=bool)
    lo, hi = np.asarray(bounds_m[0], dtype=np.float64), np.asarray(bounds_m[1], dtype=np.float64)
    return np.all((points >= lo) & (points <= hi), axis=-1)
