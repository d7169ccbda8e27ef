"""Multi-UAV simulation core: numpy state over agents, one world, one batched ray test per step.

Used directly by the evaluation harness and the batched collector, and wrapped
by the PettingZoo env. Per step, for the agents still flying:

1. equation (1) kinematics (:func:`mardpg_core.spec.step_kinematics`);
2. clearance ``d_min`` = min over obstacles (signed distance − R), floor and
   ceiling (z − R, height − z − R) and other flying UAVs (distance − 2R);
3. events: collided if ``d_min < 0`` or the UAV left the world box; arrived if
   within ``arrival_radius_m`` of its goal; trapped at the time limit;
4. all rangefinder rays of all flying UAVs in one ``rayTestBatch``;
5. reward (4): r = δ1·α·(d_{t−1} − d_t) + δ2·(−λ·exp(−σ·d_min)) + δ3·r_free·[forward ray
   reads no hit] + δ4·r_step, plus the optional terminal extras ``arrival_bonus``
   and ``collision_penalty`` (0 by default: the paper's reward has none).

Finished UAVs are removed from the world (their bodies parked out of reach): an
arrived UAV lands, a collided one is down.

Vehicle response (``SimConfig.response``, default ``"none"`` = equation (1) exactly): with a
:mod:`mardpg_sim.vehicle` preset, or ``"random"`` (parameters drawn per episode and UAV from
:data:`mardpg_sim.vehicle.RANDOM_RANGES`), step 1 becomes what an autopilot does with the
runtime's setpoint. The action turns the vehicle's *measured* heading and flight-path climb
(ϑ_cmd = ϑ + ρ, φ_cmd = clip(φ + τ)), the setpoint v·dir(ϑ_cmd, φ_cmd) with yaw ϑ_cmd reaches
the vehicle ``latency_s`` after the decision, and the vehicle flies it through the response
model for one decision period (``response_substeps`` steps; it starts hovering). Heading in
the observation and the rays then follow the vehicle's actual yaw, climb its flight path.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mardpg_core.frames import heading_to_yaw_ned, ned_to_sim, velocity_ned, yaw_ned_to_heading
from mardpg_core.spec import (
    DEFAULT_SPEC,
    Spec,
    add_range_noise,
    beam_directions,
    observation_unchecked,
    ray_directions_body,
    ray_directions_world,
    validate_action,
    wrap_angle,
)

from .density import check_density, volume_fraction
from .vehicle import RESPONSE_NAMES, ResponseParams, climb_rad, preset, response_step
from .world import RAY_CULL_MARGIN_M, RAY_START_RADII, SCENES, World, WorldConfig, resolve_scene

_KERNELS = None  # (step_before_cast, step_after_cast), loaded with the first step


def _load_kernels() -> None:
    """Import the compiled step (numba: loaded with the first simulator, not on import)."""
    global _KERNELS
    from ._step_kernel import step_after_cast, step_before_cast

    _KERNELS = (step_before_cast, step_after_cast)


RESPONSE_CHOICES = ("none", "random") + RESPONSE_NAMES

EVENT_NONE, EVENT_ARRIVED, EVENT_COLLIDED, EVENT_TRAPPED = 0, 1, 2, 3
EVENT_NAMES = (None, "arrived", "collided", "trapped")
HIT_NONE, HIT_OBSTACLE, HIT_UAV, HIT_BOUNDS = 0, 1, 2, 3
"""What a collided UAV hit (``MultiUAVSim.hit``): an obstacle (the floor and ceiling included),
another UAV, or the world box's side (it left the world)."""


@dataclass(frozen=True)
class RewardConfig:
    """Reward (4) with the paper's constants (Section VI.A) as defaults."""

    alpha: float = 3.0
    """Transfer reward scale α (2)."""
    lam: float = 5.0
    """Collision penalty scale λ (3)."""
    sigma: float = 15.0
    """Collision penalty decay σ (3), 1/m."""
    r_free: float = 0.1
    """Free-space reward when the forward rangefinder detects nothing."""
    r_step: float = -0.6
    """Per-step penalty."""
    delta: tuple[float, float, float, float] = (0.45, 0.3, 0.15, 0.1)
    """Scale factors δ1..δ4 of (4)."""
    arrival_bonus: float = 0.0
    """Extra (not in the paper): added once on arrival."""
    collision_penalty: float = 0.0
    """Extra (not in the paper): added once on collision (use a negative value)."""


@dataclass(frozen=True)
class SimConfig:
    scene: str = "pillars"
    """pillars | cylinders | forest | rings | all (a random family per episode)."""
    density: float = 0.2
    """Obstacle density in [0, 0.5] on ``density_scale`` (:mod:`mardpg_sim.density`)."""
    density_scale: str = "paper"
    """paper: the paper's density axis (calibrated on ORCA-3D) | volume: occupied volume
    fraction."""
    uavs: int = 5
    range_sigma: float = 0.0
    """Gaussian rangefinder noise σ, m (clipped to the valid range)."""
    max_steps: int = 400
    """Time limit, steps (40 s at 10 Hz); UAVs still flying then are trapped."""
    arrival_radius_m: float = 2.0
    spec: Spec = DEFAULT_SPEC
    reward: RewardConfig = RewardConfig()
    world: WorldConfig = WorldConfig()
    obstacles: tuple | None = None
    """Custom world: obstacle dicts (with ``starts`` and ``goals``) instead of a generated one."""
    starts: tuple | None = None
    goals: tuple | None = None
    response: str = "none"
    """Vehicle response: none (equation (1)) | random (per episode and UAV) | a preset of
    :data:`mardpg_sim.vehicle.PRESETS` (ideal, px4, arducopter, lag03)."""
    action_latency_s: float = 0.0
    """With a fixed preset: setpoint latency, s, in [0, step_dt_s] (random draws its own)."""
    response_substeps: int = 5
    """Physics steps of the response model per decision period."""

    def __post_init__(self) -> None:
        if self.scene not in SCENES + ("all", "custom"):
            raise ValueError(f"scene must be one of {SCENES + ('all',)}, got {self.scene!r}")
        check_density(self.density, self.density_scale)
        if not isinstance(self.uavs, (int, np.integer)) or self.uavs < 1:
            raise ValueError(f"uavs must be an integer >= 1, got {self.uavs!r}")
        if not (np.isfinite(self.range_sigma) and self.range_sigma >= 0):
            raise ValueError(f"range_sigma must be >= 0, got {self.range_sigma!r}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")
        if (self.obstacles is None) != (self.starts is None) or (self.starts is None) != (
            self.goals is None
        ):
            raise ValueError("a custom world needs obstacles, starts and goals together")
        if self.response not in RESPONSE_CHOICES:
            raise ValueError(
                f"response must be one of {', '.join(RESPONSE_CHOICES)}, got {self.response!r}"
            )
        if not (
            np.isfinite(self.action_latency_s)
            and 0.0 <= self.action_latency_s <= self.spec.step_dt_s
        ):
            raise ValueError(
                f"action_latency_s must be in [0, {self.spec.step_dt_s}] s (one decision period), "
                f"got {self.action_latency_s!r}"
            )
        if not isinstance(self.response_substeps, (int, np.integer)) or self.response_substeps < 1:
            raise ValueError(
                f"response_substeps must be an integer >= 1, got {self.response_substeps!r}"
            )
        if self.starts is not None and len(self.starts) != self.uavs:
            raise ValueError(f"custom starts has {len(self.starts)} entries, uavs is {self.uavs}")

    def replace(self, **kw) -> SimConfig:
        return dataclasses.replace(self, **kw)

    @property
    def volume_fraction(self) -> float:
        """The occupied volume fraction the generator is asked for."""
        return volume_fraction(self.density, self.density_scale)


class MultiUAVSim:
    """See module docstring and docs/CORE_API.md."""

    def __init__(self, config: SimConfig = SimConfig()):
        self.config = config
        self.spec = config.spec
        self.n_uavs = config.uavs
        self.world: World | None = None
        self._rng = np.random.default_rng(0)
        self._noise_rng = np.random.default_rng(0)
        self._fwd_ray = self._forward_ray_index()
        self.response = None  # vehicle response parameters of the episode (SimConfig.response)
        body = ray_directions_body(self.spec)  # (n_rays, 3) level body frame
        self._body_cols = (body[:, 0].copy(), body[:, 1].copy(), body[:, 2].copy())
        s, rc = self.spec, config.reward
        self._uav_reach = s.range_max_m + s.uav_radius_m + RAY_CULL_MARGIN_M
        self._no_action = np.zeros((self.n_uavs, 2))
        # the compiled step's constants (mardpg_sim._step_kernel)
        r0 = s.uav_radius_m * RAY_START_RADII  # World.cast_groups' ray start
        self._c_before = np.array(
            [s.max_steer_rad, s.max_climb_rad, s.step_length_m, r0, s.range_max_m]
        )
        d1, d2, d3, d4 = rc.delta
        self._c_after = np.array(
            [s.uav_radius_m, config.arrival_radius_m, s.range_max_m, s.goal_dist_scale_m,
             s.goal_dist_clip, rc.alpha, rc.lam, rc.sigma, rc.r_free, d1, d2, d3,
             d4 * rc.r_step, rc.arrival_bonus, rc.collision_penalty]
        )  # fmt: skip

    def _forward_ray_index(self) -> int:
        s = self.spec
        rows = list(s.ray_pitch_deg)
        cols = list(s.ray_yaw_deg)
        r = int(np.argmin(np.abs(rows)))
        c = int(np.argmin(np.abs(cols)))
        return r * len(cols) + c

    # -- episode ---------------------------------------------------------------------
    def reset(self, seed: int) -> np.ndarray:
        cfg = self.config
        rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng([seed, 1])
        # the next world reuses this one's Bullet client (emptied): no disconnect + connect
        client = self.world.release_client() if self.world is not None else None
        if cfg.obstacles is not None:
            self.scene = "custom"
            self.world = World(
                list(cfg.obstacles),
                np.asarray(cfg.starts),
                np.asarray(cfg.goals),
                scene="custom",
                spec=self.spec,
                cfg=cfg.world,
                client=client,
            )
        else:
            self.scene = resolve_scene(cfg.scene, rng)
            self.world = World.generate(
                self.scene, cfg.volume_fraction, cfg.uavs, rng, self.spec, cfg.world, client
            )
        n = self.n_uavs
        self.start = self.world.starts.copy()
        self.goal = self.world.goals.copy()
        self.pos = self.start.copy()
        d = self.goal - self.start
        self.heading = np.arctan2(d[:, 1], d[:, 0])  # initially facing the goal
        self.climb = np.zeros(n)
        self.active = np.ones(n, dtype=bool)
        self.outcome = np.zeros(n, dtype=np.int8)
        self.hit = np.zeros(n, dtype=np.int8)
        self.path_length_m = np.zeros(n)
        self.t = 0
        self.dist_goal = np.linalg.norm(self.goal - self.pos, axis=1)
        self.world.set_uav_positions(self.pos, self.active)
        self._reset_response(seed)
        b = self.world.bounds_m
        self._fence = (
            (np.full(3, -np.inf), np.full(3, np.inf))
            if b is None
            else tuple(np.array(v, dtype=np.float64).reshape(3) for v in b)
        )
        self.ranges_m = np.full((n, self.spec.n_rays), self.spec.range_max_m)
        self.ray_dirs = np.empty((n, self.spec.n_rays, 3))
        self._sense(self.active)
        self.obs = self._observe()
        return self.obs.copy()

    def _reset_response(self, seed: int) -> None:
        """Vehicle state and this episode's response parameters (``response`` != none)."""
        cfg = self.config
        self.response = None
        if cfg.response == "none":
            return
        n = self.n_uavs
        if cfg.response == "random":
            # its own stream: the same worlds with and without randomised vehicles
            self.response = ResponseParams.sample(np.random.default_rng([seed, 2]), n)
        else:
            self.response = ResponseParams(
                preset(cfg.response).replace(latency_s=cfg.action_latency_s), n
            )
        self.vel_ned = np.zeros((n, 3))  # hovering at the start
        self.yaw_ned = np.asarray(heading_to_yaw_ned(self.heading), dtype=np.float64).reshape(n)
        self.yaw_rate = np.zeros(n)
        self.sp_vel_ned = np.zeros((n, 3))
        self.sp_yaw_ned = self.yaw_ned.copy()

    def _respond(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One decision period through the vehicle response: (pos', heading', climb')."""
        s, p = self.spec, self.response
        a = validate_action(action)
        h_cmd = wrap_angle(self.heading + a[:, 0] * s.max_steer_rad)
        c_cmd = np.clip(self.climb + a[:, 1] * s.max_steer_rad, -s.max_climb_rad, s.max_climb_rad)
        new_sp = velocity_ned(h_cmd, c_cmd, s.speed_m_s)
        new_yaw_sp = np.asarray(heading_to_yaw_ned(h_cmd), dtype=np.float64)
        k = int(self.config.response_substeps)
        dt = s.step_dt_s / k
        # finished UAVs keep their state: step only the flying ones
        idx = np.flatnonzero(self.active)
        pk = p if idx.size == self.n_uavs else p.subset(idx)
        vel, yaw, rate = self.vel_ned[idx], self.yaw_ned[idx], self.yaw_rate[idx]
        old_sp, old_ysp = self.sp_vel_ned[idx], self.sp_yaw_ned[idx]
        sp_new, ysp_new = new_sp[idx], new_yaw_sp[idx]
        disp_ned = np.zeros((idx.size, 3))
        for j in range(k):
            late = (j * dt) < pk.latency_s - 1e-12  # the new setpoint has not arrived yet
            if late.any():
                sp, ysp = np.where(late[:, None], old_sp, sp_new), np.where(late, old_ysp, ysp_new)
            else:
                sp, ysp = sp_new, ysp_new
            vel, yaw, rate, _acc = response_step(pk, vel, yaw, rate, sp, ysp, dt)
            disp_ned += vel * dt
        self.vel_ned[idx], self.yaw_ned[idx], self.yaw_rate[idx] = vel, yaw, rate
        self.sp_vel_ned[idx], self.sp_yaw_ned[idx] = sp_new, ysp_new
        pos = self.pos.copy()
        pos[idx] += ned_to_sim(disp_ned)
        heading = np.asarray(yaw_ned_to_heading(self.yaw_ned), dtype=np.float64)
        climb = np.where(
            np.linalg.norm(self.vel_ned, axis=1) > 1e-6, climb_rad(self.vel_ned), self.climb
        )
        return pos, heading, climb

    @property
    def all_done(self) -> bool:
        return not self.active.any()

    def _sense(self, who: np.ndarray) -> None:
        """Cast the rays of the UAVs in ``who`` from their present pose (the others keep their
        readings and ray directions)."""
        idx = np.flatnonzero(who)
        dirs = self.ray_dirs.copy()
        dirs[idx] = ray_directions_world(self.heading[idx], self.spec)
        self._cast(dirs, who, idx.size == self.n_uavs)

    def _cast(self, dirs, who, everyone, segments=None, nearest_uav=None) -> None:
        """Ranges of the UAVs in ``who`` along their rays ``dirs`` (n, r, 3) into
        ``self.ranges_m`` (the others keep their readings); ``segments``: their Bullet ray
        segments (start, end), r per UAV in order, and ``nearest_uav`` (n,) each UAV's distance
        to the nearest other flying one, where the step has them."""
        near = None if nearest_uav is None else nearest_uav <= self._uav_reach
        world = self.world
        if self.spec.ray_cone_half_angle_deg > 0.0:  # cone beams: nearest hit of each bundle
            idx = np.flatnonzero(who)
            self.ranges_m[idx] = self._cast_beams(dirs[idx], idx)
        elif everyone:  # no gathers
            self.ranges_m = world.cast_groups(self.pos, dirs, None, near, segments)
        else:
            idx = np.flatnonzero(who)
            self.ranges_m[idx] = world.cast_groups(
                self.pos[idx], dirs[idx], idx, None if near is None else near[idx], segments
            )
        self.ray_dirs = dirs

    def _cast_beams(self, dirs: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """(k, n_rays) beam readings: :func:`beam_directions` sub-rays, one batch, min per beam."""
        sub = beam_directions(dirs, self.spec)  # (k, r, s, 3)
        k, r, n_sub = sub.shape[:3]
        origins = np.broadcast_to(self.pos[idx][:, None, None, :], sub.shape).reshape(-1, 3)
        owner = np.broadcast_to(idx[:, None, None], (k, r, n_sub)).reshape(-1)
        hits = self.world.cast_rays(origins, sub.reshape(-1, 3), owner)
        return hits.reshape(k, r, n_sub).min(axis=-1)

    def _observe(self) -> np.ndarray:
        ranges = add_range_noise(self.ranges_m, self.config.range_sigma, self._noise_rng, self.spec)
        # build_observation's arithmetic; its checks hold by construction (finite state from
        # validated actions, ranges from cast_rays or clipped noise)
        return observation_unchecked(
            self.heading, self.climb, ranges, self.pos, self.goal, self.spec
        )

    def clearance(self) -> np.ndarray:
        """(n,) d_min of each UAV: obstacles, floor/ceiling and other flying UAVs, minus radii."""
        R = self.spec.uav_radius_m
        d = self.world.clearance_m(self.pos) - R
        act = np.flatnonzero(self.active)
        if act.size > 1:
            pa = self.pos[act]
            diff = pa[:, None, :] - pa[None, :, :]
            d2 = np.einsum("ijk,ijk->ij", diff, diff)
            d2.flat[:: act.size + 1] = np.inf
            d[act] = np.minimum(d[act], np.sqrt(d2.min(axis=1)) - 2 * R)
        return d

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self.world is None:
            raise RuntimeError("call reset(seed) before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.n_uavs, 2):
            raise ValueError(f"action must have shape ({self.n_uavs}, 2), got {a.shape}")
        if self.response is None:  # equation (1), in the compiled step
            reward, event = self._advance(np.ascontiguousarray(a), None, None)
        else:
            if not self.active.all():
                a = np.where(self.active[:, None], a, 0.0)  # finished agents' rows are ignored
            reward, event = self._advance(None, self._respond(a), None)
        return self.obs.copy(), reward, event, ~self.active

    def advance(
        self,
        new_pos: np.ndarray,
        new_heading: np.ndarray,
        new_climb: np.ndarray,
        time_up: bool | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Put the flying UAVs at ``new_pos`` (n, 3) / ``new_heading``, ``new_climb`` (n,) and
        evaluate clearance, events, rays, reward and the next observation (``self.obs``).

        :meth:`step` is equation (1) followed by this; the HIL bridge calls it directly with the
        vehicles' positions. ``time_up`` overrides the time-limit test (default ``t >= max_steps``).
        Returns (reward (n,), event (n,)).
        """
        n = self.n_uavs
        given = (
            np.array(new_pos, dtype=np.float64).reshape(n, 3),
            np.array(new_heading, dtype=np.float64).reshape(n),
            np.array(new_climb, dtype=np.float64).reshape(n),
        )
        return self._advance(None, given, time_up)

    def _advance(self, action, given, time_up):
        """One step of the flying UAVs, to equation (1)'s state from ``action`` (n, 2) or to
        ``given`` = (pos, heading, climb): the two compiled halves (:mod:`._step_kernel`)
        around the ray cast. Returns (reward (n,), event (n,))."""
        if _KERNELS is None:
            _load_kernels()
        step_before_cast, step_after_cast = _KERNELS
        n, r = self.n_uavs, self.spec.n_rays
        was = self.active  # replaced below, never written in place
        everyone = bool(was.all())
        gp, gh, gc = (self.pos, self.heading, self.climb) if given is None else given
        pos, heading, climb = np.empty((n, 3)), np.empty(n), np.empty(n)
        new_dist, nearest, inside = np.empty(n), np.empty(n), np.empty(n, dtype=bool)
        dirs, start, end = np.empty((n, r, 3)), np.empty((n * r, 3)), np.empty((n * r, 3))
        state = (self.pos, self.heading, self.climb, was, everyone, self.goal) + self._fence
        out = (pos, heading, climb, self.path_length_m, new_dist, inside, nearest, dirs)
        a = self._no_action if action is None else action
        fixed = self._body_cols + (self.ray_dirs, self._c_before)
        k = step_before_cast(a, action is not None, gp, gh, gc, *state, *fixed, *out, start, end)
        if k < 0:  # a flying UAV's action is NaN or outside [-1, 1]
            a = validate_action(np.where(was[:, None], a, 0.0))  # raises, or clips within 1e-6
            k = step_before_cast(a, True, gp, gh, gc, *state, *fixed, *out, start, end)
        self.pos, self.heading, self.climb = pos, heading, climb
        self.t += 1
        # rays of everyone who flew this step (their final observation too)
        self.world.set_uav_positions(pos, was)
        if k:
            self._cast(dirs, was, everyone, (start[: k * r], end[: k * r]), nearest)
        else:
            self.ray_dirs = dirs
        cfg = self.config
        obs_ranges = add_range_noise(self.ranges_m, cfg.range_sigma, self._noise_rng, self.spec)
        tu = bool((self.t >= cfg.max_steps) if time_up is None else time_up)
        reward, event = np.empty(n), np.empty(n, dtype=np.int8)
        active, obs = np.empty(n, dtype=bool), np.empty((n, self.spec.obs_dim), dtype=np.float32)
        step_after_cast(
            pos, self.goal, heading, climb, self.ranges_m, obs_ranges,
            self.world.clearance_m(pos), nearest, inside, new_dist, self.dist_goal, was,
            everyone, tu, self._fwd_ray, self._c_after, self.obs,
            reward, event, active, self.outcome, self.hit, obs,
        )  # fmt: skip
        # finished bodies are parked by the next call's set_uav_positions; until then only
        # clearance() reads positions, and it ignores inactive UAVs.
        self.dist_goal, self.active, self.obs = new_dist, active, obs
        return reward, event

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None
