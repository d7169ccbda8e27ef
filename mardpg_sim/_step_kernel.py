"""Compiled simulator step (numba): what :meth:`mardpg_sim.core.MultiUAVSim.step` computes
around its ray cast, in two calls per step instead of about 140 numpy calls.

``step_before_cast``: equation (1) (or the positions a caller gives), the flying UAVs' new
state, path length, goal distance, geofence test, the nearest other flying UAV, the ray
directions and the Bullet ray segments. ``step_after_cast``: clearance, events, reward (the
paper's equation (3) with the extras), outcome and the next observation.

Every value is the one the vectorised numpy step computed, operation for operation:
``tests/test_sim_pinned.py`` hashes fixed-seed rollouts stored before these kernels existed.
Two orders matter. A 3-vector's squared norm, which numpy's ``add.reduce`` sums as ``(x² + y²)
+ z²``, and the UAV–UAV distance, which ``einsum('ijk,ijk->ij')`` sums as ``(x² + z²) + y²``.
cos, sin, exp, atan2 and hypot are the C library's in both numpy and numba (numpy's own SIMD
versions need AVX-512, which ``NPY_DISABLE_CPU_FEATURES`` turns off; ARCHITECTURE.md).
The signatures are given, so the machine code is compiled (or loaded from numba's cache) when
the module is imported, with the first simulator.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _wrap(x):
    return (x + _PI) % _TWO_PI - _PI


@njit(
    "i8(f8[:, ::1], b1, f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], f8[::1], f8[::1], b1[::1],"
    " b1, f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[:, :, ::1], f8[::1],"
    " f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1], b1[::1], f8[::1], f8[:, :, ::1],"
    " f8[:, ::1], f8[:, ::1])",
    cache=True,
)
def step_before_cast(
    a, use_action, given_pos, given_heading, given_climb,
    pos, heading, climb, was, everyone, goal, lo, hi, body_x, body_y, body_z, old_dirs, c,
    out_pos, out_heading, out_climb, path_len, new_dist, inside, nearest, dirs, start, end,
):  # fmt: skip
    """The flying UAVs (``was``) move to equation (1)'s state from action ``a`` (n, 2)
    (``use_action``) or to ``given_*``; the others keep theirs. Fills the ``out_*`` state,
    adds the distance flown to ``path_len``, fills ``new_dist`` (goal distance), ``inside``
    (geofence ``lo``..``hi``), ``nearest`` (centre distance to the nearest other flying UAV;
    inf if none), ``dirs`` (n, r, 3) ray directions (the others' rows copied from
    ``old_dirs``) and the flying UAVs' ray segments ``start``/``end`` in order, r per UAV.
    c = (max_steer_rad, max_climb_rad, step_length_m, ray start r0, range_max_m).
    Returns the number of flying UAVs, or -1 (nothing written) if a flying UAV's action is
    NaN or outside [-1, 1]."""
    n = pos.shape[0]
    r = body_x.shape[0]
    k_steer, max_climb, step_len, r0, rmax = c[0], c[1], c[2], c[3], c[4]
    if use_action:
        for i in range(n):
            if was[i] and not (
                a[i, 0] >= -1.0 and a[i, 0] <= 1.0 and a[i, 1] >= -1.0 and a[i, 1] <= 1.0
            ):
                return -1
    k = 0
    for i in range(n):
        if not was[i]:
            out_pos[i, 0], out_pos[i, 1], out_pos[i, 2] = pos[i, 0], pos[i, 1], pos[i, 2]
            out_heading[i], out_climb[i] = heading[i], climb[i]
            for j in range(r):
                dirs[i, j, 0] = old_dirs[i, j, 0]
                dirs[i, j, 1] = old_dirs[i, j, 1]
                dirs[i, j, 2] = old_dirs[i, j, 2]
            continue
        if use_action:
            h = _wrap(heading[i] + a[i, 0] * k_steer)
            cl = min(max(climb[i] + a[i, 1] * k_steer, -max_climb), max_climb)
            cp = math.cos(cl)
            ch = math.cos(h)
            sh = math.sin(h)
            x = pos[i, 0] + step_len * (ch * cp)
            y = pos[i, 1] + step_len * (sh * cp)
            z = pos[i, 2] + step_len * math.sin(cl)
        else:
            h, cl = given_heading[i], given_climb[i]
            ch = math.cos(h)
            sh = math.sin(h)
            x, y, z = given_pos[i, 0], given_pos[i, 1], given_pos[i, 2]
        sx, sy, sz = x - pos[i, 0], y - pos[i, 1], z - pos[i, 2]
        path_len[i] += math.sqrt((sx * sx + sy * sy) + sz * sz)
        out_pos[i, 0], out_pos[i, 1], out_pos[i, 2] = x, y, z
        out_heading[i], out_climb[i] = h, cl
        for j in range(r):
            bx, by, bz = body_x[j], body_y[j], body_z[j]
            dx = ch * bx - sh * by
            dy = sh * bx + ch * by
            dirs[i, j, 0], dirs[i, j, 1], dirs[i, j, 2] = dx, dy, bz
            m = k * r + j
            start[m, 0], start[m, 1], start[m, 2] = x + dx * r0, y + dy * r0, z + bz * r0
            end[m, 0], end[m, 1], end[m, 2] = x + dx * rmax, y + dy * rmax, z + bz * rmax
        k += 1
    for i in range(n):
        gx = goal[i, 0] - out_pos[i, 0]
        gy = goal[i, 1] - out_pos[i, 1]
        gz = goal[i, 2] - out_pos[i, 2]
        new_dist[i] = math.sqrt((gx * gx + gy * gy) + gz * gz)
        inside[i] = (
            out_pos[i, 0] >= lo[0] and out_pos[i, 1] >= lo[1] and out_pos[i, 2] >= lo[2]
            and out_pos[i, 0] <= hi[0] and out_pos[i, 1] <= hi[1] and out_pos[i, 2] <= hi[2]
        )  # fmt: skip
        best = np.inf
        if was[i] and k > 1:
            for j in range(n):
                if j == i or not was[j]:
                    continue
                dx = out_pos[i, 0] - out_pos[j, 0]
                dy = out_pos[i, 1] - out_pos[j, 1]
                dz = out_pos[i, 2] - out_pos[j, 2]
                d2 = (dx * dx + dz * dz) + dy * dy  # einsum's order
                if d2 < best:
                    best = d2
            best = math.sqrt(best)
        nearest[i] = best
    return k


@njit(
    "void(f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[::1],"
    " b1[::1], f8[::1], f8[::1], b1[::1], b1, b1, i8, f8[::1], f4[:, ::1], f8[::1], i1[::1],"
    " b1[::1], i1[::1], i1[::1], f4[:, ::1])",
    cache=True,
)
def step_after_cast(
    pos, goal, heading, climb, ranges, obs_ranges, world_clear, nearest, inside, new_dist,
    dist_goal, was, everyone, time_up, fwd_ray, c, old_obs,
    reward, event, active, outcome, hit, obs,
):  # fmt: skip
    """Clearance (``world_clear`` minus the radius, and the nearest other flying UAV), events,
    reward, outcome and hit of the collided, the UAVs still flying (``active``) and the
    observation (``obs_ranges`` are the readings it shows; the others' rows copied from
    ``old_obs``). c = (uav_radius_m, arrival_radius_m, range_max_m, goal_dist_scale_m,
    goal_dist_clip, alpha, lam, sigma, r_free, δ1, δ2, δ3, δ4 · r_step, arrival bonus,
    collision penalty); the two extras are added only where one of them is non-zero, as the
    numpy step added them."""
    n = pos.shape[0]
    r = ranges.shape[1]
    R, arr_r, rmax, g_scale, g_clip = c[0], c[1], c[2], c[3], c[4]
    alpha, lam, sigma, r_free = c[5], c[6], c[7], c[8]
    d1, d2, d3, step_term, bonus, penalty = c[9], c[10], c[11], c[12], c[13], c[14]
    extras = bonus != 0.0 or penalty != 0.0
    two_r = 2.0 * R
    for i in range(n):
        dmin = world_clear[i] - R
        near = nearest[i] - two_r
        if near < dmin:
            dmin = near
        collided = (dmin < 0.0) or not inside[i]
        arrived = new_dist[i] <= arr_r
        if not everyone:
            collided = collided and was[i]
            arrived = arrived and was[i]
        arrived = arrived and not collided
        ev = np.int8(1 if arrived else 0) | np.int8(2 if collided else 0)
        if time_up and was[i] and ev == 0:
            ev = np.int8(3)
        event[i] = ev
        r_trans = alpha * (dist_goal[i] - new_dist[i])
        r_col = -lam * math.exp(-sigma * max(dmin, 0.0))
        r_fr = r_free * (1.0 if ranges[i, fwd_ray] >= rmax else 0.0)
        rw = d1 * r_trans + d2 * r_col + d3 * r_fr + step_term
        if extras:
            rw = rw + bonus * (1.0 if arrived else 0.0) + penalty * (1.0 if collided else 0.0)
        if not everyone and not was[i]:
            rw = 0.0
        reward[i] = rw
        if ev != 0:
            outcome[i] = ev
        if collided:
            if not inside[i]:
                hit[i] = 3  # HIT_BOUNDS
            elif nearest[i] - two_r < 0.0:
                hit[i] = 2  # HIT_UAV
            else:
                hit[i] = 1  # HIT_OBSTACLE
        active[i] = was[i] and ev == 0
        if not (everyone or was[i]):
            for j in range(obs.shape[1]):
                obs[i, j] = old_obs[i, j]
            continue
        gx = goal[i, 0] - pos[i, 0]
        gy = goal[i, 1] - pos[i, 1]
        gz = goal[i, 2] - pos[i, 2]
        horiz = math.hypot(gx, gy)
        dist = math.sqrt(horiz * horiz + gz * gz)
        obs[i, 0] = _wrap(heading[i]) / _PI
        obs[i, 1] = climb[i] / _PI
        for j in range(r):
            obs[i, 2 + j] = obs_ranges[i, j] / rmax
        obs[i, 2 + r] = min(dist / g_scale, g_clip)
        obs[i, 3 + r] = _wrap(math.atan2(gy, gx) - heading[i]) / _PI
        obs[i, 4 + r] = _wrap(math.atan2(gz, horiz) - climb[i]) / _PI
