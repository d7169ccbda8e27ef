"""Procedural multi-UAV worlds in PyBullet (paper Fig. 6, Section VI.A).

Each :class:`World` owns one PyBullet client (DIRECT) holding static collision
shapes: the scene's obstacles, a floor at z = 0 and a ceiling at z = height, and
one sphere per UAV (so UAVs see each other in the rangefinders).

Scene families:

- ``pillars``   square columns, floor to ceiling, random yaw, side 2–6 m
- ``cylinders`` vertical cylinders, floor to ceiling, radius 1–4 m
- ``forest``    trunks (cylinders, radius 0.3–1 m, 10–50 m tall) with canopies
                (spheres, radius 2–6 m) at the top; irregular sizes
- ``rings``     tori in the air, random orientation, major radius 3–7.5 m,
                tube radius 0.75–1.75 m (PyBullet has no torus primitive: tori are
                not Bullet bodies; rays meet the analytic torus, :mod:`mardpg_sim.torus`)

Collision shapes: boxes are exact 12-triangle meshes and cylinders 64-gon prisms
circumscribing the true cylinder (≤ 5 mm off at r = 4 m): Bullet's ray test
against triangle meshes is 5–10× faster than against its convex cylinder
(measured 1.25 vs 14.5 µs/ray among 120 columns). Spheres are primitives.

Density (∈ [0, 0.5]) is the fraction of the world box
``[0, size_x] × [0, size_y] × [0, height]`` occupied by obstacles (their union),
measured on the centres of a 1 m voxel grid with the analytic signed distance of
each primitive (:mod:`mardpg_sim.geometry`). Obstacles are added in random order
until the measured fraction reaches the request; obstacles may overlap (their
union is what is measured). Every start and goal keeps ``clear_radius_m`` of free
space around it. ``World.density_measured`` reports the achieved value.

Starts and goals: UAV i starts on a circle of radius 28–36 m around the centre at
angle 2πi/n (jittered) and its goal lies roughly opposite (angle + π ± 0.35 rad),
so all paths cross near the centre, as in the paper's Fig. 7. Altitudes are drawn
in [15, 45] m; goals differ from starts by at most ±10 m in altitude.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from operator import itemgetter

import numpy as np
import pybullet as p
from pybullet_utils import bullet_client

from mardpg_core.primitives import in_box
from mardpg_core.spec import DEFAULT_SPEC, Spec

from .geometry import ObstacleSet, obstacle_aabb, obstacle_sdf, quat_xyzw_to_matrix
from .torus import TorusSet

SCENES = ("pillars", "cylinders", "forest", "rings")
MAX_RAYS_PER_BATCH = 16383
PARK_Z = -1000.0  # finished UAV bodies are parked far below the floor
CLEARANCE_CUTOFF_M = 5.0
"""Clearance is exact below this distance (the reward's exp(−15·d) is 0 beyond it)."""
RAY_CULL_MARGIN_M = 0.25
"""A UAV's rays go to Bullet only if the floor, the ceiling or another UAV lies within
range_max_m + this of it, or (ray by ray) if the ray's segment crosses an obstacle's bounding
box grown by this; the others read no hit, as Bullet would."""
RAY_START_RADII = 1.02
"""A ray starts this many UAV radii from its UAV's centre, just outside its own sphere."""
_IDENTITY_Q = (0.0, 0.0, 0.0, 1.0)
_HIT_ID, _HIT_FRACTION = itemgetter(0), itemgetter(2)  # fields of a rayTestBatch result
_RAYS_NEAR_BOXES = None  # mardpg_sim._cull_kernel.rays_near_boxes, with the first obstacle world


@dataclass(frozen=True)
class WorldConfig:
    size_x_m: float = 80.0
    size_y_m: float = 80.0
    height_m: float = 60.0
    """Altitude band [0, height_m] (paper: [0, 60] m); floor and ceiling are obstacles."""
    voxel_m: float = 1.0
    """Voxel size of the density measurement, m."""
    clear_radius_m: float = 3.0
    """Free space kept around every start and goal, m."""
    min_start_separation_m: float = 3.0


def _yaw_quat(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def _random_quat(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return [float(x) for x in q]


def _sample_obstacle(scene: str, rng: np.random.Generator, cfg: WorldConfig) -> list[dict]:
    """One obstacle 'unit' (a forest tree is trunk + canopy)."""
    x = float(rng.uniform(0, cfg.size_x_m))
    y = float(rng.uniform(0, cfg.size_y_m))
    H = cfg.height_m
    if scene == "pillars":
        h = float(rng.uniform(1.0, 3.0))
        return [
            {
                "shape": "box",
                "position": [x, y, H / 2],
                "orientation": _yaw_quat(float(rng.uniform(0, math.pi / 2))),
                "half_extents": [h, h, H / 2],
            }
        ]
    if scene == "cylinders":
        r = float(rng.uniform(1.0, 4.0))
        return [
            {
                "shape": "cylinder",
                "position": [x, y, H / 2],
                "orientation": [0.0, 0.0, 0.0, 1.0],
                "radius": r,
                "height": H,
            }
        ]
    if scene == "forest":
        th = float(rng.uniform(10.0, 50.0))
        tr = float(rng.uniform(0.3, 1.0))
        cr = float(rng.uniform(2.0, 6.0))
        return [
            {
                "shape": "cylinder",
                "position": [x, y, th / 2],
                "orientation": [0.0, 0.0, 0.0, 1.0],
                "radius": tr,
                "height": th,
            },
            {
                "shape": "sphere",
                "position": [x, y, th],
                "orientation": [0.0, 0.0, 0.0, 1.0],
                "radius": cr,
            },
        ]
    if scene == "rings":
        R = float(rng.choice(TORUS_MAJOR))
        r = float(rng.choice(TORUS_MINOR))
        z = float(rng.uniform(R + r, H - R - r))
        return [
            {
                "shape": "torus",
                "position": [x, y, z],
                "orientation": _random_quat(rng),
                "major_radius": R,
                "minor_radius": r,
            }
        ]
    raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")


# Torus sizes are drawn from a few classes so each PyBullet client builds only a few meshes.
TORUS_MAJOR = (3.0, 4.5, 6.0, 7.5)
TORUS_MINOR = (0.75, 1.25, 1.75)


def box_mesh(half_extents) -> tuple[list, list]:
    """Exact triangle mesh of a box (12 triangles)."""
    hx, hy, hz = half_extents
    v = [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    idx = [i for a, b, c, d in quads for i in (a, b, c, a, c, d)]
    return v, idx


def cylinder_mesh(radius: float, height: float, n: int = 64) -> tuple[list, list]:
    """Capped n-gon prism circumscribing the cylinder (error ≤ r·(1/cos(π/n) − 1), 5 mm at r = 4
    m)."""
    cos_a, sin_a, idx = _ngon(n)
    rr = radius / np.cos(np.pi / n)
    h = height / 2
    v = np.empty((2 * n + 2, 3))
    v[:n, 0] = v[n : 2 * n, 0] = rr * cos_a
    v[:n, 1] = v[n : 2 * n, 1] = rr * sin_a
    v[:n, 2], v[n : 2 * n, 2] = -h, h
    v[2 * n :] = [[0.0, 0.0, -h], [0.0, 0.0, h]]
    return v.tolist(), list(idx)


@functools.lru_cache(maxsize=8)
def _ngon(n: int) -> tuple[np.ndarray, np.ndarray, tuple]:
    """cos and sin of the n-gon's vertex angles and the prism's triangle indices (they do not
    depend on the size)."""
    a = np.arange(n) * 2 * np.pi / n
    idx = []
    for i in range(n):
        j = (i + 1) % n
        idx += [i, j, n + j, i, n + j, n + i, 2 * n, j, i, 2 * n + 1, n + i, n + j]
    return np.cos(a), np.sin(a), tuple(idx)


def sample_starts_goals(
    n: int, rng: np.random.Generator, cfg: WorldConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) starts and goals on crossing paths around the world centre."""
    cx, cy = cfg.size_x_m / 2, cfg.size_y_m / 2
    starts = np.zeros((n, 3))
    goals = np.zeros((n, 3))
    for i in range(n):
        for _attempt in range(200):
            ang = 2 * np.pi * i / n + rng.uniform(-0.3, 0.3) * (2 * np.pi / max(n, 3))
            rs, rg = rng.uniform(28.0, 36.0, size=2)
            zs = rng.uniform(15.0, 45.0)
            zg = np.clip(zs + rng.uniform(-10.0, 10.0), 15.0, 45.0)
            ga = ang + np.pi + rng.uniform(-0.35, 0.35)
            s = np.array([cx + rs * np.cos(ang), cy + rs * np.sin(ang), zs])
            g = np.array([cx + rg * np.cos(ga), cy + rg * np.sin(ga), zg])
            if i == 0 or (
                np.linalg.norm(starts[:i] - s, axis=1).min() >= cfg.min_start_separation_m
                and np.linalg.norm(goals[:i] - g, axis=1).min() >= cfg.min_start_separation_m
            ):
                break
        starts[i], goals[i] = s, g
    return starts, goals


def generate_obstacles(
    scene: str,
    density: float,
    rng: np.random.Generator,
    keep_clear: np.ndarray,
    cfg: WorldConfig = WorldConfig(),
) -> tuple[list[dict], float]:
    """Obstacles of ``scene`` filling ``density`` of the world box; returns (obstacles,
    measured)."""
    vx = cfg.voxel_m
    nx, ny, nz = (int(round(s / vx)) for s in (cfg.size_x_m, cfg.size_y_m, cfg.height_m))
    occ = np.zeros((nx, ny, nz), dtype=bool)
    total = occ.size
    filled = 0
    obstacles: list[dict] = []
    if density <= 0.0:
        return obstacles, 0.0
    target = density * total
    attempts = 0
    while filled < target:
        attempts += 1
        if attempts > 200_000:
            raise RuntimeError(f"could not reach density {density} in scene {scene!r}")
        unit = _sample_obstacle(scene, rng, cfg)
        rots = [quat_xyzw_to_matrix(np.asarray(o["orientation"])) for o in unit]
        if any(
            (obstacle_sdf(o, keep_clear, R) < cfg.clear_radius_m).any() for o, R in zip(unit, rots)
        ):
            continue
        for o, R in zip(unit, rots):
            lo, hi = obstacle_aabb(o, R)
            i0 = np.clip(np.floor(lo / vx).astype(int), 0, [nx, ny, nz])
            i1 = np.clip(np.ceil(hi / vx).astype(int), 0, [nx, ny, nz])
            if np.any(i1 <= i0):
                continue
            gx, gy, gz = ((np.arange(i0[k], i1[k]) + 0.5) * vx for k in range(3))
            pts = np.empty((gx.size, gy.size, gz.size, 3))  # the voxel centres, ij-indexed
            pts[..., 0] = gx[:, None, None]
            pts[..., 1] = gy[None, :, None]
            pts[..., 2] = gz
            inside = (obstacle_sdf(o, pts.reshape(-1, 3), R) < 0.0).reshape(pts.shape[:3])
            sub = occ[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]]
            filled += int(np.count_nonzero(inside & ~sub))
            sub |= inside
            obstacles.append(o)
    return obstacles, filled / total


def _quiet_client() -> bullet_client.BulletClient:
    """A DIRECT BulletClient without the C library's ``argv[0]=`` line on stdout."""
    import os
    import sys

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return bullet_client.BulletClient(connection_mode=p.DIRECT)
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        return bullet_client.BulletClient(connection_mode=p.DIRECT)
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def _bodies(c: bullet_client.BulletClient, shape: int, positions: list) -> list[int]:
    """Static bodies of one collision shape at ``positions`` (identity orientation), made in one
    ``createMultiBody`` call; their ids in order."""
    ids = c.createMultiBody(0, shape, batchPositions=positions)
    return [ids] if isinstance(ids, int) else list(ids)


class World:
    """One PyBullet world: static obstacles + floor/ceiling + one sphere body per UAV."""

    def __init__(
        self,
        obstacles: list[dict],
        starts: np.ndarray,
        goals: np.ndarray,
        *,
        scene: str = "custom",
        density_requested: float = 0.0,
        density_measured: float = 0.0,
        spec: Spec = DEFAULT_SPEC,
        cfg: WorldConfig = WorldConfig(),
        client: bullet_client.BulletClient | None = None,
    ):
        """``client``: a Bullet client to reuse (another world's :meth:`release_client`); it is
        emptied (``resetSimulation``) and this world owns it. None: a new DIRECT client."""
        self.spec = spec
        self.cfg = cfg
        self.scene = scene
        self.density_requested = density_requested
        self.density_measured = density_measured
        self.obstacles = obstacles
        self.starts = np.asarray(starts, dtype=np.float64)
        self.goals = np.asarray(goals, dtype=np.float64)
        self.n_uavs = len(self.starts)
        self.bounds_m = ((0.0, 0.0, 0.0), (cfg.size_x_m, cfg.size_y_m, cfg.height_m))
        self._bounds_arrays = tuple(np.asarray(b, dtype=np.float64) for b in self.bounds_m)
        self.obstacle_set = ObstacleSet(obstacles)
        self.obstacle_set.prepare(CLEARANCE_CUTOFF_M)  # the step's clearance grid, built once
        self.tori = TorusSet([o for o in obstacles if o["shape"] == "torus"])
        if client is None:
            client = _quiet_client()
        else:
            client.resetSimulation()  # a fresh dynamics world: body ids restart at 0
        self.client = client
        self._build()

    @classmethod
    def generate(
        cls,
        scene: str,
        density: float,
        n_uavs: int,
        rng: np.random.Generator,
        spec: Spec = DEFAULT_SPEC,
        cfg: WorldConfig = WorldConfig(),
        client: bullet_client.BulletClient | None = None,
    ) -> World:
        starts, goals = sample_starts_goals(n_uavs, rng, cfg)
        obstacles, measured = generate_obstacles(
            scene, density, rng, np.concatenate([starts, goals]), cfg
        )
        return cls(
            obstacles,
            starts,
            goals,
            scene=scene,
            density_requested=density,
            density_measured=measured,
            spec=spec,
            cfg=cfg,
            client=client,
        )

    # -- PyBullet -----------------------------------------------------------------
    def _build(self) -> None:
        c = self.client
        cfg = self.cfg
        big = [cfg.size_x_m * 2, cfg.size_y_m * 2, 0.5]
        slab = c.createCollisionShape(p.GEOM_BOX, halfExtents=big)
        mid = [cfg.size_x_m / 2, cfg.size_y_m / 2]
        # bodies sharing a shape are made in one call (each createMultiBody call costs ~0.3 ms)
        self.floor_id, self.ceiling_id = _bodies(
            c, slab, [[*mid, -0.5], [*mid, cfg.height_m + 0.5]]
        )
        concave = p.GEOM_FORCE_CONCAVE_TRIMESH
        self.obstacle_ids = []  # Bullet bodies of the non-torus obstacles, in list order
        for o in self.obstacles:
            s = o["shape"]
            if s == "torus":
                continue  # cast analytically (self.tori)
            if s == "box":
                v, idx = box_mesh(o["half_extents"])
                cs = c.createCollisionShape(p.GEOM_MESH, vertices=v, indices=idx, flags=concave)
            elif s == "cylinder":
                v, idx = cylinder_mesh(o["radius"], o["height"])
                cs = c.createCollisionShape(p.GEOM_MESH, vertices=v, indices=idx, flags=concave)
            elif s == "sphere":
                cs = c.createCollisionShape(p.GEOM_SPHERE, radius=o["radius"])
            else:
                raise ValueError(
                    f"obstacle shape must be one of box/cylinder/sphere/torus, got {s!r}"
                )
            self.obstacle_ids.append(
                c.createMultiBody(
                    0, cs, basePosition=o["position"], baseOrientation=o["orientation"]
                )
            )
        uav_shape = c.createCollisionShape(p.GEOM_SPHERE, radius=self.spec.uav_radius_m)
        self._park_pos = np.zeros((self.n_uavs, 3))
        self._park_pos[:, 2] = PARK_Z - 10.0 * np.arange(self.n_uavs)
        self.uav_ids = np.array(_bodies(c, uav_shape, self._park_pos.tolist()))
        self._uav_id_list = [int(b) for b in self.uav_ids]
        self._uav_pos = self._park_pos.copy()
        self._uav_rows = (
            self._uav_pos.tolist()
        )  # the bodies' positions, as set_uav_positions compares them
        self._body_to_uav = {int(b): i for i, b in enumerate(self.uav_ids)}
        self._own_all = None  # body id of each ray's caster when every UAV casts (cast_groups)
        self._all_uavs = np.arange(self.n_uavs)
        # A ray goes to Bullet only if it may meet a Bullet body: the floor, the ceiling or
        # another UAV within reach of its UAV, or an obstacle whose bounding box (Bullet's own,
        # grown by RAY_CULL_MARGIN_M) its segment crosses. The others read no hit, as Bullet
        # would say: most rays of a step (tori are cast analytically, without Bullet).
        self._box_lo = self._box_hi = None
        if self.obstacle_ids:
            global _RAYS_NEAR_BOXES
            if _RAYS_NEAR_BOXES is None:  # numba: compiled, or loaded from its cache, once
                from ._cull_kernel import rays_near_boxes as _RAYS_NEAR_BOXES
            box = np.array([c.getAABB(b) for b in self.obstacle_ids], dtype=np.float64)
            self._box_lo = np.ascontiguousarray(box[:, 0] - RAY_CULL_MARGIN_M)
            self._box_hi = np.ascontiguousarray(box[:, 1] + RAY_CULL_MARGIN_M)
        # the per-step Bullet calls, bound once (BulletClient builds a partial on every lookup)
        cid = c._client
        self._ray_test_batch = functools.partial(p.rayTestBatch, physicsClientId=cid)
        self._reset_pose = functools.partial(p.resetBasePositionAndOrientation, physicsClientId=cid)

    def _uav_needs_bullet(self, pos_m: np.ndarray, who: np.ndarray, uav_near) -> np.ndarray:
        """(k,) bool: whether the floor, the ceiling or another UAV body lies within a ray's
        reach (range_max_m + RAY_CULL_MARGIN_M) of each UAV of ``who`` (all its rays then go to
        Bullet). ``uav_near`` (k,): another UAV within reach (None: tested here)."""
        reach = self.spec.range_max_m + RAY_CULL_MARGIN_M
        z = pos_m[:, 2]
        need = (z <= reach) | (z >= self.cfg.height_m - reach)  # floor top z = 0, ceiling
        if uav_near is None and self.n_uavs > 1:  # other UAV bodies (parked ones are far away)
            diff = pos_m[:, None, :] - self._uav_pos[None, :, :]
            d2 = np.einsum("kni,kni->kn", diff, diff)
            d2[np.arange(len(who)), who] = np.inf  # its own body is masked anyway
            reach_uav = reach + self.spec.uav_radius_m
            uav_near = d2.min(axis=1) <= reach_uav * reach_uav
        if uav_near is not None:
            need |= uav_near
        return need

    def set_uav_positions(self, pos_m: np.ndarray, active: np.ndarray) -> None:
        """Move the UAV bodies that moved; inactive UAVs are parked out of every ray's reach."""
        if active.all():
            target = np.array(pos_m, dtype=np.float64)
        else:
            target = np.where(active[:, None], pos_m, self._park_pos)
        rows = target.tolist()
        reset, ids, q = self._reset_pose, self._uav_id_list, _IDENTITY_Q
        for i, (row, old) in enumerate(zip(rows, self._uav_rows)):
            if row != old:
                reset(ids[i], row, q)
        self._uav_pos, self._uav_rows = target, rows

    def ray_segments(self, pos_m: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The Bullet segments (start, end), (k·r, 3) each, of the rays ``dirs`` (k, r, 3) of
        UAVs at ``pos_m`` (k, 3): from just outside each UAV's sphere to range_max_m."""
        c = pos_m[:, None, :]
        r0 = self.spec.uav_radius_m * RAY_START_RADII
        return (c + dirs * r0).reshape(-1, 3), (c + dirs * self.spec.range_max_m).reshape(-1, 3)

    def bullet_rays(
        self, pos_m: np.ndarray, who: np.ndarray, start: np.ndarray, end: np.ndarray, uav_near=None
    ) -> tuple[np.ndarray, int]:
        """Which rays :meth:`cast_groups` sends to Bullet, and how many: the rays of the UAVs
        ``who`` at ``pos_m`` (k, 3), segments ``start``/``end`` (k·r, 3), r per UAV. Returns
        (mask, count); the mask is per ray (k·r,) where some but not all rays go, else per UAV
        (k,). ``uav_near`` (k,): another UAV within reach (None: tested here)."""
        need = self._uav_needs_bullet(pos_m, who, uav_near)
        k = len(need)
        r = len(start) // max(k, 1)
        if self._box_lo is None:
            n_need = int(need.sum()) * r
            if n_need and n_need < k * r:
                need = np.repeat(need, r)
            return need, n_need
        uav_need, need = need, np.empty(k * r, dtype=bool)
        reach = self.spec.range_max_m + RAY_CULL_MARGIN_M
        pos_c = np.ascontiguousarray(pos_m, dtype=np.float64)
        start, end = np.ascontiguousarray(start), np.ascontiguousarray(end)
        box_lo, box_hi = self._box_lo, self._box_hi
        n_need = _RAYS_NEAR_BOXES(pos_c, start, end, uav_need, box_lo, box_hi, reach, need)
        return need, n_need

    def cast_groups(
        self,
        pos_m: np.ndarray,
        dirs: np.ndarray,
        who: np.ndarray | None = None,
        uav_near: np.ndarray | None = None,
        segments: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """(k, r) ranges (m) of the r rays of each of k UAVs: :meth:`cast_rays` for rays in
        groups from UAV centres, without repeating the origins per ray.

        pos_m (k, 3) UAV centres, dirs (k, r, 3) unit directions, who (k,) their UAV indices
        (None: every UAV, in order); uav_near (k,) bool, optional: whether another UAV's centre
        lies within range_max_m + radius + RAY_CULL_MARGIN_M (the caller may know); segments,
        optional: the rays' (start, end) points, (k·r, 3) each, ``pos + dirs·r0`` and ``pos +
        dirs·range_max_m`` (the compiled step makes them). Only rays that may meet a Bullet
        body go to Bullet: the same ranges as :meth:`cast_rays`.
        """
        rmax = self.spec.range_max_m
        r0 = self.spec.uav_radius_m * RAY_START_RADII
        k, r = dirs.shape[:2]
        start, end = self.ray_segments(pos_m, dirs) if segments is None else segments
        if who is None:
            if k != self.n_uavs:
                raise ValueError(f"cast_groups without who needs all {self.n_uavs} UAVs, got {k}")
            who = self._all_uavs
            if self._own_all is None or self._own_all.shape[0] != k * r:
                self._own_all = np.repeat(self.uav_ids, r)
            own = self._own_all
        else:
            own = np.repeat(self.uav_ids[who], r)
        need, n_need = self.bullet_rays(pos_m, who, start, end, uav_near)
        if n_need == k * r:
            ranges = self._bullet_ranges(start, end, own, r0, rmax)
        else:  # the others read no hit, as Bullet would say
            ranges = np.full(k * r, rmax)
            if n_need:
                sel = np.flatnonzero(need)
                ranges[sel] = self._bullet_ranges(start[sel], end[sel], own[sel], r0, rmax)
        if self.tori.n:
            np.minimum(ranges, self.tori.first_hit(pos_m, dirs, r0, rmax).reshape(-1), out=ranges)
        return ranges.reshape(k, r)

    def _bullet_ranges(self, start, end, own, r0, rmax) -> np.ndarray:
        """(m,) ranges of one batched Bullet ray test; a hit on the caster's body ``own`` (m,)
        or none reads rmax."""
        m = len(start)
        if m <= MAX_RAYS_PER_BATCH:
            res = self._ray_test_batch(start, end, numThreads=1)
        else:
            res = []
            for k in range(0, m, MAX_RAYS_PER_BATCH):
                sl = slice(k, k + MAX_RAYS_PER_BATCH)
                res += self._ray_test_batch(start[sl], end[sl], numThreads=1)
        hit_ids = np.fromiter(map(_HIT_ID, res), dtype=np.int64, count=m)
        frac = np.fromiter(map(_HIT_FRACTION, res), dtype=np.float64, count=m)
        ranges = r0 + frac * (rmax - r0)
        masked = hit_ids == own
        masked |= hit_ids < 0
        ranges[masked] = rmax
        return ranges

    def cast_rays(self, origins: np.ndarray, dirs: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """Ranges (m) of rays from UAV centres: one batched ray test for all rays of the world.

        origins (m, 3) UAV centres, dirs (m, 3) unit directions, owner (m,) UAV index per ray.
        Rays start just outside the caster's own sphere (so its body cannot block them); a
        hit on the caster's own body is masked as no hit. No hit reads range_max_m. Tori are
        cast analytically (:class:`mardpg_sim.torus.TorusSet`) and the nearer hit is kept.
        """
        rmax = self.spec.range_max_m
        r0 = self.spec.uav_radius_m * RAY_START_RADII
        start = origins + dirs * r0
        end = origins + dirs * rmax
        ranges = self._bullet_ranges(start, end, self.uav_ids[owner], r0, rmax)
        if self.tori.n:
            np.minimum(ranges, self._torus_ranges(origins, dirs, r0, rmax), out=ranges)
        return ranges

    def _torus_ranges(self, origins, dirs, r0, rmax) -> np.ndarray:
        """(m,) exact ranges to the tori (inf: none); rays in runs of n_rays from one origin
        (as MultiUAVSim casts them) share the per-origin cull."""
        k = self.spec.n_rays
        m = len(origins)
        if m % k == 0:
            o3 = origins.reshape(-1, k, 3)
            if np.array_equal(o3, np.broadcast_to(o3[:, :1], o3.shape)):
                return self.tori.first_hit(o3[:, 0], dirs.reshape(-1, k, 3), r0, rmax).reshape(m)
        return self.tori.first_hit(origins, dirs.reshape(m, 1, 3), r0, rmax).reshape(m)

    def clearance_m(self, points: np.ndarray, cutoff_m: float = CLEARANCE_CUTOFF_M) -> np.ndarray:
        """(m, 3) -> (m,) distance to the nearest obstacle surface, floor or ceiling (negative
        inside).

        Exact below ``cutoff_m``; farther obstacles are skipped by a bounding-box test, so a
        value ≥ cutoff_m means "at least that far" (the reward's exp(−15·d) is 0 there anyway).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d = np.minimum(pts[:, 2], self.cfg.height_m - pts[:, 2])
        if self.obstacle_set.n:
            d = np.minimum(d, self.obstacle_set.sdf(pts, cutoff=cutoff_m))
        return d

    def in_bounds(self, points: np.ndarray) -> np.ndarray:
        return in_box(points, self._bounds_arrays)

    def release_client(self) -> bullet_client.BulletClient | None:
        """Hand this world's Bullet client over (for the next world, ``World(client=...)``,
        which empties it): this world can cast no more rays; None if closed."""
        c, self.client = self.client, None
        return c

    def close(self) -> None:
        if self.client is not None:
            try:
                self.client.disconnect()
            except p.error:
                pass
            self.client = None

    def __del__(self) -> None:  # each world owns its client; free it
        try:
            self.close()
        except Exception:
            pass


def resolve_scene(scene: str, rng: np.random.Generator) -> str:
    """The family of one world: ``scene`` itself, or under ``all`` a uniform draw from
    :data:`SCENES`."""
    if scene == "all":
        return str(rng.choice(SCENES))
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES + ('all',)}, got {scene!r}")
    return scene
