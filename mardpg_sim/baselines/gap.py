"""Reactive ray-gap baseline: steer toward the free rangefinder direction nearest the goal.

A vector-field-histogram-style local planner on exactly the learned actors' input (the
30-d observation), so it is decentralised and memoryless like them. Per UAV:

1. each of the 5×5 ray directions (level heading frame) gets a free distance: its own
   reading, capped by its four grid neighbours' readings plus a margin (a narrow gap
   between two close hits is not free);
2. the goal direction is taken straight when the rays around it read farther than the
   goal or than ``clear_m``;
3. otherwise the candidate maximising ``free/range − w·angle(candidate, goal)/π`` among
   those with at least ``min_free_m`` free wins; when none qualifies, the farthest one;
4. action = heading and climb change toward it, scaled by the steering limit.

It is the scripted expert of the demonstration-guided training option
(``mardpg train --bc-weight``) and a baseline in ``mardpg eval``.
"""

from __future__ import annotations

import numpy as np

from mardpg_core.spec import DEFAULT_SPEC, Spec


class GapPolicy:
    name = "gap"

    def __init__(
        self,
        spec: Spec = DEFAULT_SPEC,
        clear_m: float = 6.0,
        min_free_m: float = 5.0,
        goal_weight: float = 0.6,
        neighbour_margin_m: float = 0.5,
    ) -> None:
        self.spec = spec
        self.clear_m = float(clear_m)
        self.min_free_m = float(min_free_m)
        self.goal_weight = float(goal_weight)
        self.margin = float(neighbour_margin_m)
        self._yaw = np.deg2rad(np.asarray(spec.ray_yaw_deg, dtype=np.float64))
        self._pitch = np.deg2rad(np.asarray(spec.ray_pitch_deg, dtype=np.float64))

    def reset(self, sim) -> None:  # stateless
        pass

    def act(self, obs: np.ndarray, sim=None) -> np.ndarray:
        return expert_actions(np.asarray(obs, dtype=np.float64), self)


def expert_actions(obs: np.ndarray, p: GapPolicy) -> np.ndarray:
    """(n, obs_dim) observations -> (n, 2) actions in [-1, 1]; vectorised over UAVs."""
    s = p.spec
    n = obs.shape[0]
    rows, cols = s.grid_shape
    climb = obs[:, 1] * np.pi
    rng = obs[:, 2 : 2 + s.n_rays].reshape(n, rows, cols) * s.range_max_m
    dist = obs[:, -3] * s.goal_dist_scale_m
    bearing = obs[:, -2] * np.pi
    goal_pitch = obs[:, -1] * np.pi + climb  # absolute goal elevation

    # free distance of each ray direction, capped by its 4 grid neighbours (+ margin)
    pad = np.pad(rng, ((0, 0), (1, 1), (1, 1)), mode="edge")
    nb = np.minimum(
        np.minimum(pad[:, 1:-1, :-2], pad[:, 1:-1, 2:]),
        np.minimum(pad[:, :-2, 1:-1], pad[:, 2:, 1:-1]),
    )
    free = np.minimum(rng, nb + p.margin)

    yaw = p._yaw[None, None, :]
    pitch = p._pitch[None, :, None]
    # angle between each candidate and the goal direction (great-circle on the unit sphere)
    gb, gp = bearing[:, None, None], goal_pitch[:, None, None]
    cosang = np.sin(pitch) * np.sin(gp) + np.cos(pitch) * np.cos(gp) * np.cos(yaw - gb)
    ang = np.arccos(np.clip(cosang, -1.0, 1.0))

    score = free / s.range_max_m - p.goal_weight * ang / np.pi
    ok = free >= p.min_free_m
    score = np.where(ok, score, -10.0 + free / s.range_max_m)
    flat = score.reshape(n, -1).argmax(axis=1)
    r_i, c_i = np.divmod(flat, cols)
    tgt_yaw = p._yaw[c_i]
    tgt_pitch = p._pitch[r_i]

    # goal direction itself clear? (bilinear-free: the rays bracketing it in yaw, nearest pitch row)
    in_fov = np.abs(bearing) <= p._yaw[-1]
    cj = np.clip(np.searchsorted(p._yaw, bearing), 1, cols - 1)
    ri = np.abs(p._pitch[None, :] - goal_pitch[:, None]).argmin(axis=1)
    idx = np.arange(n)
    bracket = np.minimum(free[idx, ri, cj - 1], free[idx, ri, cj])
    need = np.minimum(dist, p.clear_m)
    straight = in_fov & (bracket >= need)
    # goal behind the field of view: turn toward it while the side it lies on is free
    side = np.where(bearing > 0, cols - 1, 0)
    behind_ok = (~in_fov) & (free[idx, rows // 2, side] >= p.min_free_m)
    go_goal = straight | behind_ok
    tgt_yaw = np.where(go_goal, bearing, tgt_yaw)
    tgt_pitch = np.where(go_goal, goal_pitch, tgt_pitch)

    a = np.empty((n, 2))
    a[:, 0] = tgt_yaw / s.max_steer_rad
    a[:, 1] = (tgt_pitch - climb) / s.max_steer_rad
    return np.clip(a, -1.0, 1.0)
