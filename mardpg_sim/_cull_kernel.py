"""Compiled ray cull (numba): which rays of a step may meet a Bullet obstacle.

Bullet's ray test reaches a body only through its bounding box, so a ray whose segment misses
every obstacle's box, grown by a margin, reads no hit from Bullet and need not be sent. The
test is conservative (a slab test in float64 against boxes grown by ``RAY_CULL_MARGIN_M``), so
the ranges are exactly those of the full Bullet call (``tests/test_sim_pinned.py``,
``tests/test_sim_world.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(
    "i8(f8[:, ::1], f8[:, ::1], f8[:, ::1], b1[::1], f8[:, ::1], f8[:, ::1], f8, b1[::1])",
    cache=True,
)
def rays_near_boxes(pos, start, end, uav_need, lo, hi, reach, need):
    """Mark ``need`` (k·r,) for the rays (``start``/``end`` (k·r, 3), r per UAV in the order of
    ``pos`` (k, 3)) whose segment meets a box ``lo``..``hi`` (m, 3), and every ray of a UAV
    with ``uav_need`` (k,). Boxes farther than ``reach`` from a UAV's centre (per axis) are not
    tested against its rays. Returns the number of rays marked."""
    k = pos.shape[0]
    if k == 0:
        return 0
    r = start.shape[0] // k
    m = lo.shape[0]
    cand = np.empty(m, dtype=np.int64)
    count = 0
    for i in range(k):
        base = i * r
        if uav_need[i]:
            for j in range(r):
                need[base + j] = True
            count += r
            continue
        # the boxes within reach of this UAV (its rays are no longer than reach)
        nc = 0
        px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
        for b in range(m):
            if (
                lo[b, 0] - reach <= px <= hi[b, 0] + reach
                and lo[b, 1] - reach <= py <= hi[b, 1] + reach
                and lo[b, 2] - reach <= pz <= hi[b, 2] + reach
            ):
                cand[nc] = b
                nc += 1
        for j in range(r):
            q = base + j
            hit = False
            for c in range(nc):
                b = cand[c]
                t0, t1 = 0.0, 1.0
                for a in range(3):
                    s = start[q, a]
                    d = end[q, a] - s
                    if d == 0.0:
                        if s < lo[b, a] or s > hi[b, a]:
                            t0, t1 = 1.0, 0.0
                            break
                    else:
                        u = (lo[b, a] - s) / d
                        v = (hi[b, a] - s) / d
                        if u > v:
                            u, v = v, u
                        if u > t0:
                            t0 = u
                        if v < t1:
                            t1 = v
                        if t0 > t1:
                            break
                if t0 <= t1:
                    hit = True
                    break
            need[q] = hit
            if hit:
                count += 1
    return count
