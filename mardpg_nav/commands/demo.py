"""``mardpg demo``: the README's first command.

Until a trained MARDPG model ships in ``onnx_models/`` it evaluates the two baselines,
``greedy`` and ``orca3d``, on a small condition (pillars, density 0.1, 5 UAVs, 10 episodes),
prints the metrics table and writes a trajectory PNG (and the JSON) to ``out/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", type=int, default=10, help="episodes per policy")
    parser.add_argument("--uavs", type=int, default=5, help="number of UAVs")
    parser.add_argument(
        "--density", type=float, default=0.1, help="obstacle volume fraction in [0, 0.5]"
    )
    parser.add_argument(
        "--scene", default="pillars", choices=("pillars", "cylinders", "forest", "rings")
    )
    parser.add_argument("--seed", type=int, default=0, help="base evaluation seed")
    parser.add_argument("--out", default="out", help="folder for the PNG and JSON")
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: all cores)"
    )


def run(args) -> int:
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if not 0.0 <= args.density <= 0.5:
        raise ValueError(f"--density must be in [0, 0.5], got {args.density}")
    import functools

    from mardpg_nav.commands.eval import make_policy
    from mardpg_sim import plots
    from mardpg_sim.evaluation import Condition, eval_seeds, evaluate_records, run_sweep, sweep_meta
    from mardpg_sim.sweeps import markdown_table

    cond = Condition(scene=args.scene, density=args.density, uavs=args.uavs)
    seeds = eval_seeds(args.seed, args.episodes)
    policies = {name: functools.partial(make_policy, name) for name in ("greedy", "orca3d")}
    print(f"mardpg demo: greedy vs ORCA-3D, {args.scene}, density {args.density:g}, "
          f"{args.uavs} UAVs, {args.episodes} episodes", file=sys.stderr)  # fmt: skip
    report = run_sweep(policies, [cond], seeds, workers=args.workers)
    report["meta"] = sweep_meta(command="mardpg demo", episodes=args.episodes, seed=args.seed)
    print(markdown_table(report))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "demo.json").write_text(json.dumps(report, indent=2) + "\n")
    rec = evaluate_records(
        policies["orca3d"](), cond.sim_config(), seeds[:1], keep_trajectories=True
    )[0]
    png = plots.plot_trajectories(rec, out / "demo_trajectories.png",
                                  f"ORCA-3D: {args.scene}, density {args.density:g}, {args.uavs} UAVs, seed {rec.seed}")  # fmt: skip
    print(f"wrote {png} and {out / 'demo.json'}", file=sys.stderr)
    return 0
