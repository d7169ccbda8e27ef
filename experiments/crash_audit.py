"""What a team's rays showed before each obstacle crash.

For every UAV that hits an obstacle, at its last decision: the true clearance (the world's
signed distance minus the UAV radius) against the nearest of its 25 ray readings, the number
of steps before the crash that the nearest reading had stayed below 2 m (the warning the
policy had), and the ray row (pitch) of that reading. A crash whose nearest reading is far
above the clearance is one the fan did not see; one with many steps of warning is one the
policy saw and did not avoid.

    python experiments/crash_audit.py --policy RUN/best.pt --scene rings --episodes 30 --seed 2
"""

from __future__ import annotations

import argparse

import numpy as np

from mardpg_sim.core import MultiUAVSim
from mardpg_sim.evaluation import Condition, eval_seeds
from mardpg_train.checkpoint import load_policy

WARN_M = 2.0


def audit(policy, scene: str, density: float, uavs: int, episodes: int, seed: int) -> dict:
    cfg = Condition(scene, density, uavs, 0.0, 400, density_scale="paper").sim_config(
        spec=policy.spec
    )
    sim = MultiUAVSim(cfg)
    radius = sim.spec.uav_radius_m
    pitch_rows = len(sim.spec.ray_pitch_deg)
    outcomes, crashes = [], []
    try:
        for s in eval_seeds(seed, episodes):
            obs = sim.reset(int(s))
            policy.reset(sim)
            hist = []  # per decision: clearance (n,), ranges (n, rays), flying (n,)
            while not sim.all_done:
                hist.append(
                    (
                        sim.world.clearance_m(sim.pos) - radius,
                        sim.ranges_m.copy(),
                        sim.active.copy(),
                    )
                )
                a = np.asarray(policy.act(obs, sim), dtype=np.float64)
                obs, *_ = sim.step(np.where(sim.active[:, None], a, 0.0))
            outcomes.append(sim.outcome.copy())
            for i in np.flatnonzero((sim.outcome == 2) & (sim.hit == 1)):
                last = max(t for t, h in enumerate(hist) if h[2][i])
                nearest = np.array([h[1][i].min() for h in hist[: last + 1]])
                warn = 0
                while warn < nearest.size and nearest[-1 - warn] < WARN_M:
                    warn += 1
                rows = hist[last][1][i].reshape(pitch_rows, -1).min(axis=1)
                crashes.append((hist[last][0][i], nearest[-1], warn, int(np.argmin(rows))))
    finally:
        sim.close()
    out = np.concatenate(outcomes)
    c = np.array(crashes, dtype=np.float64).reshape(-1, 4)
    return {
        "flights": int(out.size),
        "success": float(np.mean(out == 1)),
        "obstacle_crashes": int(len(c)),
        "clearance_m": c[:, 0],
        "nearest_ray_m": c[:, 1],
        "warning_steps": c[:, 2],
        "pitch_row": c[:, 3].astype(int),
        "pitch_rows": pitch_rows,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="a torch checkpoint (best.pt, actors-*.pt)")
    p.add_argument("--scene", default="rings")
    p.add_argument("--density", type=float, default=0.3, help="paper axis")
    p.add_argument("--uavs", type=int, default=5)
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=2, help="evaluation seed base")
    a = p.parse_args()
    r = audit(load_policy(a.policy), a.scene, a.density, a.uavs, a.episodes, a.seed)
    n = r["obstacle_crashes"]
    print(
        f"{a.policy}, {a.scene}: {r['flights']} flights, success {100 * r['success']:.1f} %, "
        f"{n} obstacle crashes"
    )
    if not n:
        return
    gap = r["nearest_ray_m"] - r["clearance_m"]
    print(
        f"  at the last decision: clearance median {np.median(r['clearance_m']):.2f} m, "
        f"nearest ray median {np.median(r['nearest_ray_m']):.2f} m; "
        f"nearest ray > clearance + 2 m (unseen): {int((gap >= 2).sum())} of {n}"
    )
    q1, med, q3 = np.percentile(r["warning_steps"], [25, 50, 75])
    print(
        f"  steps with the nearest ray < {WARN_M:g} m before the crash: median {med:g} "
        f"(quartiles {q1:g}-{q3:g})"
    )
    print(
        f"  pitch row of the nearest reading (lowest first): "
        f"{np.bincount(r['pitch_row'], minlength=r['pitch_rows']).tolist()}"
    )


if __name__ == "__main__":
    main()
