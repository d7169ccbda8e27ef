"""``mardpg demo``: the README's main job.

With a shipped model (``onnx_models/mardpg/`` by default, or ``--model``) it flies it
end to end through ``mardpg hil``: one PyBullet bridge, N mock autopilots and N
separate ``mardpg fly`` runtimes over UDP MAVLink, lock-step. It prints the metrics
table and writes the trajectory PNG and the JSON to ``out/``.

Without a model (or with ``--baselines``) it evaluates the two baselines, ``greedy``
and ``orca3d``, through ``mardpg eval`` on the same kind of condition instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mardpg_nav.commands import add_density_scale

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "onnx_models" / "mardpg"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        default=str(DEFAULT_MODEL),
        help="ONNX actor file or model folder to fly through HIL (used when it exists)",
    )
    parser.add_argument(
        "--baselines", action="store_true", help="evaluate greedy and ORCA-3D instead of a model"
    )
    parser.add_argument(
        "--shield",
        action="store_true",
        help="fly the model under memplan's safety shield in every runtime (DEPLOY.md)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes (default: 2 through HIL, 10 per baseline)",
    )
    parser.add_argument("--uavs", type=int, default=5, help="number of UAVs")
    parser.add_argument(
        "--density",
        type=float,
        default=0.2,
        help="obstacle density in [0, 0.5] on --density-scale (0.2: the training density)",
    )
    add_density_scale(parser)
    parser.add_argument(
        "--scene", default="pillars", choices=("pillars", "cylinders", "forest", "rings")
    )
    parser.add_argument("--seed", type=int, default=0, help="base evaluation seed")
    parser.add_argument("--out", default="out", help="folder for the PNG and JSON")
    parser.add_argument(
        "--base-port", type=int, default=14540, help="HIL: UDP port of UAV 0 (UAV i uses +i)"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="baselines: worker processes (default: all cores)"
    )


def _has_model(path: Path) -> bool:
    if path.is_file():
        return path.suffix == ".onnx"
    return path.is_dir() and any(path.glob("actor*.onnx"))


def run(args) -> int:
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    from mardpg_sim.density import check_density

    check_density(args.density, args.density_scale, "--density")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = Path(args.model)
    if not args.baselines and _has_model(model):
        return _fly_model(args, model, out)
    if getattr(args, "shield", False):
        raise ValueError(
            f"--shield needs a model to fly; {args.model} is not an .onnx file or a model folder"
        )
    if not args.baselines and args.model != str(DEFAULT_MODEL):
        raise ValueError(f"--model {args.model} is not an .onnx file or a folder with actor*.onnx")
    return _baselines(args, out)


def _fly_model(args, model: Path, out: Path) -> int:
    from hil.launcher import HilConfig, plot_records, run_hil, write_report
    from mardpg_sim.sweeps import markdown_table

    episodes = args.episodes or 2
    shield = bool(getattr(args, "shield", False))
    print(
        f"mardpg demo: flying {model}{' under memplan shield' if shield else ''} through HIL "
        f"(mock autopilots + {args.uavs} `mardpg fly` "
        f"runtimes over UDP MAVLink), {args.scene}, density {args.density:g}, "
        f"{episodes} episodes",
        file=sys.stderr,
    )
    cfg = HilConfig(
        model=str(model),
        uavs=args.uavs,
        scene=args.scene,
        density=args.density,
        density_scale=args.density_scale,
        episodes=episodes,
        seed=args.seed,
        base_port=args.base_port,
        log_dir=str(out / "flight_logs"),
        shield=shield,
    )
    report = run_hil(cfg, progress=lambda s: print(s, file=sys.stderr, flush=True))
    print(markdown_table(report))
    write_report(report, out / "demo.json")
    pngs = plot_records(report["_records"][:1], out)
    png = out / "demo_trajectories.png"
    pngs[0].replace(png)
    print(f"wrote {png} and {out / 'demo.json'}", file=sys.stderr)
    return 0


def _baselines(args, out: Path) -> int:
    import functools

    from mardpg_nav.commands.eval import make_policy
    from mardpg_sim import plots
    from mardpg_sim.evaluation import Condition, eval_seeds, evaluate_records, run_sweep, sweep_meta
    from mardpg_sim.sweeps import markdown_table

    episodes = args.episodes or 10
    cond = Condition(
        scene=args.scene, density=args.density, uavs=args.uavs, density_scale=args.density_scale
    )
    seeds = eval_seeds(args.seed, episodes)
    policies = {name: functools.partial(make_policy, name) for name in ("greedy", "orca3d")}
    print(
        f"mardpg demo: no model at {args.model}; greedy vs ORCA-3D, {args.scene}, density "
        f"{args.density:g}, {args.uavs} UAVs, {episodes} episodes",
        file=sys.stderr,
    )
    report = run_sweep(policies, [cond], seeds, workers=args.workers)
    report["meta"] = sweep_meta(
        command="mardpg demo", episodes=episodes, seed=args.seed, density_scale=args.density_scale
    )
    print(markdown_table(report))
    (out / "demo.json").write_text(json.dumps(report, indent=2) + "\n")
    rec = evaluate_records(
        policies["orca3d"](), cond.sim_config(), seeds[:1], keep_trajectories=True
    )[0]
    png = plots.plot_trajectories(
        rec,
        out / "demo_trajectories.png",
        f"ORCA-3D: {args.scene}, density {args.density:g}, {args.uavs} UAVs, seed {rec.seed}",
    )
    print(f"wrote {png} and {out / 'demo.json'}", file=sys.stderr)
    return 0
