"""Analytic signed distances for the obstacle primitives, vectorised over points and obstacles.

numpy, and one compiled kernel for the step's grid lookup (:mod:`mardpg_sim._sdf_kernel`).
Used for clearance (reward d_min, collisions) and for measuring the occupied volume fraction
(density) of generated worlds. Obstacles are the JSON-serialisable dicts of ``World.obstacles``:

- box:      ``half_extents`` [hx, hy, hz]
- cylinder: ``radius``, ``height`` (axis = local z, centred on ``position``)
- sphere:   ``radius``
- torus:    ``major_radius``, ``minor_radius`` (axis = local z)

``orientation`` is a quaternion (x, y, z, w) from local to world.
"""

from __future__ import annotations

import functools

import numpy as np

SHAPES = ("box", "cylinder", "sphere", "torus")


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices world-from-local."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    if q.ndim == 1:  # one quaternion: the same arithmetic on scalars, without the stacking
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def _box(local: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(local) - half
    out = np.maximum(q, 0.0)
    outside = np.sqrt(np.add.reduce(out * out, axis=-1))  # np.linalg.norm's arithmetic
    return outside + np.minimum(np.maximum.reduce(q, axis=-1), 0.0)


def _cylinder(local: np.ndarray, radius: np.ndarray, half_h: np.ndarray) -> np.ndarray:
    a = np.hypot(local[..., 0], local[..., 1]) - radius
    b = np.abs(local[..., 2]) - half_h
    outside = np.hypot(np.maximum(a, 0.0), np.maximum(b, 0.0))
    return outside + np.minimum(np.maximum(a, b), 0.0)


def _torus(local: np.ndarray, major: np.ndarray, minor: np.ndarray) -> np.ndarray:
    a = np.hypot(local[..., 0], local[..., 1]) - major
    return np.hypot(a, local[..., 2]) - minor


GRID_CELL_M = 4.0
"""Cell size of the horizontal grid that lists the obstacles near each cell."""
_FAR = 1e9


class ObstacleSet:
    """Obstacles grouped by shape into arrays, for fast batched signed distances.

    Each group's arrays carry one extra sentinel row (an obstacle a billion metres away),
    so padded candidate tables can point at it.
    """

    def __init__(self, obstacles: list[dict]):
        self.groups: dict[str, dict[str, np.ndarray]] = {}
        self._grids: dict[float, tuple] = {}
        self._kernel_calls: dict[float, list] = {}
        for shape in SHAPES:
            obs = [o for o in obstacles if o["shape"] == shape]
            if not obs:
                continue
            g = {
                "c": np.array([o["position"] for o in obs] + [[_FAR] * 3], dtype=np.float64),
                "R": quat_xyzw_to_matrix(
                    np.array([o["orientation"] for o in obs] + [[0, 0, 0, 1]])
                ),
            }
            if shape == "box":
                g["half"] = np.array(
                    [o["half_extents"] for o in obs] + [[1.0] * 3], dtype=np.float64
                )
            elif shape == "cylinder":
                g["r"] = np.array([o["radius"] for o in obs] + [1.0], dtype=np.float64)
                g["hh"] = np.array([o["height"] for o in obs] + [2.0], dtype=np.float64) / 2
            elif shape == "sphere":
                g["r"] = np.array([o["radius"] for o in obs] + [1.0], dtype=np.float64)
            else:
                g["R0"] = np.array([o["major_radius"] for o in obs] + [1.0], dtype=np.float64)
                g["r"] = np.array([o["minor_radius"] for o in obs] + [0.5], dtype=np.float64)
            lo_hi = [obstacle_aabb(o) for o in obs]
            g["lo"] = np.array([a for a, _ in lo_hi])
            g["hi"] = np.array([b for _, b in lo_hi])
            g["K"] = len(obs)
            self.groups[shape] = g
        self.n = len(obstacles)

    def _grid(self, cutoff: float):
        """Horizontal grid: per cell, the obstacles whose bounds lie within ``cutoff`` of it."""
        if cutoff in self._grids:
            return self._grids[cutoff]
        lo = np.min([g["lo"][:, :2].min(axis=0) for g in self.groups.values()], axis=0) - cutoff
        hi = np.max([g["hi"][:, :2].max(axis=0) for g in self.groups.values()], axis=0) + cutoff
        shape_n = np.maximum(np.ceil((hi - lo) / GRID_CELL_M).astype(int), 1)
        nx, ny = int(shape_n[0]), int(shape_n[1])
        tables = {}
        for shape, g in self.groups.items():
            i0 = np.clip(
                ((g["lo"][:, :2] - cutoff - lo) // GRID_CELL_M).astype(int), 0, shape_n - 1
            )
            i1 = np.clip(
                ((g["hi"][:, :2] + cutoff - lo) // GRID_CELL_M).astype(int), 0, shape_n - 1
            )
            # every (cell, obstacle) pair of each obstacle's cell rectangle, obstacles ascending
            cx = i1[:, 0] - i0[:, 0] + 1
            cy = i1[:, 1] - i0[:, 1] + 1
            cnt = cx * cy
            k_of = np.repeat(np.arange(g["K"]), cnt)
            local = np.arange(k_of.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            cell = (i0[k_of, 0] + local // cy[k_of]) * ny + i0[k_of, 1] + local % cy[k_of]
            order = np.argsort(cell, kind="stable")  # by cell, obstacles ascending within one
            cell, k_of = cell[order], k_of[order]
            per_cell = np.bincount(cell, minlength=nx * ny)
            width = max(1, int(per_cell.max(initial=0)))
            table = np.full((nx * ny + 1, width), g["K"], dtype=np.int64)  # last row: no cell
            table[cell, np.arange(cell.size) - (np.cumsum(per_cell) - per_cell)[cell]] = k_of
            tables[shape] = table
        self._grids[cutoff] = (lo, nx, ny, tables)
        return self._grids[cutoff]

    def sdf(self, points: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
        """(m, 3) points -> (m,) signed distance to the nearest obstacle.

        With a finite ``cutoff`` only the obstacles listed for the point's cell of a static
        horizontal grid (those within ``cutoff`` of the cell) are evaluated exactly; a point
        with none reads ``cutoff`` (a lower bound of its true distance). The result is exact
        wherever it is < cutoff.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not self.groups:
            return np.full(p.shape[0], cutoff)
        if not np.isfinite(cutoff):
            best = np.full(p.shape[0], np.inf)
            for shape, g in self.groups.items():
                k = np.arange(g["K"])
                d = p[:, None, :] - g["c"][None, : g["K"], :]  # (m, K, 3)
                np.minimum(best, self._exact(shape, g, d, k[None, :]).min(axis=1), out=best)
            return best
        calls = self._kernel_calls.get(cutoff)
        if calls is None:
            calls = self._kernel_calls_for(cutoff)
        out = np.full(p.shape[0], float(cutoff))
        if not p.flags.c_contiguous:
            p = p.copy()
        for kernel, args in calls:  # one compiled call per shape group
            kernel(p, *args, out)
        return out

    def _kernel_calls_for(self, cutoff: float) -> list:
        """The compiled kernel and its arguments per shape group, for :meth:`sdf` at ``cutoff``
        (numba is loaded here, with the world, not on import)."""
        from ._sdf_kernel import grid_sdf_min

        lo, cell_hi, stride, groups = self._padded_cells(cutoff)
        grid = (float(lo[0]), float(lo[1]), float(cell_hi[0]), float(cell_hi[1]), float(stride[0]))
        shapes = self._cell_groups(cutoff)  # the groups' shapes, in the groups' order
        calls = [
            (grid_sdf_min, grid + (GRID_CELL_M,) + _packed(shape, cg))
            for shape, (_exact, cg) in zip(shapes, groups)
        ]
        self._kernel_calls[cutoff] = calls
        return calls

    def sdf_numpy(self, points: np.ndarray, cutoff: float) -> np.ndarray:
        """:meth:`sdf` with a finite ``cutoff`` in vectorised numpy (the reference the compiled
        kernel, :mod:`mardpg_sim._sdf_kernel`, is tested against: bit-identical)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not self.groups:
            return np.full(p.shape[0], cutoff)
        lo, cell_hi, stride, groups = self._padded_cells(cutoff)
        # one ring of empty cells around the grid: a point outside clips onto one of them
        ij = np.minimum(np.maximum((p[:, :2] - lo) // GRID_CELL_M, -1.0), cell_hi)
        cell = (ij @ stride).astype(np.int64)
        best = None
        for exact, cg in groups:
            d = p[:, None, :] - cg["c"][cell]  # the per-cell tables are gathered already
            dk = exact(cg, d, cell).min(axis=1)
            best = np.minimum(dk, cutoff) if best is None else np.minimum(best, dk, out=best)
        return best

    def prepare(self, cutoff: float) -> None:
        """Build :meth:`sdf`'s grid for ``cutoff`` now (a world does it at construction, so its
        first step costs what the others do), and load the compiled kernel."""
        if self.groups and np.isfinite(cutoff):
            self._kernel_calls_for(cutoff)

    def _padded_cells(self, cutoff: float):
        """:meth:`_cell_groups` on the grid with one ring of empty cells around it: (lo, clip
        limit (nx, ny), weights of the padded cell index, [(exact SDF, gathered arrays)])."""
        key = ("padded", cutoff)
        if key not in self._grids:
            lo, nx, ny, _tables = self._grid(cutoff)
            # grid cell (i, j), i in [-1, nx], j in [-1, ny], is row (i + 1)·(ny + 2) + j + 1;
            # rows of cells outside the grid point at the tables' empty last row
            ny2 = ny + 2
            pad = np.full((nx + 2) * ny2, nx * ny, dtype=np.int64)
            ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
            pad[((ii + 1) * ny2 + jj + 1).ravel()] = (ii * ny + jj).ravel()
            pad = np.concatenate([pad[ny2 + 1 :], pad[: ny2 + 1]])  # index ij @ (ny2, 1)
            groups = [
                (
                    functools.partial(self._exact, shape),
                    {k: (a[pad] if isinstance(a, np.ndarray) else a) for k, a in cg.items()},
                )
                for shape, cg in self._cell_groups(cutoff).items()
            ]
            limit = np.array([float(nx), float(ny)])
            self._grids[key] = (lo, limit, np.array([float(ny2), 1.0]), groups)
        return self._grids[key]

    def _cell_groups(self, cutoff: float) -> dict[str, dict[str, np.ndarray]]:
        """Each group's arrays gathered through the grid's candidate table: (cells + 1, width, …),
        so a point's candidates are one gather by cell."""
        key = ("cells", cutoff)
        if key not in self._grids:
            tables = self._grid(cutoff)[3]
            self._grids[key] = {
                shape: {
                    name: (a[tables[shape]] if isinstance(a, np.ndarray) else a)
                    for name, a in g.items()
                    if name not in ("lo", "hi", "K")
                }
                for shape, g in self.groups.items()
            }
        return self._grids[key]

    @staticmethod
    def _exact(shape: str, g: dict, d: np.ndarray, k: np.ndarray) -> np.ndarray:
        if shape == "sphere":
            return np.linalg.norm(d, axis=-1) - g["r"][k]
        local = np.einsum("...j,...ji->...i", d, g["R"][k])
        if shape == "box":
            return _box(local, g["half"][k])
        if shape == "cylinder":
            return _cylinder(local, g["r"][k], g["hh"][k])
        return _torus(local, g["R0"][k], g["r"][k])


def _packed(shape: str, cg: dict) -> tuple:
    """A shape group's gathered arrays as the compiled kernel takes them: (code, centres,
    rotations, sizes (cells, w, 3))."""
    c = cg["c"]
    prm = np.zeros(c.shape[:2] + (3,))
    if shape == "box":
        prm[...] = cg["half"]
    elif shape == "cylinder":
        prm[..., 0], prm[..., 1] = cg["r"], cg["hh"]
    elif shape == "sphere":
        prm[..., 0] = cg["r"]
    else:
        prm[..., 0], prm[..., 1] = cg["R0"], cg["r"]
    from ._sdf_kernel import SHAPE_CODES

    return (
        SHAPE_CODES[shape],
        np.ascontiguousarray(c),
        np.ascontiguousarray(cg["R"]),
        np.ascontiguousarray(prm),
    )


def obstacle_sdf(obstacle: dict, points: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """Signed distance from (m, 3) points to one obstacle (``R``: its rotation matrix, if the
    caller has it)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = p - np.asarray(obstacle["position"], dtype=np.float64)
    shape = obstacle["shape"]
    if shape == "sphere":
        return np.linalg.norm(d, axis=-1) - obstacle["radius"]
    q = obstacle["orientation"]
    if q[3] == 1.0:
        local = d
    else:
        local = d @ (quat_xyzw_to_matrix(np.asarray(q)) if R is None else R)
    if shape == "box":
        return _box(local, np.asarray(obstacle["half_extents"]))
    if shape == "cylinder":
        return _cylinder(local, obstacle["radius"], obstacle["height"] / 2)
    if shape == "torus":
        return _torus(local, obstacle["major_radius"], obstacle["minor_radius"])
    raise ValueError(f"obstacle shape must be one of {SHAPES}, got {shape!r}")


def obstacle_aabb(obstacle: dict, R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Conservative axis-aligned bounds (lo, hi) of one obstacle (``R``: its rotation matrix, if
    the caller has it)."""
    c = np.asarray(obstacle["position"], dtype=np.float64)
    if R is None:
        R = quat_xyzw_to_matrix(np.asarray(obstacle["orientation"]))
    shape = obstacle["shape"]
    if shape == "box":
        ext = np.abs(R) @ np.asarray(obstacle["half_extents"], dtype=np.float64)
    elif shape == "cylinder":
        r, hh = obstacle["radius"], obstacle["height"] / 2
        ext = np.abs(R) @ np.array([r, r, hh])
    elif shape == "sphere":
        ext = np.full(3, obstacle["radius"])
    else:
        r = obstacle["major_radius"] + obstacle["minor_radius"]
        ext = np.abs(R) @ np.array([r, r, obstacle["minor_radius"]])
    return c - ext, c + ext
