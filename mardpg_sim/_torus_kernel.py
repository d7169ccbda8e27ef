"""Compiled ray–torus casts (numba): :meth:`mardpg_sim.torus.TorusSet.first_hit`, one ray at a
time.

The same four stages and the same arithmetic as the vectorised numpy reference
(:meth:`mardpg_sim.torus.TorusSet.first_hit_numpy`), written per (ray, torus) pair so that a
step costs what its rays cost rather than ~150 numpy calls. The signatures are given, so the
machine code is compiled (or loaded from numba's cache) when the module is imported (by the
first ``TorusSet`` with tori), never inside a timed step. Results agree with the reference to
the Newton tolerance (both converge on the same root; the last bits may differ).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TWO_PI_3 = 2.0 * math.pi / 3.0


@njit(cache=True, inline="always")
def _quartic(s, a3, a2, a1, a0):
    return (((s + a3) * s + a2) * s + a1) * s + a0


@njit("f8(f8, f8, f8, f8, f8, f8, f8, f8, f8, f8, f8, i8)", cache=True)
def _first_root(ox, oy, oz, dx, dy, dz, R, r, ta, tb, tol, max_iter):
    """Smallest t in [ta, tb] with f(t) = 0 (ta if f(ta) <= 0), inf if f > 0 throughout."""
    tm = 0.5 * (ta + tb)
    h = 0.5 * (tb - ta)
    px, py, pz = ox + tm * dx, oy + tm * dy, oz + tm * dz
    b = px * dx + py * dy + pz * dz
    k = px * px + py * py + pz * pz + R * R - r * r
    e = dx * dx + dy * dy
    g = px * dx + py * dy
    w = px * px + py * py
    R2 = 4 * R * R
    a3 = 4 * b
    a2 = 4 * b * b + 2 * k - R2 * e
    a1 = 4 * b * k - 2 * R2 * g
    a0 = k * k - R2 * w
    # critical points: real roots of f'/4 = s^3 + B s^2 + C s + D
    B, C, D = 3 * b, a2 / 2, a1 / 4
    p = C - B * B / 3.0
    q = 2.0 * B**3 / 27.0 - B * C / 3.0 + D
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    knots = np.empty(5)
    knots[0] = -h
    knots[4] = h
    if disc >= 0.0:  # one real root (Cardano, the stable form)
        sq = math.sqrt(disc)
        u = np.cbrt(-q / 2.0 - (sq if q >= 0 else -sq))
        one = u - (p / (3.0 * u) if u != 0.0 else 0.0)
        y0 = y1 = y2 = one
    else:  # three real roots (p < 0): trigonometric form
        mm = 2.0 * math.sqrt(max(-p / 3.0, 0.0))
        arg = 3.0 * q / (p * mm) if mm > 0 else 0.0
        th = math.acos(min(max(arg, -1.0), 1.0)) / 3.0
        y0 = mm * math.cos(th)
        y1 = mm * math.cos(th - _TWO_PI_3)
        y2 = mm * math.cos(th - 2.0 * _TWO_PI_3)
    shift = B / 3.0
    for i, y in enumerate((y0, y1, y2)):
        c = y - shift
        if not math.isfinite(c):
            c = h
        knots[i + 1] = min(max(c, -h), h)
    knots.sort()
    f_prev = _quartic(knots[0], a3, a2, a1, a0)
    if f_prev <= 0.0:
        return tm - h
    for j in range(1, 5):
        f_j = _quartic(knots[j], a3, a2, a1, a0)
        if f_j <= 0.0:
            lo, hi, flo = knots[j - 1], knots[j], f_prev
            # Newton from the secant point, kept in the shrinking bracket (bisect if it leaves)
            s = lo + flo * (hi - lo) / (flo - f_j)
            b3, b2 = 3.0 * a3, 2.0 * a2
            for _ in range(max_iter):
                f = _quartic(s, a3, a2, a1, a0)
                if f == 0.0:
                    break
                df = ((4.0 * s + b3) * s + b2) * s + a1
                if f > 0.0:
                    lo = s
                else:
                    hi = s
                nxt = s - f / df if df != 0.0 else 0.5 * (lo + hi)
                if not (lo <= nxt <= hi):
                    nxt = 0.5 * (lo + hi)
                done = abs(nxt - s) < tol or hi - lo < tol
                s = nxt
                if done:
                    break
            return tm + s
        f_prev = f_j
    return math.inf


@njit(
    "f8[:, ::1](f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, :, ::1], f8[::1], f8[::1], f8[::1],"
    " f8, f8, f8, i8)",
    cache=True,
)
def first_hit(o, d, c, rot, major, minor, bound, t0, t1, tol, max_iter):
    """(G, k) first hit of each ray ``o[g] + t d[g, j]``, t in [t0, t1], over all tori; inf if
    none. o (G, 3), d (G, k, 3); tori: centres c (n, 3), world-from-local rot (n, 3, 3), radii,
    bounding radii."""
    G, k = d.shape[0], d.shape[1]
    out = np.full((G, k), math.inf)
    for gi in range(G):
        for ti in range(c.shape[0]):
            vx, vy, vz = c[ti, 0] - o[gi, 0], c[ti, 1] - o[gi, 1], c[ti, 2] - o[gi, 2]
            vv = vx * vx + vy * vy + vz * vz
            reach = t1 + bound[ti]
            if vv > reach * reach:  # stage 1: the torus is out of every ray's reach
                continue
            bnd2 = bound[ti] * bound[ti]
            R, r = major[ti], minor[ti]
            M = rot[ti]
            # the origin in the torus frame: -(v @ rot)
            olx = -(vx * M[0, 0] + vy * M[1, 0] + vz * M[2, 0])
            oly = -(vx * M[0, 1] + vy * M[1, 1] + vz * M[2, 1])
            olz = -(vx * M[0, 2] + vy * M[1, 2] + vz * M[2, 2])
            rho2_0 = olx * olx + oly * oly
            hole2 = (R - r) ** 2
            for j in range(k):
                wx, wy, wz = d[gi, j, 0], d[gi, j, 1], d[gi, j, 2]
                # stage 2: the segment [t0, t1] passes the bounding sphere
                proj = wx * vx + wy * vy + wz * vz
                s = min(max(proj, t0), t1)
                if vv + s * (s - 2.0 * proj) > bnd2:
                    continue
                # stage 3: slab |z| <= r and cylinder rho <= R + r bracket, hole cull
                dlx = wx * M[0, 0] + wy * M[1, 0] + wz * M[2, 0]
                dly = wx * M[0, 1] + wy * M[1, 1] + wz * M[2, 1]
                dlz = wx * M[0, 2] + wy * M[1, 2] + wz * M[2, 2]
                ta, tb = t0, t1
                if abs(dlz) < 1e-12:
                    if abs(olz) > r:
                        continue
                else:
                    z1 = (-r - olz) / dlz
                    z2 = (r - olz) / dlz
                    ta = max(ta, min(z1, z2))
                    tb = min(tb, max(z1, z2))
                a = dlx * dlx + dly * dly
                bb = olx * dlx + oly * dly
                cc = rho2_0 - (R + r) ** 2
                if a < 1e-12:
                    if cc > 0.0:
                        continue
                else:
                    disc = bb * bb - a * cc
                    if disc < 0.0:
                        continue
                    sq = math.sqrt(disc)
                    ta = max(ta, (-bb - sq) / a)
                    tb = min(tb, (-bb + sq) / a)
                if not ta <= tb:
                    continue
                if (
                    rho2_0 + ta * (2 * bb + a * ta) < hole2
                    and rho2_0 + tb * (2 * bb + a * tb) < hole2
                ):
                    continue
                t = _first_root(olx, oly, olz, dlx, dly, dlz, R, r, ta, tb, tol, max_iter)
                if t < out[gi, j]:
                    out[gi, j] = t
    return out
