"""Reward audit: what the reward (4) pays for crashing against what it pays for arriving.

Every figure comes from :class:`~mardpg_sim.core.MultiUAVSim` itself (its reward code, its
kinematics, its collision test) on small custom worlds, so the audit checks the reward as the
learner sees it, not a re-derivation of it:

- **crash after k steps**: one UAV flies straight at its goal (action 0) and a wall set across
  its path ends the flight at step k;
- **detour and arrive**: the same start and goal in an empty world; the UAV steers to a waypoint
  ``offset_m`` to the side of the midpoint, then to the goal, and arrives.

Each trajectory gets its undiscounted return and its return discounted from the start with γ
(what the critic is asked to value). ``python -m mardpg_sim.reward_audit`` prints the table for
the paper's constants and for the training default (arrival and collision extras).

The **break-even risk** is what the discounted objective makes of a shortcut: flying straight,
with probability p of the crash at step k, is worth as much as the clean detour when
p = (V_straight − V_detour) / (V_straight − V_crash_k), all discounted from the start. A policy
that maximises the discounted return takes any shortcut riskier than the detour up to that p.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from .core import EVENT_ARRIVED, EVENT_COLLIDED, MultiUAVSim, RewardConfig, SimConfig

START = (10.0, 40.0, 30.0)
GOAL = (70.0, 40.0, 30.0)


@dataclass(frozen=True)
class Trajectory:
    name: str
    steps: int
    outcome: str
    ret: float
    """Undiscounted return."""
    ret_discounted: float
    """Return discounted from the start, sum_t gamma^t r_t."""


def _returns(rewards: list[float], gamma: float) -> tuple[float, float]:
    r = np.asarray(rewards, dtype=np.float64)
    return float(r.sum()), float((r * gamma ** np.arange(r.size)).sum())


def _sim(reward: RewardConfig, obstacles: tuple, max_steps: int = 1000) -> MultiUAVSim:
    cfg = SimConfig(
        uavs=1,
        reward=reward,
        max_steps=max_steps,
        obstacles=obstacles,
        starts=(START,),
        goals=(GOAL,),
    )
    return MultiUAVSim(cfg)


def crash_after(k: int, reward: RewardConfig, gamma: float) -> Trajectory:
    """Fly straight at the goal into a wall placed so that the flight collides at step ``k``."""
    if k < 1:
        raise ValueError(f"k must be >= 1 step, got {k}")
    probe = _sim(reward, ())
    spec = probe.spec
    step_m = spec.step_length_m
    half = 0.5
    # the UAV's centre reaches x0 + k*step at step k: the wall's near face is within one radius
    face = START[0] + k * step_m + spec.uav_radius_m - 0.25 * step_m
    if face + 2 * half >= GOAL[0] - 2.0:
        raise ValueError(
            f"k={k} puts the wall beyond the goal (at most "
            f"{int((GOAL[0] - START[0]) / step_m) - 6} steps)"
        )
    wall = {
        "shape": "box",
        "position": [face + half, START[1], START[2]],
        "orientation": [0.0, 0.0, 0.0, 1.0],
        "half_extents": [half, 20.0, 20.0],
    }
    sim = _sim(reward, (wall,))
    sim.reset(0)
    rewards, event = [], 0
    while True:
        _, r, ev, done = sim.step(np.zeros((1, 2)))
        rewards.append(float(r[0]))
        event = int(ev[0])
        if done[0]:
            break
    sim.close()
    ret, disc = _returns(rewards, gamma)
    outcome = {EVENT_COLLIDED: "collided", EVENT_ARRIVED: "arrived"}.get(event, "trapped")
    return Trajectory(f"straight, crash at step {len(rewards)}", len(rewards), outcome, ret, disc)


def detour_arrive(offset_m: float, reward: RewardConfig, gamma: float) -> Trajectory:
    """Steer through a waypoint ``offset_m`` beside the path's midpoint, then to the goal."""
    sim = _sim(reward, ())
    sim.reset(0)
    spec = sim.spec
    mid = (np.asarray(START) + np.asarray(GOAL)) / 2 + np.array([0.0, offset_m, 0.0])
    target = mid if offset_m > 0 else np.asarray(GOAL)
    rewards, event = [], 0
    while True:
        if np.linalg.norm(target - sim.pos[0]) < 2.0:
            target = np.asarray(GOAL)
        d = target - sim.pos[0]
        turn = math.atan2(d[1], d[0]) - sim.heading[0]
        turn = (turn + math.pi) % (2 * math.pi) - math.pi
        climb = math.atan2(d[2], math.hypot(d[0], d[1])) - sim.climb[0]
        a = np.clip(np.array([[turn, climb]]) / spec.max_steer_rad, -1.0, 1.0)
        _, r, ev, done = sim.step(a)
        rewards.append(float(r[0]))
        event = int(ev[0])
        if done[0]:
            break
    sim.close()
    ret, disc = _returns(rewards, gamma)
    outcome = {EVENT_COLLIDED: "collided", EVENT_ARRIVED: "arrived"}.get(event, "trapped")
    path = len(rewards) * spec.step_length_m
    return Trajectory(
        f"detour {offset_m:g} m aside, {path:.0f} m flown", len(rewards), outcome, ret, disc
    )


def break_even_risk(straight: Trajectory, detour: Trajectory, crash: Trajectory) -> float:
    """Crash probability at which the risky straight flight and the clean detour are worth the
    same discounted return (module docstring)."""
    return (straight.ret_discounted - detour.ret_discounted) / (
        straight.ret_discounted - crash.ret_discounted
    )


def audit(
    reward: RewardConfig, gamma: float, ks=(10, 30, 60, 90, 110), offsets=(0.0, 10.0, 20.0, 30.0)
) -> dict:
    """Trajectories, the verdict (the best crash return against the worst arrival return) and
    the break-even risk of each detour against a crash at each step k."""
    crashes = [crash_after(k, reward, gamma) for k in ks]
    detours = [detour_arrive(o, reward, gamma) for o in offsets]
    best_crash = max(t.ret for t in crashes)
    worst_arrival = min(t.ret for t in detours if t.outcome == "arrived")
    straight = detours[0]
    risk = {
        (k, o): break_even_risk(straight, d, c)
        for k, c in zip(ks, crashes, strict=True)
        for o, d in zip(offsets, detours, strict=True)
        if o > 0
    }
    return {
        "crashes": crashes,
        "detours": detours,
        "best_crash_return": best_crash,
        "worst_arrival_return": worst_arrival,
        "crash_pays_less": best_crash < worst_arrival,
        "break_even_risk": risk,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m mardpg_sim.reward_audit", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--gamma", type=float, default=0.9, help="discount of the discounted return")
    ap.add_argument(
        "--collision-penalty",
        type=float,
        default=-10.0,
        help="collision extra of the training setup (train's --collision-penalty)",
    )
    args = ap.parse_args(argv)
    if not 0.0 < args.gamma <= 1.0:
        ap.error(f"--gamma must lie in (0, 1], got {args.gamma}")
    if not (math.isfinite(args.collision_penalty) and args.collision_penalty <= 0.0):
        ap.error(f"--collision-penalty must be a finite value <= 0, got {args.collision_penalty}")
    setups = {
        "paper (no extras)": RewardConfig(),
        f"training (arrival +10, collision {args.collision_penalty:g})": RewardConfig(
            arrival_bonus=10.0, collision_penalty=args.collision_penalty
        ),
    }
    for name, rc in setups.items():
        res = audit(rc, args.gamma)
        print(f"\n## {name}, gamma {args.gamma}")
        print("| trajectory | steps | outcome | return | discounted return |")
        print("|---|---|---|---|---|")
        for t in res["crashes"] + res["detours"]:
            print(f"| {t.name} | {t.steps} | {t.outcome} | {t.ret:.2f} | {t.ret_discounted:.2f} |")
        verdict = "yes" if res["crash_pays_less"] else "NO"
        print(
            f"best crash {res['best_crash_return']:.2f} < worst arrival "
            f"{res['worst_arrival_return']:.2f}: {verdict}"
        )
        risk = res["break_even_risk"]
        offsets = sorted({o for _, o in risk})
        print(
            "\nbreak-even crash probability of the straight flight against a clean detour "
            "(> 100 %: a sure crash pays more than the detour)"
        )
        print("| crash at step | " + " | ".join(f"detour {o:g} m" for o in offsets) + " |")
        print("|---|" + "---|" * len(offsets))
        for k in sorted({k for k, _ in risk}):
            cells = " | ".join(
                f"{100 * risk[(k, o)]:.1f} %" if risk[(k, o)] <= 1.0 else "> 100 %" for o in offsets
            )
            print(f"| {k} | {cells} |")


if __name__ == "__main__":
    main()
