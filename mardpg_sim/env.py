"""PettingZoo ParallelEnv over :class:`mardpg_sim.core.MultiUAVSim`."""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mardpg_core.spec import DEFAULT_SPEC, Spec

from .core import EVENT_NAMES, EVENT_TRAPPED, MultiUAVSim, RewardConfig, SimConfig


class MultiUAVEnv(ParallelEnv):
    """Agents ``uav_0 … uav_{n-1}``; Box observation (30,) and action (2,) in [-1, 1].

    ``infos[agent]`` carries ground truth: position (m, world frame), heading ϑ,
    climb φ, goal, ranges_m (25 noiseless readings), ray_dirs ((25, 3) world-frame
    unit vectors), event (None/"arrived"/"collided"/"trapped"), path_length_m.
    A trapped UAV is *truncated* (time limit); arrived/collided are *terminated*.
    """

    metadata = {"name": "mardpg_multi_uav_v0", "render_modes": []}

    def __init__(self, config: SimConfig = SimConfig(), seed: int | None = None):
        self.config = config
        self.sim = MultiUAVSim(config)
        self.spec: Spec = config.spec
        self.possible_agents = [f"uav_{i}" for i in range(config.uavs)]
        self.agents: list[str] = []
        self._seed = 0 if seed is None else int(seed)
        self._episode = 0
        self.render_mode = None

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo expects
    def observation_space(self, agent: str) -> spaces.Box:
        lo = np.full(self.spec.obs_dim, -1.0, dtype=np.float32)
        hi = np.full(self.spec.obs_dim, 1.0, dtype=np.float32)
        lo[2 : 2 + self.spec.n_rays] = 0.0
        lo[-3], hi[-3] = 0.0, self.spec.goal_dist_clip
        return spaces.Box(lo, hi, dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    @property
    def world(self):
        return self.sim.world

    def _info(self, i: int, event: int = 0) -> dict:
        s = self.sim
        return {
            "position": s.pos[i].copy(),
            "heading": float(s.heading[i]),
            "climb": float(s.climb[i]),
            "goal": s.goal[i].copy(),
            "ranges_m": s.ranges_m[i].copy(),
            "ray_dirs": s.ray_dirs[i].copy(),
            "event": EVENT_NAMES[event],
            "path_length_m": float(s.path_length_m[i]),
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed, self._episode = int(seed), 0
        # a fresh world per episode, deterministic in (seed, episode index)
        obs = self.sim.reset(
            int(np.random.SeedSequence([self._seed, self._episode]).generate_state(1)[0])
        )
        self._episode += 1
        self.agents = list(self.possible_agents)
        return (
            {a: obs[i] for i, a in enumerate(self.possible_agents)},
            {a: self._info(i) for i, a in enumerate(self.possible_agents)},
        )

    def step(self, actions: dict):
        n = self.config.uavs
        act = np.zeros((n, 2), dtype=np.float64)
        for a, v in actions.items():
            try:
                i = self.possible_agents.index(a)
            except ValueError:
                raise ValueError(f"unknown agent {a!r} in actions") from None
            act[i] = np.asarray(v, dtype=np.float64).reshape(2)
        live = [self.possible_agents.index(a) for a in self.agents]
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"actions missing for agents {sorted(missing)}")
        obs, rew, event, done = self.sim.step(act)
        o, r, term, trunc, info = {}, {}, {}, {}, {}
        for i in live:
            a = self.possible_agents[i]
            o[a] = obs[i]
            r[a] = float(rew[i])
            e = int(event[i])
            term[a] = bool(done[i]) and e != EVENT_TRAPPED
            trunc[a] = e == EVENT_TRAPPED
            info[a] = self._info(i, e)
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return o, r, term, trunc, info

    def close(self) -> None:
        self.sim.close()


def make_env(
    scene: str = "pillars",
    density: float = 0.2,
    uavs: int = 5,
    seed: int | None = None,
    range_sigma: float = 0.0,
    max_steps: int = 400,
    spec: Spec = DEFAULT_SPEC,
    reward: RewardConfig = RewardConfig(),
    density_scale: str = "paper",
    **kw,
) -> MultiUAVEnv:
    """A PettingZoo ParallelEnv. Bad arguments raise ValueError naming the argument.

    ``density`` is on ``density_scale``: ``paper`` (the paper's axis) or ``volume``
    (occupied volume fraction), see :mod:`mardpg_sim.density`."""
    cfg = SimConfig(
        scene=scene,
        density=density,
        density_scale=density_scale,
        uavs=uavs,
        range_sigma=range_sigma,
        max_steps=max_steps,
        spec=spec,
        reward=reward,
        **kw,
    )
    return MultiUAVEnv(cfg, seed=seed)
