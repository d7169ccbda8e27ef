"""Exact ray–torus intersection: a compiled per-ray kernel, and its vectorised numpy reference.

Bullet has no torus primitive, and a triangle mesh with its vertices on the surface lies
inside the true torus (and outside it in the saddle region near the hole), so rays would
see a different shape from the one collisions are judged on (the analytic signed distance
of :mod:`mardpg_sim.geometry`). :class:`TorusSet` casts rays against the analytic tori.

Per ray, the nearest hit is found in four stages, each on fewer pairs:

1. rays come in groups from one origin (a UAV's rangefinders): tori whose bounding sphere
   misses the ball of radius ``t1`` around the origin are dropped for the whole group;
2. per (ray, torus) pair: the segment must pass within the bounding sphere;
3. in the torus frame (axis = local z): the segment is clipped to the slab ``|z| ≤ r`` and
   the cylinder ``ρ ≤ R + r``, giving a bracket [ta, tb]; a bracket that lies wholly in the
   hole (``ρ < R − r`` at both ends; ρ² is convex along a line) is dropped. The shell left
   is 4/π of the torus volume, so the survivors are rays that nearly hit;
4. the quartic ``f(t) = (|p|² + R² − r²)² − 4R²(px² + py²)`` (negative exactly inside the
   torus, since R > r) is split at its critical points (the roots of the cubic f′, in
   closed form) into pieces on which it is monotone; the first piece whose end has
   f ≤ 0 brackets the first root, refined by safeguarded Newton steps to 1e-5 m.

Splitting at the critical points is what makes grazing rays safe: a ray that dips into the
torus by any depth has f ≤ 0 at the critical point inside the dip, so it is found, however
close to tangent; a ray starting inside a torus reads a hit at its start.
"""

from __future__ import annotations

import numpy as np

from .geometry import quat_xyzw_to_matrix

NEWTON_TOL_M = 1e-5
NEWTON_MAX_ITER = 60


class TorusSet:
    """Tori (obstacle dicts with ``major_radius`` R > ``minor_radius`` r) as arrays for ray
    casts."""

    def __init__(self, tori: list[dict]):
        self.n = len(tori)
        self.c = np.array([o["position"] for o in tori], dtype=np.float64).reshape(-1, 3)
        self.rot = np.ascontiguousarray(
            quat_xyzw_to_matrix(
                np.array([o["orientation"] for o in tori], dtype=np.float64).reshape(-1, 4)
            ).reshape(-1, 3, 3)
        )
        self.major = np.array([o["major_radius"] for o in tori], dtype=np.float64)
        self.minor = np.array([o["minor_radius"] for o in tori], dtype=np.float64)
        if np.any(self.minor <= 0) or np.any(self.major <= self.minor):
            raise ValueError("every torus needs major_radius > minor_radius > 0")
        self.bound = self.major + self.minor
        self._c2 = (self.c * self.c).sum(axis=1)
        if self.n:  # numba: compiled, or loaded from its cache, with the first world of tori
            from ._torus_kernel import first_hit

            self._kernel = first_hit

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """(G, k) distance t ∈ [t0, t1] along each unit ray ``origins[g] + t·dirs[g, j]`` to the
        first torus surface (t0 where ``origins[g] + t0·dirs[g, j]`` is inside a torus), ``inf``
        where none. origins (G, 3): one per group of k rays (a UAV's rangefinders), dirs (G, k, 3).

        Compiled (:mod:`mardpg_sim._torus_kernel`); :meth:`first_hit_numpy` is the vectorised
        reference it is tested against.
        """
        o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.ascontiguousarray(dirs, dtype=np.float64).reshape(o.shape[0], -1, 3)
        if self.n == 0 or d.shape[0] == 0 or d.shape[1] == 0:
            return np.full(d.shape[:2], np.inf)
        return self._kernel(
            o, d, self.c, self.rot, self.major, self.minor, self.bound,
            float(t0), float(t1), NEWTON_TOL_M, 3 + NEWTON_MAX_ITER,
        )  # fmt: skip

    def first_hit_numpy(
        self, origins: np.ndarray, dirs: np.ndarray, t0: float, t1: float
    ) -> np.ndarray:
        """:meth:`first_hit` in vectorised numpy over all (ray, torus) pairs (the reference)."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(dirs, dtype=np.float64).reshape(o.shape[0], -1, 3)
        G, k = d.shape[:2]
        out = np.full((G, k), np.inf)
        if self.n == 0 or G == 0 or k == 0:
            return out
        # stage 1: (group, torus) pairs whose bounding spheres meet the group's ball of radius t1
        reach = t1 + self.bound
        d2 = (o * o).sum(axis=1)[:, None] - 2.0 * (o @ self.c.T)
        gi, ki = np.nonzero(d2 <= (reach * reach - self._c2)[None, :])
        if gi.size == 0:
            return out
        v = self.c[ki] - o[gi]  # (Q, 3)
        # stage 2: (ray, torus) pairs whose segment [t0, t1] passes the bounding sphere
        dq = d[gi]  # (Q, k, 3)
        proj = np.matmul(dq, v[:, :, None])[:, :, 0]  # (Q, k)
        s = np.minimum(np.maximum(proj, t0), t1)  # np.clip's values, fewer calls
        vv = np.einsum("qi,qi->q", v, v)
        q, j = np.nonzero(vv[:, None] + s * (s - 2.0 * proj) <= (self.bound[ki] ** 2)[:, None])
        if q.size == 0:
            return out
        # stage 3: torus frame, slab and cylinder bracket, hole cull
        rot = self.rot[ki]  # (Q, 3, 3) world-from-local
        ol = -np.matmul(v[:, None, :], rot)[:, 0, :][q]  # (P, 3)
        dl = np.matmul(dq[q, j][:, None, :], rot[q])[:, 0, :]
        tor = ki[q]
        R, r = self.major[tor], self.minor[tor]
        ta, tb, keep = _shell_bracket(ol, dl, R, r, t0, t1)
        if not keep.any():
            return out
        ray = (gi[q] * k + j)[keep]
        t = _first_root(ol[keep], dl[keep], R[keep], r[keep], ta[keep], tb[keep])
        hit = np.isfinite(t)
        np.minimum.at(out.reshape(-1), ray[hit], t[hit])
        return out

    def first_hit_rays(self, start: np.ndarray, dirs: np.ndarray, length: float) -> np.ndarray:
        """(m,) distance along each unit ray from its own ``start`` (see :meth:`first_hit`)."""
        start = np.asarray(start, dtype=np.float64).reshape(-1, 3)
        return self.first_hit(start, np.asarray(dirs).reshape(-1, 1, 3), 0.0, length)[:, 0]


def _shell_bracket(o, d, R, r, t0, t1):
    """[ta, tb] ⊂ [t0, t1] of each ray inside slab |z| ≤ r and cylinder ρ ≤ R + r; keep =
    non-empty and not wholly inside the hole ρ < R − r."""
    ta = np.full(o.shape[0], float(t0))
    tb = np.full(o.shape[0], float(t1))
    with np.errstate(divide="ignore", invalid="ignore"):
        # slab
        dz = d[:, 2]
        flat = np.abs(dz) < 1e-12
        z1 = (-r - o[:, 2]) / dz
        z2 = (r - o[:, 2]) / dz
        ta = np.where(flat, ta, np.maximum(ta, np.minimum(z1, z2)))
        tb = np.where(flat, tb, np.minimum(tb, np.maximum(z1, z2)))
        keep = ~flat | (np.abs(o[:, 2]) <= r)
        # outer cylinder
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        rho2_0 = o[:, 0] ** 2 + o[:, 1] ** 2
        c = rho2_0 - (R + r) ** 2
        vertical = a < 1e-12
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        ta = np.where(vertical, ta, np.maximum(ta, (-b - sq) / a))
        tb = np.where(vertical, tb, np.minimum(tb, (-b + sq) / a))
        keep &= np.where(vertical, c <= 0.0, disc >= 0.0)
    keep &= ta <= tb
    # hole: ρ²(t) = ρ²(0) + 2bt + at², convex, so its maximum on [ta, tb] is at an end
    hole2 = (R - r) ** 2
    in_a = rho2_0 + ta * (2 * b + a * ta) < hole2
    in_b = rho2_0 + tb * (2 * b + a * tb) < hole2
    keep &= ~(in_a & in_b)
    return ta, tb, keep


def _horner(coef, s):
    """Monic quartic s⁴ + a3 s³ + a2 s² + a1 s + a0 and its derivative; coef (.., 4) = a3..a0."""
    a3, a2, a1, a0 = (coef[..., k] for k in range(4))
    f = (((s + a3) * s + a2) * s + a1) * s + a0
    df = ((4 * s + 3 * a3) * s + 2 * a2) * s + a1
    return f, df


def _first_root(o, d, R, r, ta, tb):
    """Smallest t in [ta, tb] with f(t) = 0 (f ≤ 0 at ta gives ta); inf where f > 0 throughout."""
    # centre the parameter on the bracket: t = tm + s, s ∈ [-h, h] (well-scaled coefficients)
    tm = 0.5 * (ta + tb)
    h = 0.5 * (tb - ta)
    p = o + tm[:, None] * d
    b = np.einsum("pi,pi->p", p, d)
    k = np.einsum("pi,pi->p", p, p) + R * R - r * r
    e = d[:, 0] ** 2 + d[:, 1] ** 2
    g = p[:, 0] * d[:, 0] + p[:, 1] * d[:, 1]
    w = p[:, 0] ** 2 + p[:, 1] ** 2
    R2 = 4 * R * R
    coef = np.stack([4 * b, 4 * b * b + 2 * k - R2 * e, 4 * b * k - 2 * R2 * g, k * k - R2 * w], -1)
    crit = _cubic_real_roots(3 * b, coef[:, 1] / 2, coef[:, 2] / 4)  # roots of f'/4
    crit = np.where(np.isfinite(crit), crit, h[:, None])
    hc = h[:, None]
    knots = np.concatenate([-hc, np.minimum(np.maximum(crit, -hc), hc), hc], 1)
    knots.sort(axis=1)
    fk, _ = _horner(coef[:, None, :], knots)
    neg = fk <= 0.0
    has = neg.any(axis=1)
    s_out = np.full(o.shape[0], np.inf)
    if not has.any():
        return s_out
    j = np.argmax(neg, axis=1)
    at_start = has & (j == 0)
    s_out[at_start] = -h[at_start]
    idx = np.flatnonzero(has & (j > 0))
    if idx.size:
        jj = j[idx]
        lo = knots[idx, jj - 1]
        hi = knots[idx, jj]
        s_out[idx] = _bracketed_newton(coef[idx], lo, hi, fk[idx, jj - 1], fk[idx, jj])
    return tm + s_out


def _cubic_real_roots(B, C, D):
    """(n, 3) real roots of s³ + B s² + C s + D (one real root: repeated three times)."""
    p = C - B * B / 3.0
    q = 2.0 * B**3 / 27.0 - B * C / 3.0 + D
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    with np.errstate(invalid="ignore", divide="ignore"):
        # one real root (disc >= 0): Cardano, the stable form
        sq = np.sqrt(np.maximum(disc, 0.0))
        u = np.cbrt(-q / 2.0 - np.where(q >= 0, sq, -sq))
        one = u - np.where(u != 0.0, p / (3.0 * u), 0.0)
        # three real roots (disc < 0, so p < 0): trigonometric form
        mm = 2.0 * np.sqrt(np.maximum(-p / 3.0, 0.0))
        arg = np.minimum(np.maximum(np.where(mm > 0, 3.0 * q / (p * mm), 0.0), -1.0), 1.0)
        th = np.arccos(arg) / 3.0
        three = mm[:, None] * np.cos(th[:, None] - 2.0 * np.pi / 3.0 * np.arange(3))
    y = np.where((disc >= 0)[:, None], one[:, None], three)
    return y - B[:, None] / 3.0


def _bracketed_newton(coef, lo, hi, flo, fhi):
    """Root of the quartic on [lo, hi] with f(lo) > 0 ≥ f(hi) and f monotone there: Newton
    steps from the secant point, each kept in the shrinking bracket (bisection where a step
    leaves it); three steps on all, then more only on those not yet converged."""
    a = [np.ascontiguousarray(coef[:, i]) for i in range(4)]
    a += [3.0 * a[0], 2.0 * a[1]]  # the derivative's coefficients, once
    s = lo + flo * (hi - lo) / (flo - fhi)  # flo - fhi > 0
    s, lo, hi, conv = _newton_steps(a, s, lo, hi, 3)
    left = np.flatnonzero(~conv)
    if left.size:
        s[left] = _newton_steps(
            [x[left] for x in a], s[left], lo[left], hi[left], NEWTON_MAX_ITER, stop=True
        )[0]
    return s


def _newton_steps(a, s, lo, hi, n, stop=False):
    a3, a2, a1, a0, b3, b2 = a  # b3 = 3·a3, b2 = 2·a2
    conv = np.zeros(s.shape, dtype=bool)
    for _ in range(n):
        f = (((s + a3) * s + a2) * s + a1) * s + a0
        df = ((4.0 * s + b3) * s + b2) * s + a1
        pos = f > 0.0
        lo = np.where(pos, s, lo)
        hi = np.where(pos, hi, s)
        nxt = s - f / np.where(df == 0.0, -np.inf, df)  # df = 0: no step, then bisect
        nxt = np.where((nxt >= lo) & (nxt <= hi), nxt, 0.5 * (lo + hi))
        stay = f == 0.0
        stay |= conv  # converged ones stay put
        nxt = np.where(stay, s, nxt)
        conv |= (np.abs(nxt - s) < NEWTON_TOL_M) | (hi - lo < NEWTON_TOL_M)
        s = nxt
        if stop and conv.all():
            break
    return s, lo, hi, conv
