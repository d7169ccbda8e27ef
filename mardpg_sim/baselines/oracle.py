"""Privileged planner: short-horizon motion primitives on the true map + a geodesic cost-to-go.

Not a deployable controller — it reads the simulator's exact obstacle geometry and the other
UAVs' positions — but an upper reference in ``mardpg eval``: it answers whether the worlds
can be flown at all.

Per episode (:meth:`OraclePolicy.reset`): a coarse voxel grid of the world marks the cells whose
centre clears every obstacle by ``free_clear_m``; a 26-neighbour wavefront gives every cell its
path length to each UAV's goal cell (the cost-to-go).

Per step, for every flying UAV, ``n_yaw × len(pitch_deg)`` primitives "steer at the maximum
rate toward this direction, then hold it" are rolled out for ``horizon`` steps with the
simulator's own kinematics (equation (1)). A primitive is safe when every point keeps
``margin_m`` from obstacles, floor, ceiling and world bounds, and from the other UAVs
extrapolated at their last velocity — or it reaches the goal first. Among safe primitives the
one ending with the smallest cost-to-go (trilinear in the grid, plus the straight-line goal
distance as a tie-break) wins; with none safe, the one that stays safe longest. The action is
the primitive's first step.
"""

from __future__ import annotations

import numpy as np

from mardpg_core.primitives import primitive_grid, primitive_outcomes, rollout_primitives
from mardpg_core.spec import DEFAULT_SPEC, Spec

from ..passability import free_grid

__all__ = [
    "OraclePolicy",
    "geodesic_cost_to_go",
    "primitive_grid",
    "primitive_outcomes",
    "rollout_primitives",
]

_OFFSETS = np.array(
    [
        (i, j, k)
        for i in (-1, 0, 1)
        for j in (-1, 0, 1)
        for k in (-1, 0, 1)
        if (i, j, k) != (0, 0, 0)
    ]
)


def geodesic_cost_to_go(free: np.ndarray, goal_cells: np.ndarray, cell_m: float) -> np.ndarray:
    """Path length (m) from every cell to each goal cell through free cells (26-neighbour).

    free (X, Y, Z) bool; goal_cells (g, 3) int (a goal cell counts as free). Returns
    (g, X, Y, Z) float, ``inf`` where the goal cannot be reached. Wavefront relaxation until
    nothing changes (exact shortest paths on the 26-neighbour grid graph).
    """
    free = np.asarray(free, dtype=bool)
    goal_cells = np.asarray(goal_cells, dtype=np.int64).reshape(-1, 3)
    g = goal_cells.shape[0]
    X, Y, Z = free.shape
    F = np.full((g, X + 2, Y + 2, Z + 2), np.inf)
    ok = np.broadcast_to(free, (g, X, Y, Z)).copy()
    gi = np.arange(g)
    ok[gi, goal_cells[:, 0], goal_cells[:, 1], goal_cells[:, 2]] = True
    F[gi, goal_cells[:, 0] + 1, goal_cells[:, 1] + 1, goal_cells[:, 2] + 1] = 0.0
    w = cell_m * np.linalg.norm(_OFFSETS, axis=1)
    core = F[:, 1:-1, 1:-1, 1:-1]
    for _ in range(X * Y * Z):
        best = core.copy()
        for (i, j, k), wk in zip(_OFFSETS, w, strict=True):
            np.minimum(
                best, F[:, 1 + i : X + 1 + i, 1 + j : Y + 1 + j, 1 + k : Z + 1 + k] + wk, out=best
            )
        best[~ok] = np.inf
        if np.array_equal(best, core):
            break
        core[...] = best
    return core.copy()


class OraclePolicy:
    name = "oracle"

    def __init__(
        self,
        spec: Spec = DEFAULT_SPEC,
        horizon: int = 12,
        n_yaw: int = 16,
        pitch_deg: tuple[float, ...] = (-45.0, -22.5, 0.0, 22.5, 45.0),
        margin_m: float = 0.2,
        cell_m: float = 2.0,
        free_clear_m: float = 1.2,
    ) -> None:
        if horizon < 1 or n_yaw < 1 or not pitch_deg:
            raise ValueError("oracle: horizon, n_yaw and pitch_deg must be positive / non-empty")
        self.spec = spec
        self.horizon = int(horizon)
        self.margin = float(margin_m)
        self.cell = float(cell_m)
        self.free_clear = float(free_clear_m)
        self._dyaw, self._pitch = primitive_grid(n_yaw, pitch_deg)
        self._sim = None

    # -- per episode ----------------------------------------------------------------
    def reset(self, sim) -> None:
        w = sim.world
        self._sim = sim
        self.prev_pos = sim.pos.copy()
        lo = np.asarray(w.bounds_m[0], dtype=np.float64)
        free = free_grid(w, self.cell, self.free_clear)
        shape = np.asarray(free.shape)
        goal_cells = np.clip(((sim.goal - lo) // self.cell).astype(int), 0, shape - 1)
        self._lo, self._shape = lo, shape
        self._ctg = geodesic_cost_to_go(free, goal_cells, self.cell)  # inf: unreachable

    def cost_to_go(self, agent: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Trilinear cost-to-go of points ``pts`` (..., 3) for goal ``agent`` (...)."""
        u = (pts - self._lo) / self.cell - 0.5
        i0 = np.clip(np.floor(u).astype(int), 0, self._shape - 2)
        f = np.clip(u - i0, 0.0, 1.0)
        out = np.zeros(pts.shape[:-1])
        wsum = np.zeros(pts.shape[:-1])
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    wgt = (
                        (f[..., 0] if dx else 1 - f[..., 0])
                        * (f[..., 1] if dy else 1 - f[..., 1])
                        * (f[..., 2] if dz else 1 - f[..., 2])
                    )
                    v = self._ctg[agent, i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz]
                    good = np.isfinite(v)
                    out += wgt * np.where(good, v, 0.0)
                    wsum += np.where(good, wgt, 0.0)
        return np.where(wsum > 1e-6, out / np.maximum(wsum, 1e-6), np.inf)

    def _ctg_of(self, agents: np.ndarray, ends: np.ndarray, dgoal: np.ndarray) -> np.ndarray:
        """Cost-to-go of end points (k, m, 3) of agents (k,), unreachable = 1000 m, plus the
        straight-line goal distance ``dgoal`` (k, m) as a tie-break."""
        c = self.cost_to_go(np.broadcast_to(agents[:, None], ends.shape[:2]), ends)
        return np.where(np.isfinite(c), c, 1e3) + 0.1 * dgoal

    # -- per step -------------------------------------------------------------------
    def _rollout(self, sim, act: np.ndarray):
        """Primitives of the flying UAVs ``act``: points (k, H, m, 3), first actions (k, m, 2)."""
        return rollout_primitives(
            sim.pos[act],
            sim.heading[act],
            sim.climb[act],
            self._dyaw,
            self._pitch,
            self.horizon,
            self.spec,
        )

    def _judge(self, sim, act: np.ndarray, pts: np.ndarray, vel: np.ndarray):
        """Primitives of UAVs ``act`` (points (k, H, m, 3)) against obstacles, bounds and every
        other flying UAV: (safe, t_bad, t_goal, reaches) each (k, m), end goal distance (k, m)."""
        s = self.spec
        k, H, m = pts.shape[:3]
        flat = pts.reshape(-1, 3)
        cutoff = max(2.0, self.margin + s.uav_radius_m + 0.5)
        clr = sim.world.clearance_m(flat, cutoff_m=cutoff) - s.uav_radius_m
        clr = np.where(sim.world.in_bounds(flat), clr, -1.0).reshape(k, H, m)
        fly = np.flatnonzero(sim.active)
        if fly.size > 1:  # the other flying UAVs, extrapolated at their last velocity
            steps = np.arange(1, H + 1)[:, None, None]
            others = sim.pos[fly][None] + steps * vel[fly][None]  # (H, f, 3)
            d = np.linalg.norm(pts[:, :, :, None, :] - others[None, :, None, :, :], axis=-1)
            own = act[:, None] == fly[None, :]  # (k, f): not oneself
            d = np.where(own[:, None, None, :], np.inf, d)
            clr = np.minimum(clr, d.min(axis=-1) - 2 * s.uav_radius_m)
        return primitive_outcomes(clr, pts, sim.goal[act], self.margin, sim.config.arrival_radius_m)

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        sim = self._sim if sim is None else sim
        if sim is None:
            raise RuntimeError("the oracle needs the simulator: call reset(sim) first")
        n = sim.n_uavs
        out = np.zeros((n, 2))
        vel = sim.pos - self.prev_pos
        self.prev_pos = sim.pos.copy()
        act = np.flatnonzero(sim.active)
        if act.size == 0:
            return out
        pts, first = self._rollout(sim, act)
        safe, t_bad, t_goal, reaches, dg = self._judge(sim, act, pts, vel)
        ctg = self._ctg_of(act, pts[:, -1], dg)
        cost = np.where(reaches, -1e3 + t_goal, ctg)  # reaching the goal first beats all
        cost = np.where(safe, cost, np.inf)
        fallback = -(t_bad * 1e4) + ctg  # none safe: the one that stays safe longest
        j = np.where(safe.any(axis=1), cost.argmin(axis=1), fallback.argmin(axis=1))
        out[act] = first[np.arange(act.size), j]
        return np.clip(out, -1.0, 1.0)
