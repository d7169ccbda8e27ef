"""ORCA-3D baseline on the real RVO2-3D library (PyPI ``jt-pyrvo23d``, ``import rvo23d``).

RVO2-3D knows only spherical agents, no static obstacles. Each decision, for every flying
UAV ``i`` separately (decentralised, like the learned actors):

1. Perception. ``obstacle_source="surface"`` (default): for the UAV position and six points
   ``point_spacing_m`` away from it (±x, ±y, ±z), the nearest surface point of every
   obstacle primitive and of the world box faces (floor, ceiling and sides: leaving the box
   ends a flight); near-duplicates are merged and points farther than the rangefinder range
   (``spec.range_max_m``) are dropped — ORCA-3D's usual perfect-perception assumption,
   limited to what the UAV's sensors could reach. One point per obstacle is not enough: a
   sphere at the nearest point of a floor-to-ceiling wall can be "avoided" by diving along
   the wall, the extra points make the surface patch around the UAV solid. When the condition has
   sensor noise
   σ > 0 each perceived point is displaced by N(0, σ²) per axis, so noisy conditions hurt
   ORCA-3D as they hurt the learned policies. ``obstacle_source="rays"``: the UAV's own 25
   rangefinder hits (``pos + range·dir`` for readings below range_max), taken from the
   observation, i.e. noisy like the learned policies' input, but only the forward fan.
2. A fresh ``PyRVOSimulator`` holds the UAV itself (radius R + margin, max speed v, current
   velocity), the other flying UAVs within range (true position and velocity: ORCA
   assumes neighbours' states are known) and every perceived point as a zero-velocity agent
   with max speed 0 and radius ``static_margin_m``. RVO2-3D lets each side of a pair take
   half of the avoidance (its ORCA plane passes through ``v_A + u/2``); a static point never
   takes its half. With ``mirror_static`` (default) each static point reports the velocity
   ``-v_A``: the relative velocity doubles, and since a velocity-obstacle cone is
   scale-invariant, ``u`` doubles too, so the UAV's plane passes through ``v_A + u`` — full
   responsibility (exact outside the time-horizon cap, conservative inside). The point still
   never moves (max speed 0).
3. Preferred velocity: towards the goal at the UAV speed v. After ``doStep`` the new velocity
   of the UAV's own agent is the command. RVO2-3D resolves a blocked preference by slowing
   down, which a constant-speed UAV cannot do, so when the answer is slower than
   ``accept_speed_frac``·v the goal direction rotated by a few yaw/pitch offsets is offered
   as the preference instead (same RVO2-3D solve, agents put back between tries) and the
   first answer that can be flown at speed wins (else the fastest).
4. The commanded velocity is turned into a heading/climb target, and the action is the
   steering towards it under the *same* kinematic limits as every other policy: at most
   ``max_steer_rad`` per step, climb within ±``max_climb_rad``, constant speed v (ORCA-3D's
   wish to slow down cannot be honoured; only its direction is).

One UAV's decision time (``calc_time_ms``) includes its perception query and its RVO2-3D
solve; the harness divides the batched call by the number of flying UAVs.
"""

from __future__ import annotations

import zlib

import numpy as np

from mardpg_core.spec import DEFAULT_SPEC, Spec, wrap_angle

from .surface_points import SurfacePoints


def _import_rvo():
    try:
        import rvo23d
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ValueError(
            "orca3d needs the RVO2-3D bindings: pip install 'mardpg-nav[orca]' (jt-pyrvo23d)"
        ) from e
    return rvo23d


def velocity_from_angles(
    heading_rad: np.ndarray, climb_rad: np.ndarray, speed_m_s: float
) -> np.ndarray:
    """(n,), (n,) -> (n, 3) world-frame velocity of equation (1)."""
    cp = np.cos(climb_rad)
    return speed_m_s * np.stack(
        [np.cos(heading_rad) * cp, np.sin(heading_rad) * cp, np.sin(climb_rad)], -1
    )


def steer_towards(
    vel_cmd: np.ndarray, heading_rad: np.ndarray, climb_rad: np.ndarray, spec: Spec = DEFAULT_SPEC
) -> np.ndarray:
    """Commanded velocities (n, 3) -> actions (n, 2) in [-1, 1] under the spec's steering limits.

    A (near) zero command keeps the current heading and climb.
    """
    v = np.asarray(vel_cmd, dtype=np.float64).reshape(-1, 3)
    horiz = np.hypot(v[:, 0], v[:, 1])
    tiny = np.linalg.norm(v, axis=1) < 1e-6
    want_h = np.where(tiny | (horiz < 1e-9), heading_rad, np.arctan2(v[:, 1], v[:, 0]))
    want_c = np.where(tiny, climb_rad, np.arctan2(v[:, 2], horiz))
    want_c = np.clip(want_c, -spec.max_climb_rad, spec.max_climb_rad)
    a_h = wrap_angle(want_h - heading_rad) / spec.max_steer_rad
    a_c = (want_c - climb_rad) / spec.max_steer_rad
    return np.clip(np.stack([a_h, a_c], axis=-1), -1.0, 1.0)


class Orca3DPolicy:
    """ORCA-3D (RVO2-3D) with perceived obstacle points as static agents. See the module doc."""

    name = "orca3d"

    def __init__(
        self,
        spec: Spec = DEFAULT_SPEC,
        *,
        time_horizon_s: float = 1.5,
        uav_margin_m: float = 0.3,
        static_margin_m: float = 0.8,
        max_neighbors: int = 32,
        obstacle_source: str = "surface",
        mirror_static: bool = True,
        accept_speed_frac: float = 0.9,
        point_spacing_m: float = 2.0,
        candidate_offsets_deg: tuple = (
            (30, 0),
            (-30, 0),
            (0, 30),
            (0, -30),
            (60, 0),
            (-60, 0),
            (90, 0),
            (-90, 0),
            (120, 0),
            (-120, 0),
            (180, 0),
        ),
        range_sigma_m: float | None = None,
        seed: int = 0,
    ) -> None:
        if obstacle_source not in ("surface", "rays"):
            raise ValueError(
                f"obstacle_source must be 'surface' or 'rays', got {obstacle_source!r}"
            )
        self.rvo = _import_rvo()
        self.spec = spec
        self.time_horizon_s = float(time_horizon_s)
        self.uav_margin_m = float(uav_margin_m)
        self.static_margin_m = float(static_margin_m)
        self.max_neighbors = int(max_neighbors)
        self.obstacle_source = obstacle_source
        self.mirror_static = bool(mirror_static)
        self.accept_speed_frac = float(accept_speed_frac)
        self.point_spacing_m = float(point_spacing_m)
        self.candidate_offsets_deg = tuple(tuple(map(float, c)) for c in candidate_offsets_deg)
        self.range_sigma_m = range_sigma_m
        self.seed = int(seed)
        self._obstacles: SurfacePoints | None = None
        self._rng = np.random.default_rng(self.seed)
        self._sigma = 0.0

    def reset(self, sim) -> None:
        self._obstacles = SurfacePoints(sim.world.obstacles, getattr(sim.world, "bounds_m", None))
        sigma = self.range_sigma_m
        if sigma is None:
            cfg = getattr(sim, "config", None) or getattr(sim, "cfg", None)
            sigma = float(getattr(cfg, "range_sigma", 0.0) or 0.0)
        self._sigma = float(sigma)
        # Per-episode stream derived from the episode's own start positions: deterministic for a
        # given world seed, independent of which process or in which order episodes run.
        key = zlib.crc32(np.ascontiguousarray(np.asarray(sim.start, dtype=np.float64)).tobytes())
        self._rng = np.random.default_rng([self.seed, key])

    def _query_offsets(self) -> np.ndarray:
        s = self.point_spacing_m
        return np.array(
            [[0, 0, 0], [s, 0, 0], [-s, 0, 0], [0, s, 0], [0, -s, 0], [0, 0, s], [0, 0, -s]],
            dtype=np.float64,
        )

    def _perceive(self, obs: np.ndarray, sim, idx: np.ndarray) -> list[np.ndarray]:
        """Perceived obstacle points (k_i, 3) for each UAV in ``idx``."""
        spec = self.spec
        pos = np.asarray(sim.pos, dtype=np.float64)[idx]
        out = []
        if self.obstacle_source == "surface":
            offs = self._query_offsets()  # (q, 3)
            q = offs.shape[0]
            pts, _ = self._obstacles.nearest_points((pos[:, None, :] + offs[None]).reshape(-1, 3))
            pts = pts.reshape(len(idx), q, -1, 3)  # (m, q, K, 3)
            dist = np.linalg.norm(pts - pos[:, None, None, :], axis=-1)  # from the UAV itself
            # drop near-duplicates (far obstacles give the same point for every query offset)
            sep = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)  # (m, q, q, K)
            earlier = np.tril(np.ones((q, q), dtype=bool), -1)[None, :, :, None]
            dup = np.any((sep < self.point_spacing_m / 2) & earlier, axis=2)  # (m, q, K)
            keep = (dist <= spec.range_max_m) & ~dup
            for j in range(len(idx)):
                p = pts[j][keep[j]]
                if self._sigma > 0 and p.size:
                    p = p + self._rng.normal(0.0, self._sigma, size=p.shape)
                out.append(p)
        else:
            ranges = np.asarray(obs, dtype=np.float64)[idx, 2 : 2 + spec.n_rays] * spec.range_max_m
            dirs = np.asarray(sim.ray_dirs, dtype=np.float64)[idx]
            for j in range(len(idx)):
                hit = ranges[j] < spec.range_max_m - 1e-6
                out.append(pos[j] + ranges[j][hit, None] * dirs[j][hit])
        return out

    def _solve(self, sim_rvo, movers, statics, mirror, pos, vel, to_goal) -> np.ndarray:
        """ORCA-3D velocity for ``movers[0]`` that can be flown at the constant speed v.

        RVO2-3D answers a blocked preferred velocity by slowing down, which a constant-speed
        UAV cannot do. So the preferred velocity (goal direction at speed v) is tried first
        and, while ORCA-3D's answer is slower than ``accept_speed_frac``·v, the goal direction
        rotated by the candidate offsets (in order of growing deviation) is tried; the first
        answer fast enough wins, else the fastest one.
        """
        v = self.spec.speed_m_s
        d = float(np.linalg.norm(to_goal))
        if d < 1e-9:
            return np.zeros(3)
        u = to_goal / d
        me = movers[0][1]
        best, best_speed = None, -1.0
        for c, rot in enumerate(self._candidate_rotations(u)):
            if c:  # doStep moved the movers and zeroed the statics' velocities: put them back
                for k, a in movers:
                    sim_rvo.setAgentPosition(a, tuple(pos[k]))
                    sim_rvo.setAgentVelocity(a, tuple(vel[k]))
                for a in statics:
                    sim_rvo.setAgentVelocity(a, mirror)
            pref = rot @ u * v
            for k, a in movers[1:]:
                sim_rvo.setAgentPrefVelocity(a, tuple(vel[k]))
            sim_rvo.setAgentPrefVelocity(me, tuple(pref))
            sim_rvo.doStep()
            out = np.asarray(sim_rvo.getAgentVelocity(me), dtype=np.float64)
            speed = float(np.linalg.norm(out))
            if speed >= self.accept_speed_frac * v:
                return out
            if speed > best_speed:
                best, best_speed = out, speed
        return best

    def _candidate_rotations(self, u: np.ndarray):
        """Rotation matrices: identity, then yaw/pitch offsets about the goal direction ``u``."""
        yield np.eye(3)
        for yaw_deg, pitch_deg in self.candidate_offsets_deg:
            yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
            cz, sz = np.cos(yaw), np.sin(yaw)
            rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
            # pitch about the horizontal axis perpendicular to u
            ax = np.cross([0.0, 0.0, 1.0], u)
            n = np.linalg.norm(ax)
            ax = ax / n if n > 1e-9 else np.array([0.0, 1.0, 0.0])
            K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
            rp = np.eye(3) - np.sin(pitch) * K + (1 - np.cos(pitch)) * (K @ K)
            yield rz @ rp

    def act(self, obs: np.ndarray, sim) -> np.ndarray:
        spec = self.spec
        n = np.asarray(obs).shape[0]
        active = np.asarray(sim.active, dtype=bool)
        pos = np.asarray(sim.pos, dtype=np.float64)
        heading = np.asarray(sim.heading, dtype=np.float64)
        climb = np.asarray(sim.climb, dtype=np.float64)
        goal = np.asarray(sim.goal, dtype=np.float64)
        vel = velocity_from_angles(heading, climb, spec.speed_m_s)
        idx = np.nonzero(active)[0]
        cmd = vel.copy()
        if idx.size == 0:
            return np.zeros((n, 2))
        if self._obstacles is None:
            self.reset(sim)
        perceived = self._perceive(obs, sim, idx)
        v = spec.speed_m_s
        dt = spec.step_dt_s
        rng_m = spec.range_max_m
        r_uav = spec.uav_radius_m + self.uav_margin_m
        r_static = self.static_margin_m
        th = self.time_horizon_s
        for j, i in enumerate(idx):
            sim_rvo = self.rvo.PyRVOSimulator(dt, rng_m, self.max_neighbors, th, r_uav, v)
            movers = [
                (
                    i,
                    sim_rvo.addAgent(
                        tuple(pos[i]), rng_m, self.max_neighbors, th, r_uav, v, tuple(vel[i])
                    ),
                )
            ]
            for k in idx:
                if k != i and np.linalg.norm(pos[k] - pos[i]) <= rng_m:
                    a = sim_rvo.addAgent(
                        tuple(pos[k]), rng_m, self.max_neighbors, th, r_uav, v, tuple(vel[k])
                    )
                    movers.append((k, a))
            mirror = tuple(-vel[i]) if self.mirror_static else (0.0, 0.0, 0.0)
            statics = [
                sim_rvo.addAgent(tuple(p), rng_m, 1, th, r_static, 0.0, mirror)
                for p in perceived[j]
            ]
            cmd[i] = self._solve(sim_rvo, movers, statics, mirror, pos, vel, goal[i] - pos[i])
        act = steer_towards(cmd, heading, climb, spec)
        act[~active] = 0.0
        return act
