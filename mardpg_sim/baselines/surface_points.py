"""Nearest surface points of the world's obstacle primitives (vectorised numpy).

``world.obstacles`` entries are dicts with ``shape`` in {box, cylinder, sphere, torus},
``position`` (centre), ``orientation`` (quaternion x, y, z, w) and the shape's dimensions
(``half_extents``; ``radius`` + ``height`` with the axis on local z; ``radius``;
``major_radius`` + ``minor_radius`` with the axis on local z). The floor and ceiling are the
planes ``z = bounds_m[0][2]`` and ``z = bounds_m[1][2]``; leaving the world box
through its sides also ends a flight, so the four side planes count as surfaces too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import quat_xyzw_to_matrix


@dataclass
class _Group:
    centre: np.ndarray  # (k, 3)
    rot: np.ndarray  # (k, 3, 3)
    dims: np.ndarray  # (k, d)


class SurfacePoints:
    """The obstacles (and world box faces) of one world, grouped by shape for nearest-point
    queries."""

    SHAPES = ("box", "cylinder", "sphere", "torus")

    def __init__(self, obstacles: list[dict], bounds_m=None) -> None:
        groups: dict[str, list] = {s: [] for s in self.SHAPES}
        for i, ob in enumerate(obstacles):
            shape = ob.get("shape")
            if shape not in groups:
                raise ValueError(
                    f"obstacle {i} has unknown shape {shape!r} (expected {self.SHAPES})"
                )
            if shape == "box":
                dims = list(ob["half_extents"])
            elif shape == "cylinder":
                dims = [ob["radius"], 0.5 * ob["height"]]
            elif shape == "sphere":
                dims = [ob["radius"]]
            else:
                dims = [ob["major_radius"], ob["minor_radius"]]
            groups[shape].append((ob["position"], ob.get("orientation", (0, 0, 0, 1)), dims))
        self.groups: dict[str, _Group] = {}
        for s, items in groups.items():
            if items:
                c, q, d = zip(*items, strict=True)
                self.groups[s] = _Group(
                    np.asarray(c, dtype=np.float64),
                    quat_xyzw_to_matrix(np.asarray(q, dtype=np.float64).reshape(-1, 4)),
                    np.asarray(d, dtype=np.float64),
                )
        self.n_obstacles = len(obstacles)
        self.bounds_m = None
        if bounds_m is not None:
            self.bounds_m = (
                np.asarray(bounds_m[0], dtype=np.float64),
                np.asarray(bounds_m[1], dtype=np.float64),
            )

    def nearest_points(
        self, p_m: np.ndarray, include_bounds: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest surface point of every obstacle to each query point.

        p_m (m, 3) -> (points (m, K, 3), distances (m, K)) with K = obstacles (+ the six faces
        of the world box when known and ``include_bounds``). A query point inside an obstacle gets
        the
        nearest point on its surface and distance 0.
        """
        p = np.asarray(p_m, dtype=np.float64).reshape(-1, 3)
        pts = []
        for shape, g in self.groups.items():
            local = np.einsum("kji,mkj->mki", g.rot, p[:, None, :] - g.centre[None])  # R^T (p - c)
            q = getattr(self, f"_near_{shape}")(local, g.dims)
            pts.append(np.einsum("kij,mkj->mki", g.rot, q) + g.centre[None])
        if include_bounds and self.bounds_m is not None:
            for lim in self.bounds_m:
                for axis in range(3):
                    face = p.copy()
                    face[:, axis] = lim[axis]
                    pts.append(face[:, None])
        if not pts:
            return np.zeros((p.shape[0], 0, 3)), np.zeros((p.shape[0], 0))
        allp = np.concatenate(pts, axis=1)
        return allp, np.linalg.norm(allp - p[:, None, :], axis=-1)

    @staticmethod
    def _near_box(local: np.ndarray, dims: np.ndarray) -> np.ndarray:
        h = dims[None]  # (1, k, 3)
        q = np.clip(local, -h, h)
        inside = np.all(np.abs(local) <= h, axis=-1)
        if inside.any():
            gap = h - np.abs(local)  # distance to each face pair
            ax = np.argmin(gap, axis=-1)
            mi, ki = np.nonzero(inside)
            a = ax[mi, ki]
            sgn = np.where(local[mi, ki, a] >= 0, 1.0, -1.0)
            q[mi, ki, a] = sgn * h[0, ki, a]
        return q

    @staticmethod
    def _near_cylinder(local: np.ndarray, dims: np.ndarray) -> np.ndarray:
        r = dims[None, :, 0]
        hh = dims[None, :, 1]
        rho = np.hypot(local[..., 0], local[..., 1])
        safe = np.where(rho > 1e-12, rho, 1.0)
        ux = np.where(rho > 1e-12, local[..., 0] / safe, 1.0)
        uy = np.where(rho > 1e-12, local[..., 1] / safe, 0.0)
        rq = np.minimum(rho, r)
        zq = np.clip(local[..., 2], -hh, hh)
        inside = (rho <= r) & (np.abs(local[..., 2]) <= hh)
        to_side = (r - rho) <= (hh - np.abs(local[..., 2]))
        rq = np.where(inside & to_side, r, rq)
        zq = np.where(inside & ~to_side, np.where(local[..., 2] >= 0, hh, -hh), zq)
        return np.stack([rq * ux, rq * uy, zq], axis=-1)

    @staticmethod
    def _near_sphere(local: np.ndarray, dims: np.ndarray) -> np.ndarray:
        r = dims[None, :, 0:1]
        n = np.linalg.norm(local, axis=-1, keepdims=True)
        u = np.where(n > 1e-12, local / np.where(n > 1e-12, n, 1.0), np.array([1.0, 0.0, 0.0]))
        return r * u

    @staticmethod
    def _near_torus(local: np.ndarray, dims: np.ndarray) -> np.ndarray:
        big = dims[None, :, 0]
        small = dims[None, :, 1:2]
        rho = np.hypot(local[..., 0], local[..., 1])
        safe = np.where(rho > 1e-12, rho, 1.0)
        ux = np.where(rho > 1e-12, local[..., 0] / safe, 1.0)
        uy = np.where(rho > 1e-12, local[..., 1] / safe, 0.0)
        ring = np.stack([big * ux, big * uy, np.zeros_like(big * ux)], axis=-1)  # tube centre line
        d = local - ring
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        u = np.where(n > 1e-12, d / np.where(n > 1e-12, n, 1.0), np.array([0.0, 0.0, 1.0]))
        return ring + small * u
