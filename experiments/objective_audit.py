"""Which policy does the training objective prefer? Discounted returns of flown policies.

Flies each policy on the Table I worlds (four families, paper density 0.3, 5 UAVs, held-out
seed base 0) with the training reward (the paper's terms plus the +10 / -10 extras, or the
values given) and reports, per policy and discount:

- ``J0``: the discounted return from the start, averaged over UAVs;
- ``Jbar``: the discounted return-to-go averaged over every (UAV, step) the policy visits,
  the on-policy average of the Q the actor loss pushes up;
- success and collision shares.

If a policy that arrives less often earns the higher ``Jbar``, the objective itself prefers
it, and no optimiser of that objective will pick the safer one.

    python experiments/objective_audit.py --policy onnx_models/mardpg \
        --policy docs/notes/data/mardpg_rl_curriculum_table1_u5_best.pt --episodes 20
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mardpg_nav.commands.eval import describe_policy, make_policy  # noqa: E402
from mardpg_sim.core import MultiUAVSim, RewardConfig, SimConfig  # noqa: E402
from mardpg_sim.evaluation import eval_seeds  # noqa: E402

SCENES = ("pillars", "cylinders", "forest", "rings")


def returns_to_go(r: np.ndarray, gamma: float) -> np.ndarray:
    g = np.zeros_like(r)
    acc = 0.0
    for t in range(r.size - 1, -1, -1):
        acc = r[t] + gamma * acc
        g[t] = acc
    return g


def fly(policy, cfg: SimConfig, seeds, gammas):
    sim = MultiUAVSim(cfg)
    j0 = {g: [] for g in gammas}
    jbar = {g: [] for g in gammas}
    outcomes = []
    try:
        for s in seeds:
            obs = sim.reset(int(s))
            policy.reset(sim)
            rews = [[] for _ in range(sim.n_uavs)]
            while not sim.all_done:
                active = sim.active.copy()
                a = np.where(active[:, None], np.asarray(policy.act(obs, sim), np.float64), 0.0)
                obs, r, _ev, _done = sim.step(a)
                for i in np.flatnonzero(active):
                    rews[i].append(float(r[i]))
            outcomes.extend(int(o) for o in sim.outcome)
            for ri in rews:
                ri = np.asarray(ri)
                for g in gammas:
                    gt = returns_to_go(ri, g)
                    j0[g].append(gt[0])
                    jbar[g].extend(gt.tolist())
    finally:
        sim.close()
    return j0, jbar, np.asarray(outcomes)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", action="append", required=True)
    p.add_argument("--episodes", type=int, default=20, help="episodes per family")
    p.add_argument("--gammas", default="0.9,0.95")
    p.add_argument("--arrival-bonus", type=float, default=10.0)
    p.add_argument("--collision-penalty", type=float, default=-10.0)
    args = p.parse_args()
    gammas = [float(g) for g in args.gammas.split(",")]
    reward = RewardConfig(
        arrival_bonus=args.arrival_bonus, collision_penalty=args.collision_penalty
    )
    seeds = eval_seeds(0, args.episodes)
    print(
        f"reward extras +{args.arrival_bonus:g} / {args.collision_penalty:g}, "
        f"{args.episodes} episodes per family, seed base 0"
    )
    for spec in args.policy:
        _label, kind, path = describe_policy(spec)
        pol = make_policy(kind, path)
        allj0 = {g: [] for g in gammas}
        alljb = {g: [] for g in gammas}
        outs = []
        for scene in SCENES:
            cfg = SimConfig(scene=scene, density=0.3, uavs=5, reward=reward, spec=pol.spec)
            j0, jb, o = fly(pol, cfg, seeds, gammas)
            for g in gammas:
                allj0[g] += j0[g]
                alljb[g] += jb[g]
            outs.append(o)
        o = np.concatenate(outs)
        cols = "  ".join(
            f"g={g:g}: J0 {np.mean(allj0[g]):7.3f}  Jbar {np.mean(alljb[g]):7.3f}" for g in gammas
        )
        rates = f"success {np.mean(o == 1):.3f} collision {np.mean(o == 2):.3f}"
        print(f"{Path(spec).name:45s} {rates}  {cols}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
