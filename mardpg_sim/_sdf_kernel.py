"""Compiled grid signed distance (numba): :meth:`mardpg_sim.geometry.ObstacleSet.sdf` with a
finite cutoff, one point at a time.

The same candidate tables (per cell of the static horizontal grid, the obstacles within the
cutoff) and the same arithmetic, operation for operation, as the vectorised numpy reference
(:meth:`~mardpg_sim.geometry.ObstacleSet.sdf_numpy`): the results are bit-identical
(``tests/test_sim_world.py``), without the (points × candidates) temporaries and ~10 numpy calls
per shape. The signature is given, so the machine code is compiled (or loaded from numba's
cache) when the module is imported: by ``ObstacleSet.prepare``, with the world.
"""

from __future__ import annotations

import math

from numba import njit

SHAPE_CODES = {"box": 0, "cylinder": 1, "sphere": 2, "torus": 3}


@njit(
    "void(f8[:, ::1], f8, f8, f8, f8, f8, f8, i8, f8[:, :, ::1], f8[:, :, :, ::1], f8[:, :, ::1],"
    " f8[::1])",
    cache=True,
)
def grid_sdf_min(p, lo0, lo1, lim0, lim1, ny2, cell_m, code, c, rot, prm, out):
    """out[i] = min(out[i], SDF of point i to each candidate of its cell) for one shape group.

    p (m, 3); the padded grid: cell (i, j) of a point is clip(floor((p - lo) / cell_m), -1,
    lim) and its row ``i·ny2 + j``; c (cells, w, 3) centres, rot (cells, w, 3, 3)
    world-from-local, prm (cells, w, 3) the shape's sizes (box: half extents; cylinder: radius,
    half height; sphere: radius; torus: major, minor radius)."""
    w = c.shape[1]
    for i in range(p.shape[0]):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        ci = min(max((x - lo0) // cell_m, -1.0), lim0)
        cj = min(max((y - lo1) // cell_m, -1.0), lim1)
        cell = int(ci * ny2 + cj)
        best = out[i]
        for k in range(w):
            dx = x - c[cell, k, 0]
            dy = y - c[cell, k, 1]
            dz = z - c[cell, k, 2]
            if code == 2:  # sphere
                s = math.sqrt(dx * dx + dy * dy + dz * dz) - prm[cell, k, 0]
            else:
                M = rot[cell, k]
                l0 = dx * M[0, 0] + dy * M[1, 0] + dz * M[2, 0]
                l1 = dx * M[0, 1] + dy * M[1, 1] + dz * M[2, 1]
                l2 = dx * M[0, 2] + dy * M[1, 2] + dz * M[2, 2]
                if code == 0:  # box
                    q0 = abs(l0) - prm[cell, k, 0]
                    q1 = abs(l1) - prm[cell, k, 1]
                    q2 = abs(l2) - prm[cell, k, 2]
                    o0, o1, o2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
                    s = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2) + min(max(max(q0, q1), q2), 0.0)
                elif code == 1:  # cylinder
                    a = math.hypot(l0, l1) - prm[cell, k, 0]
                    b = abs(l2) - prm[cell, k, 1]
                    s = math.hypot(max(a, 0.0), max(b, 0.0)) + min(max(a, b), 0.0)
                else:  # torus
                    a = math.hypot(l0, l1) - prm[cell, k, 0]
                    s = math.hypot(a, l2) - prm[cell, k, 1]
            if s < best:
                best = s
        out[i] = best
