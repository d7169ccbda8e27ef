"""memplan and the safety shield: motion primitives checked against the UAV's own ray hits.

A deployable local planner (unlike :mod:`mardpg_sim.baselines.oracle`): each UAV uses only what
it could have on board — its own rangefinder readings (from the observation, noise included), its
heading and
climb (observation), its position (the autopilot's local position estimate) and its goal, plus
the world box as a geofence. It knows nothing of the map or the other UAVs beyond what its
rays have hit.

Per step, per flying UAV:

1. the readings shorter than the range become world-frame hit points in a ring buffer of the
   last ``memory_steps`` steps (a point cloud of what it has seen; other UAVs show up in it
   as they are hit);
2. the oracle's ``n_yaw × len(pitch_deg)`` primitives are rolled out ``horizon`` steps with
   equation (1) (:func:`.primitives.rollout_primitives`); a primitive is safe when every point
   keeps ``margin_m`` + R from every remembered hit and stays in the world box, or reaches
   the goal first;
3. space never hit counts as free, but a point outside the current fan's view costs
   ``unseen_cost_m`` (it may hide what the sparse fan has not swept);
4. among safe primitives the one ending nearest the goal (straight line, plus the unseen
   cost) wins, preferring those that leave a clear turning circle at their end; with none
   safe, the one that stays safe longest, then the one keeping farthest from the remembered
   hits. The action is its first step.

With ``seen_frac`` > 0 (the safety shield's setting, :data:`SHIELD_PLANNER`) a turning circle
counts as clear only when at least that fraction of its points lies in *seen-free* space:
``seen_voxel_m`` voxels that a remembered ray passed through short of its reading, or that the
UAV flew through. Five ray headings 30° apart leave gaps wider than a pillar a few metres
ahead; "never hit" is not "free", and a turn into such a gap is how the shield used to fly
into dead ends (docs/DEPLOY.md).

With ``noise_band`` k > 0 (the shield: 3) and the rangefinders' noise σ known
(:meth:`MemoryPlannerPolicy.set_range_sigma`; the simulator's ``range_sigma`` at
:meth:`~MemoryPlannerPolicy.reset`, ``mardpg fly --range-sigma`` on board), a reading within
k·σ of the maximum range is no return rather than a hit: noise leaves about half of the
open-space rays just under the maximum.

Memory is what the 25 sparse rays lack: an obstacle seen while approaching stays known when
it leaves the ±60° × ±45° fan (a pillar corner beside the UAV, a ring tube passing overhead).
"""

from __future__ import annotations

import numpy as np

from .primitives import in_box, primitive_grid, primitive_outcomes, rollout_primitives
from .spec import DEFAULT_SPEC, Spec, ray_directions_world, step_kinematics

SHIELD_PLANNER = {"seen_frac": 0.75, "seen_voxel_m": 1.5, "noise_band": 3.0}
"""memplan's settings as the safety shield (:class:`ShieldedPolicy`, ``mardpg fly --shield``):
turning circles must lie in seen-free space, and readings within 3σ of the maximum range are
no return (measured in docs/RESULTS.md)."""


class MemoryPlannerPolicy:
    name = "memplan"

    def __init__(
        self,
        spec: Spec = DEFAULT_SPEC,
        horizon: int = 10,
        n_yaw: int = 16,
        pitch_deg: tuple[float, ...] = (-45.0, -22.5, 0.0, 22.5, 45.0),
        memory_steps: int = 40,
        margin_m: float = 0.3,
        unseen_cost_m: float = 20.0,
        clear_pref_m: float = 2.5,
        clear_weight: float = 5.0,
        loiter: bool = True,
        no_loiter_cost_m: float = 30.0,
        visit_weight: float = 2.0,
        visit_radius_m: float = 2.0,
        seen_frac: float = 0.0,
        seen_voxel_m: float = 1.5,
        noise_band: float = 0.0,
        range_sigma_m: float = 0.0,
    ) -> None:
        if horizon < 1 or n_yaw < 1 or not pitch_deg or memory_steps < 1:
            raise ValueError(
                "memplan: horizon, n_yaw, memory_steps must be positive and pitch_deg non-empty"
            )
        if not (0.0 <= seen_frac <= 1.0) or not seen_voxel_m > 0.0:
            raise ValueError(
                f"memplan: seen_frac must be in [0, 1] and seen_voxel_m > 0, got {seen_frac!r}, "
                f"{seen_voxel_m!r}"
            )
        if not (np.isfinite(noise_band) and noise_band >= 0.0):
            raise ValueError(f"memplan: noise_band must be >= 0, got {noise_band!r}")
        self.noise_band = float(noise_band)
        self.set_range_sigma(range_sigma_m)
        self.spec = spec
        self.horizon = int(horizon)
        self.memory_steps = int(memory_steps)
        self.margin = float(margin_m)
        self.unseen_cost = float(unseen_cost_m)
        self.clear_pref = float(clear_pref_m)
        self.clear_weight = float(clear_weight)
        self.loiter = bool(loiter)
        self.no_loiter_cost = float(no_loiter_cost_m)
        self.visit_weight = float(visit_weight)
        self.visit_radius = float(visit_radius_m)
        self.seen_frac = float(seen_frac)
        self.seen_voxel = float(seen_voxel_m)
        self._dyaw, self._pitch = primitive_grid(n_yaw, pitch_deg)
        self._fan_yaw = np.deg2rad(max(abs(v) for v in spec.ray_yaw_deg))
        self._fan_pitch = np.deg2rad(max(abs(v) for v in spec.ray_pitch_deg))
        self._sim = None

    def set_range_sigma(self, sigma_m: float) -> None:
        """The rangefinders' noise σ (m). With ``noise_band`` k > 0, a reading within k·σ of
        the maximum range is taken as no return, not a hit: noise puts about half of the
        open-space readings just under the maximum, where they would fill the memory with
        hits that are not there (an obstacle range shorter than the sensor's, as a costmap's
        ``obstacle_range``)."""
        if not (np.isfinite(sigma_m) and sigma_m >= 0.0):
            raise ValueError(f"memplan: range sigma must be >= 0 m, got {sigma_m!r}")
        self.range_sigma = float(sigma_m)

    def reset(self, sim) -> None:
        self._sim = sim
        self.set_range_sigma(sim.config.range_sigma)
        self.reset_n(sim.n_uavs, trail_steps=sim.config.max_steps + 1)

    def reset_n(self, n: int, trail_steps: int = 600) -> None:
        """Empty memory for ``n`` UAVs; the visit trail keeps the last ``trail_steps`` positions."""
        r = self.spec.n_rays
        self._hits = np.zeros((n, self.memory_steps, r, 3))
        self._valid = np.zeros((n, self.memory_steps, r), dtype=bool)
        self._t = 0
        self._trail = np.full((n, max(1, int(trail_steps)), 3), np.nan)
        n_free = int(self.spec.range_max_m / (0.5 * self.seen_voxel))
        self._free_s = (np.arange(n_free) + 0.5) * 0.5 * self.seen_voxel  # along each ray, m
        # seen-free voxels per UAV: voxel key -> the last remember() call that saw it free
        self._seen_at: list[dict[int, int]] = [{} for _ in range(n)]

    def remember(self, obs: np.ndarray, pos: np.ndarray, who: np.ndarray) -> None:
        """Add the hits of observation rows ``who`` (UAVs at ``pos`` (n, 3)) to the memory."""
        s = self.spec
        rng = obs[:, 2 : 2 + s.n_rays].astype(np.float64) * s.range_max_m
        dirs = ray_directions_world(obs[:, 0].astype(np.float64) * np.pi, s)
        slot = self._t % self.memory_steps
        self._hits[who, slot] = pos[who, None, :] + rng[who, :, None] * dirs[who]
        self._valid[who, slot] = rng[who] < s.range_max_m - max(
            1e-6, self.noise_band * self.range_sigma
        )
        if self.seen_frac > 0.0:
            # seen-free space: voxels along each ray short of its reading, and the UAV's own
            f = self._free_s
            pts = pos[who, None, None, :] + f[None, None, :, None] * dirs[who][:, :, None, :]
            ok = (f[None, None, :] < rng[who, :, None] - 0.5 * self.seen_voxel).reshape(
                who.size, -1
            )
            keys = self._voxel_keys(pts.reshape(who.size, -1, 3))
            own = self._voxel_keys(pos[who])
            for j, i in enumerate(who):
                seen = self._seen_at[i]
                seen.update(dict.fromkeys(np.unique(keys[j][ok[j]]).tolist(), self._t))
                seen[int(own[j])] = self._t
                if len(seen) > 4096:  # forget what fell out of the memory
                    old = self._t - self.memory_steps
                    self._seen_at[i] = {k: c for k, c in seen.items() if c >= old}
        self._t += 1

    def _voxel_keys(self, p: np.ndarray) -> np.ndarray:
        v = np.floor(np.asarray(p) / self.seen_voxel).astype(np.int64) + (1 << 16)
        return v[..., 0] + (v[..., 1] << 17) + (v[..., 2] << 34)

    def _seen(self, rows: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """(k, ...) bool: points (k, ..., 3) of UAVs ``rows`` in space their rays have seen
        free (or they flew through) within the memory (the last ``memory_steps`` steps)."""
        out = np.zeros(pts.shape[:-1], dtype=bool)
        old = self._t - self.memory_steps
        for j, i in enumerate(rows):
            seen = self._seen_at[i]
            keys = self._voxel_keys(pts[j]).ravel().tolist()
            out[j] = np.fromiter(
                (seen.get(k, old - 1) >= old for k in keys), bool, len(keys)
            ).reshape(out.shape[1:])
        return out

    def observe(self, obs: np.ndarray, pos_m: np.ndarray, active: np.ndarray) -> None:
        """This step's readings of the flying UAVs into the memory, their positions into the
        visit trail."""
        obs = np.asarray(obs)
        if self._hits.shape[0] != obs.shape[0]:
            raise ValueError(
                f"memplan was reset for {self._hits.shape[0]} UAVs, got {obs.shape[0]} rows"
            )
        act = np.flatnonzero(active)
        pos = np.asarray(pos_m, dtype=np.float64)
        self.remember(obs, pos, act)
        self._trail[act, (self._t - 1) % self._trail.shape[1]] = pos[act]

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        sim = self._sim if sim is None else sim
        if sim is None:
            raise RuntimeError("memplan needs the UAVs' positions: call reset(sim) first")
        return self.plan(
            obs, sim.pos, sim.goal, sim.active, sim.world.bounds_m, sim.config.arrival_radius_m
        )

    def plan(
        self,
        obs: np.ndarray,
        pos_m: np.ndarray,
        goal_m: np.ndarray,
        active: np.ndarray,
        bounds_m=None,
        arrival_radius_m: float = 2.0,
        observe: bool = True,
    ) -> np.ndarray:
        """Actions (n, 2) of ``n`` UAVs from their observations (n, obs_dim), positions and goals
        (n, 3, world frame, m), which of them fly (n,) bool, the geofence box ``bounds_m`` =
        (lo (3,), hi (3,)) or None, and the arrival radius. Call :meth:`reset_n` (or
        :meth:`reset`) first. Each call first adds the readings to the memory (:meth:`observe`);
        ``observe=False`` when that was done for this step already (the shield plans only for
        the UAVs whose proposal failed). Rows that do not fly get 0."""
        obs = np.asarray(obs)
        n = obs.shape[0]
        out = np.zeros((n, 2))
        act = np.flatnonzero(active)
        pos = np.asarray(pos_m, dtype=np.float64)
        goal = np.asarray(goal_m, dtype=np.float64)
        if observe:
            self.observe(obs, pos, active)
        s = self.spec
        if act.size == 0:
            return out
        heading = obs[act, 0].astype(np.float64) * np.pi
        climb = obs[act, 1].astype(np.float64) * np.pi
        pts, first = rollout_primitives(
            pos[act], heading, climb, self._dyaw, self._pitch, self.horizon, s
        )
        k, H, m = pts.shape[:3]
        clouds = [self._hits[i][self._valid[i]] for i in act]
        clr = self._fenced_clearance(clouds, pos[act], pts, bounds_m)
        safe, t_bad, t_goal, reaches, dg_end = primitive_outcomes(
            clr, pts, goal[act], self.margin, arrival_radius_m
        )
        cost = dg_end + self.unseen_cost * self._unseen(pts, pos[act], heading)
        cost = cost + self.clear_weight * np.maximum(0.0, self.clear_pref - clr.min(axis=1))
        if self.visit_weight > 0.0:
            cost = cost + self.visit_weight * self._visits(act, pts[:, -1])
        cost = np.where(reaches, -1e3 + t_goal, cost)
        cost = np.where(safe, cost, np.inf)
        if self.loiter:
            ok = self._loiter_ok(bounds_m, clouds, pos[act], pts, cost, act)
            cost = cost + self.no_loiter_cost * ~ok
        # none safe: the one that stays safe longest, then the one keeping farthest away
        fallback = -(t_bad * 1e4) - 10.0 * np.clip(clr.min(axis=1), -5.0, 5.0) + 0.01 * dg_end
        j = np.where(safe.any(axis=1), cost.argmin(axis=1), fallback.argmin(axis=1))
        out[act] = first[np.arange(act.size), j]
        return np.clip(out, -1.0, 1.0)

    def check(
        self,
        proposal: np.ndarray,
        obs: np.ndarray,
        pos_m: np.ndarray,
        active: np.ndarray,
        bounds_m=None,
        goal_m=None,
        arrival_radius_m: float = 2.0,
    ) -> np.ndarray:
        """(n,) bool: is each UAV's ``proposal`` (n, 2) action safe against its memory?

        The safety shield of a learned policy (:class:`ShieldedPolicy`; ``mardpg fly --shield``):
        the proposal is flown for one step and its heading and climb then held for the
        horizon; it passes when that path keeps ``margin_m`` from every remembered hit, stays
        in the geofence and either reaches the goal ``goal_m`` (n, 3) first or leaves a clear
        turning circle at its end (the test memplan applies to its own choice; with
        ``seen_frac`` > 0 the circle must lie in seen-free space). Without ``goal_m`` nothing
        counts as arrived. Call after :meth:`observe` (or :meth:`plan`) of the same step,
        which stored the readings. Rows that do not fly pass."""
        s = self.spec
        prop = np.asarray(proposal, dtype=np.float64)
        obs = np.asarray(obs)
        ok = np.ones(prop.shape[0], dtype=bool)
        act = np.flatnonzero(active)
        if act.size == 0:
            return ok
        pos = np.asarray(pos_m, dtype=np.float64)
        if not np.all(np.isfinite(prop[act])):
            ok[act] = False
            return ok
        p, h, c = pos[act], obs[act, 0].astype(np.float64) * np.pi, obs[act, 1] * np.pi
        a = np.clip(prop[act], -1.0, 1.0)
        pts = np.empty((act.size, self.horizon, 1, 3))
        for t in range(self.horizon):
            p, h, c = step_kinematics(p, h, c, a if t == 0 else np.zeros_like(a), s)
            pts[:, t, 0] = p
        clouds = [self._hits[i][self._valid[i]] for i in act]
        clr = self._fenced_clearance(clouds, pos[act], pts, bounds_m)
        goal = np.full((act.size, 3), np.inf) if goal_m is None else np.asarray(goal_m)[act]
        good, _, _, reaches, _ = primitive_outcomes(
            clr, pts, goal.astype(np.float64), self.margin, arrival_radius_m
        )
        good, reaches = good[:, 0], reaches[:, 0]
        if self.loiter:
            good &= reaches | self._circle_clear(bounds_m, clouds, pos[act], pts, act)[:, 0]
        ok[act] = good
        return ok

    def _clearance(self, clouds: list, pos: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Clearance (distance − R) of points (k, P, m, 3) from each UAV's remembered hits
        (one hit kept per 0.2 m voxel, so within 0.35 m; hits farther than the primitives'
        reach + ``clear_pref_m`` + R + 2 m are left out: they cannot change a decision)."""
        s = self.spec
        k = pts.shape[0]
        out = np.full(pts.shape[:3], np.inf)
        cap = self.clear_pref + s.uav_radius_m + 2.0
        reach = np.linalg.norm(pts - pos[:, None, None, :], axis=-1).max() + cap
        for row in range(k):
            cloud = clouds[row]
            cloud = cloud[np.linalg.norm(cloud - pos[row], axis=1) <= reach]
            if cloud.size == 0:
                continue
            # hits repeat step after step on the same surface: one per 0.2 m voxel is enough
            _, first = np.unique(np.floor(cloud / 0.2).astype(np.int64), axis=0, return_index=True)
            cloud = cloud[first]
            q = pts[row].reshape(-1, 3)
            d2 = (q * q).sum(1)[:, None] + (cloud * cloud).sum(1)[None, :] - 2.0 * (q @ cloud.T)
            out[row] = np.sqrt(np.maximum(d2.min(axis=1), 0.0)).reshape(pts.shape[1:3])
        return out - s.uav_radius_m

    def _loiter_ok(self, bounds_m, clouds, pos, pts, cost, rows, top: int = 8) -> np.ndarray:
        """(k, m): the primitive is among the ``top`` cheapest and leaves a clear turning
        circle at its end (the rest count as not clear: checking all costs 3× the planning)."""
        k, H, m = pts.shape[:3]
        best = np.argsort(cost, axis=1)[:, : min(top, m)]  # (k, T)
        sel = np.take_along_axis(pts, best[:, None, :, None], axis=2)  # (k, H, T, 3)
        ok_t = self._circle_clear(bounds_m, clouds, pos, sel, rows)
        ok = np.zeros((k, m), dtype=bool)
        np.put_along_axis(ok, best, ok_t, axis=1)
        return ok

    def _fenced_clearance(self, clouds: list, pos: np.ndarray, pts: np.ndarray, bounds_m):
        """:meth:`_clearance` of points (k, P, m, 3), −1 where a point leaves the geofence."""
        return np.where(in_box(pts, bounds_m), self._clearance(clouds, pos, pts), -1.0)

    def _circle_clear(self, bounds_m, clouds: list, pos: np.ndarray, pts: np.ndarray, rows):
        """(k, m) bool: a level turning circle (left or right) at the end of each path
        (k, H, m, 3) of UAVs ``rows`` keeps ``margin_m`` from the remembered hits, stays in the
        geofence and, with ``seen_frac`` > 0, lies that much in seen-free space."""
        circ = self._loiter_points(pts, pos)  # (k, 2, L, m, 3)
        k, _, L, m = circ.shape[:4]
        lc = self._fenced_clearance(clouds, pos, circ.reshape(k, 2 * L, m, 3), bounds_m)
        ok = lc.reshape(k, 2, L, m).min(axis=2) >= self.margin
        if self.seen_frac > 0.0:
            ok &= self._seen(rows, circ).mean(axis=2) >= self.seen_frac
        return ok.any(axis=1)

    def shield(
        self, proposal, obs, pos_m, goal_m, active, bounds_m=None, arrival_radius_m: float = 2.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """One shielded step: store the readings, :meth:`check` the ``proposal`` (n, 2) and
        plan only for the flying UAVs whose proposal failed. Returns (actions (n, 2), vetoed
        (n,) bool)."""
        self.observe(obs, pos_m, active)
        veto = np.asarray(active, dtype=bool) & ~self.check(
            proposal, obs, pos_m, active, bounds_m, goal_m, arrival_radius_m
        )
        planned = self.plan(obs, pos_m, goal_m, veto, bounds_m, arrival_radius_m, observe=False)
        own = np.clip(np.asarray(proposal, dtype=np.float64), -1.0, 1.0)
        return np.where(veto[:, None], planned, own), veto

    def _loiter_points(self, pts: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Level turning circles, left and right at the steering limit, from each primitive's
        end: (k, 2, L, m, 3). A constant-speed UAV can always hold such a circle, so a
        primitive whose end leaves one clear never paints the UAV into a corner."""
        s = self.spec
        end = pts[:, -1]
        prev = pts[:, -2] if pts.shape[1] > 1 else np.broadcast_to(pos[:, None], end.shape)
        he = np.arctan2(end[..., 1] - prev[..., 1], end[..., 0] - prev[..., 0])  # (k, m)
        r = s.step_length_m / (2.0 * np.sin(s.max_steer_rad / 2.0))
        L = int(np.ceil(2 * np.pi / s.max_steer_rad))
        j = np.arange(1, L + 1)[:, None, None] * s.max_steer_rad  # (L, 1, 1)
        out = np.empty((pts.shape[0], 2, L) + end.shape[1:])
        for side, sg in enumerate((1.0, -1.0)):
            cx = end[..., 0] - sg * r * np.sin(he)
            cy = end[..., 1] + sg * r * np.cos(he)
            phi0 = he - sg * np.pi / 2
            ang = phi0[:, None] + sg * j[None, :, :, 0]  # (k, L, m)
            out[:, side, :, :, 0] = cx[:, None] + r * np.cos(ang)
            out[:, side, :, :, 1] = cy[:, None] + r * np.sin(ang)
            out[:, side, :, :, 2] = end[:, None, :, 2]
        return out

    def _visits(self, act: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(k, m) how often each UAV has already been near each end point (Gaussian count
        over its own trail): the tabu term that walks it out of a dead end."""
        tr = self._trail[act, : min(self._t, self._trail.shape[1])]  # (k, T, 3)
        d2 = ((ends[:, :, None, :] - tr[:, None, :, :]) ** 2).sum(-1)  # (k, m, T)
        return np.nansum(np.exp(-0.5 * d2 / self.visit_radius**2), axis=-1)

    def _unseen(self, pts: np.ndarray, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Fraction of each primitive's points (k, H, m, 3) outside the current fan (k, m)."""
        v = pts - pos[:, None, None, :]
        yaw = np.arctan2(v[..., 1], v[..., 0]) - heading[:, None, None]
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        pitch = np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))
        out = (np.abs(yaw) > self._fan_yaw) | (np.abs(pitch) > self._fan_pitch)
        return out.mean(axis=1)


class ShieldedPolicy:
    """A learned policy flying under memplan's safety shield (in the simulator).

    Every step the inner policy proposes; memplan (fed the same readings) checks the proposal
    against its remembered hits (:meth:`MemoryPlannerPolicy.check`) and, where it fails,
    flies its own choice instead. The onboard equivalent is ``mardpg fly --shield``.
    ``vetoes`` / ``decisions`` count since :meth:`reset`."""

    def __init__(self, inner, planner: MemoryPlannerPolicy | None = None) -> None:
        self.inner = inner
        self.spec = getattr(inner, "spec", DEFAULT_SPEC)
        self.planner = (
            planner if planner is not None else MemoryPlannerPolicy(self.spec, **SHIELD_PLANNER)
        )
        self.name = f"{getattr(inner, 'name', 'policy')}+shield"
        self.vetoes = self.decisions = 0

    def reset(self, sim) -> None:
        self.inner.reset(sim)
        self.planner.reset(sim)
        self.vetoes = self.decisions = 0

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        sim = self.planner._sim if sim is None else sim
        proposal = np.asarray(self.inner.act(obs, sim), dtype=np.float64)
        a, veto = self.planner.shield(
            proposal,
            obs,
            sim.pos,
            sim.goal,
            sim.active,
            sim.world.bounds_m,
            sim.config.arrival_radius_m,
        )
        self.vetoes += int(veto.sum())
        self.decisions += int(sim.active.sum())
        return a
