"""``mardpg bench explore``: what exploration noise does to the training episodes.

Flies the real collector (the training worlds and seeds of ``mardpg train``) with a fixed actor
— the untrained initial actor, or the actors of a checkpoint — under each exploration scale,
and prints the share of UAVs that collide, arrive or are trapped. It measures how many of the
episodes a run learns from end in a crash because of the noise alone.
"""

from __future__ import annotations

import argparse
import json
import sys

from mardpg_nav.commands import add_density_scale


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", default="", help="actors of this run / .pt (default: the initial actor)"
    )
    parser.add_argument("--sigmas", default="0,0.1,0.2,0.3", help="comma-separated noise scales")
    parser.add_argument("--uavs", type=int, default=5, help="UAVs per world")
    parser.add_argument("--scene", default="pillars", help="scene family")
    parser.add_argument(
        "--density", type=float, default=0.05, help="obstacle density on --density-scale"
    )
    add_density_scale(parser)
    parser.add_argument("--episodes", type=int, default=16, help="episodes per setting (>= n_envs)")
    parser.add_argument("--json", metavar="FILE", default=None, help="also write the figures here")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from mardpg_train.collect import CollectorCore
    from mardpg_train.config import TrainConfig

    sigmas = [float(s) for s in args.sigmas.split(",") if s.strip()]
    if any(s < 0 for s in sigmas) or args.episodes < 1:
        raise ValueError("--sigmas must be >= 0 and --episodes >= 1")
    world = dict(
        uavs=args.uavs, scene=args.scene, density=args.density, density_scale=args.density_scale
    )
    state, base = None, TrainConfig(**world)
    if args.checkpoint:
        from mardpg_train.checkpoint import load_actor_group

        group, meta = load_actor_group(args.checkpoint)
        tc = meta.get("train_config", {})
        base = TrainConfig(
            **world,
            sharing=tc.get("sharing", "lower"),
            algo=tc.get("algo", "mardpg"),
            actor_hidden=tc.get("actor_hidden", 64),
        )
        state = group.state_dict()  # what the collector's own ActorGroup loads
    cfg = base.validate()
    out = []
    for s in sigmas:
        core = CollectorCore(
            cfg.to_dict(), cfg.sim_config(), list(range(cfg.n_envs)), cfg.n_envs, 0
        )
        outcomes, lengths = [], []
        try:
            first = True
            while len(lengths) < args.episodes:
                _, stats, _ = core.collect(50, s, state if first else None)
                first = False
                for st in stats:
                    outcomes.append(st["outcome"])
                    lengths.append(st["length"])
        finally:
            core.close()
        o = np.concatenate(outcomes)
        row = {
            "sigma": s,
            "episodes": len(lengths),
            "uav_flights": int(o.size),
            "collided": round(float(np.mean(o == 2)), 3),
            "arrived": round(float(np.mean(o == 1)), 3),
            "trapped": round(float(np.mean(o == 3)), 3),
            "mean_length": round(float(np.mean(lengths)), 1),
        }
        out.append(row)
        print(
            f"sigma {s:4.2f}: {row['episodes']} episodes, {row['uav_flights']} flights: "
            f"collided {row['collided']:.1%}, arrived {row['arrived']:.1%}, "
            f"trapped {row['trapped']:.1%}, mean length {row['mean_length']}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "checkpoint": args.checkpoint or None,
                    "scene": args.scene,
                    "density": args.density,
                    "density_scale": args.density_scale,
                    "uavs": args.uavs,
                    "rows": out,
                },
                fh,
                indent=2,
            )
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
