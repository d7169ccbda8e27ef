"""``mardpg eval``: any policy on the same seeded worlds, the paper's metrics, tables and plots.

Examples::

    mardpg eval --policy orca3d --scene pillars --density 0.1 --uavs 5 --episodes 250 \\
        --json out/orca.json
    mardpg eval --policy orca3d --policy greedy --sweep table2 --episodes 50 --json out/table2.json
    mardpg eval --policy onnx_models/mardpg --sweep fig9 --plot out/fig9 --ray local
    mardpg eval --training-curves runs/mardpg-1 --plot out/fig8
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mardpg_nav.commands import add_density_scale

BASELINE_NAMES = ("orca3d", "greedy", "gap", "memplan", "oracle")
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def configure(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("what to evaluate")
    g.add_argument(
        "--policy",
        action="extend",
        nargs="+",
        metavar="POLICY",
        help="PATH.onnx | model folder (onnx_models/<name>/) | torch CHECKPOINT | orca3d "
        "| greedy | gap | memplan "
        "(planner on its own remembered ray hits) | oracle (privileged planner on the "
        "true map, a reference); "
        "repeat (or give several, or comma-separate) to compare policies side by side; "
        "append +shield to fly one policy under memplan's safety shield "
        "(e.g. onnx_models/mardpg+shield, greedy+shield)",
    )
    g.add_argument(
        "--shield",
        action="store_true",
        help="fly the learned policies (models, checkpoints) under memplan's safety shield: "
        "a proposal that its remembered hits rate unsafe is replaced by memplan's choice "
        "(the simulator twin of `mardpg fly --shield`)",
    )
    g.add_argument(
        "--sweep",
        choices=("table1", "table2", "table4", "table5", "fig9"),
        help="run one of the paper's table shapes instead of a single condition",
    )
    c = parser.add_argument_group("single condition (defaults: pillars, 0.2, 5 UAVs, σ 0)")
    c.add_argument(
        "--scene",
        choices=("pillars", "cylinders", "forest", "rings", "all"),
        default=None,
        help="world family; 'all' draws a family per episode",
    )
    c.add_argument(
        "--density",
        type=float,
        default=None,
        help="obstacle density in [0, 0.5] on --density-scale",
    )
    c.add_argument("--uavs", type=int, default=None, help="number of UAVs")
    c.add_argument(
        "--range-sigma",
        type=float,
        default=None,
        metavar="SIGMA",
        help="rangefinder noise σ, m (the name `mardpg fly`, `mardpg hil` and `mardpg train` use "
        "too)",
    )
    c.add_argument(
        "--response",
        default="none",
        choices=("none", "random", "ideal", "px4", "arducopter", "lag03"),
        help="simulated vehicle response (docs/SIMULATOR.md; none = equation (1))",
    )
    add_density_scale(parser, " (applies to --sweep too)")
    r = parser.add_argument_group("episodes and execution")
    r.add_argument("--episodes", type=int, default=250, help="episodes per condition (paper: 250)")
    r.add_argument(
        "--seed",
        type=int,
        default=0,
        help="base seed S: episode k flies world seed 10**6 + S*10**4 + k",
    )
    r.add_argument("--max-steps", type=int, default=400, help="time limit per episode, steps")
    r.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: all cores)"
    )
    r.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run the conditions as Ray tasks on this cluster ('local' starts a local Ray)",
    )
    o = parser.add_argument_group("output")
    o.add_argument(
        "--json", metavar="FILE", help="write the results JSON here (and FILE's .md table)"
    )
    o.add_argument(
        "--plot", metavar="DIR", help="write PNG plots here (trajectories; fig9 for --sweep fig9)"
    )
    o.add_argument(
        "--plot-episodes", type=int, default=3, help="episodes of trajectories to plot per policy"
    )
    o.add_argument(
        "--from-json", metavar="FILE", help="only plot: re-draw Fig. 9 from a saved sweep JSON"
    )
    o.add_argument(
        "--training-curves",
        nargs="+",
        metavar="RUN",
        help="only plot: training reward curves (Fig. 8) from run folders (CSV or TensorBoard)",
    )
    o.add_argument(
        "--curves-x",
        choices=("wall", "steps"),
        default="wall",
        help="x axis of --training-curves' eval_curves.png: wall-clock minutes, or environment "
        "steps (compare runs of different speed at equal samples)",
    )
    o.add_argument(
        "--convergence",
        nargs="+",
        metavar="RUN",
        help="only summarise: Fig. 10 (final return and time to converge vs UAVs) from "
        "training run folders; prints a table, and with --plot DIR draws fig10.png",
    )
    o.add_argument(
        "--select",
        metavar="FILE",
        help="choose among the checkpoint policies the one with the highest overall success "
        "(ties: lower collision, then higher reward) and write its actors to FILE with the "
        "figures it was chosen on; fly worlds the report does not use, e.g. --seed 2 for "
        "Table I, whose own seeds are base 0 (docs/EVALUATION.md)",
    )
    o.add_argument(
        "--all-pairs",
        action="store_true",
        help="with three or more policies, also the paired difference of every pair (later "
        "minus earlier, all conditions pooled), to order them; without it every policy is "
        "paired with the first",
    )
    o.add_argument("--quiet", action="store_true", help="no progress on stderr")


# -- policies -----------------------------------------------------------------------------


def make_policy(kind: str, path: str | None = None, shield: bool = False):
    """Build a policy from its picklable description (runs inside worker processes).

    ``shield``: fly it under memplan's safety shield
    (:class:`~mardpg_core.planner.ShieldedPolicy`)."""
    if shield:
        from mardpg_core.planner import ShieldedPolicy

        return ShieldedPolicy(make_policy(kind, path))
    if kind in BASELINE_NAMES:
        from mardpg_sim.baselines import make_baseline

        return make_baseline(kind)
    if kind == "onnx":
        try:
            from deploy.policy import OnnxPolicy
        except ImportError as e:
            raise ValueError(
                f"--policy {path}: ONNX policies need deploy.policy.OnnxPolicy ({e})"
            ) from None
        return OnnxPolicy(path)
    if kind == "checkpoint":
        try:
            from mardpg_train.checkpoint import load_policy
        except ImportError as e:
            raise ValueError(
                f"--policy {path}: checkpoints need mardpg_train.checkpoint ({e})"
            ) from None
        return load_policy(path)
    raise ValueError(f"unknown policy kind {kind!r}")


def describe_policy(arg: str) -> tuple[str, str, str | None]:
    """``--policy`` value -> (label, kind, path). Raises ValueError naming the input."""
    if arg in BASELINE_NAMES:
        return arg, arg, None
    p = Path(arg)
    if not p.exists():
        raise ValueError(
            f"--policy {arg!r}: no such file or folder, and not one of {', '.join(BASELINE_NAMES)}"
        )
    if p.is_dir():
        if any(p.glob("*.onnx")):
            return p.name, "onnx", str(p)
        if any(f.suffix in CHECKPOINT_SUFFIXES for f in p.iterdir()):
            return p.name, "checkpoint", str(p)
        raise ValueError(
            f"--policy {arg!r}: folder holds no actor (*.onnx) and no checkpoint "
            f"({', '.join(CHECKPOINT_SUFFIXES)})"
        )
    if p.suffix == ".onnx":
        return p.stem, "onnx", str(p)
    if p.suffix in CHECKPOINT_SUFFIXES:
        return p.stem, "checkpoint", str(p)
    raise ValueError(
        f"--policy {arg!r}: expected a .onnx file, a model folder, a checkpoint "
        f"({', '.join(CHECKPOINT_SUFFIXES)}) or one of {', '.join(BASELINE_NAMES)}"
    )


def _unique_labels(described: list[tuple]) -> list[tuple]:
    """Files of one name from different folders (two runs' ``evals/actors-006900.pt``) get
    their folder in the label: the first folder above them that is not ``evals``."""
    paths: dict[str, set] = {}
    for _, _, label, _, path in described:
        if path is not None:
            paths.setdefault(label, set()).add(str(Path(path).resolve()))
    out = []
    for arg, plus, label, kind, path in described:
        if path is not None and len(paths[label]) > 1:
            up = [d.name for d in Path(path).resolve().parents if d.name and d.name != "evals"]
            label = f"{up[0]}/{label}" if up else label
        out.append((arg, plus, label, kind, path))
    return out


def _policy_args(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or []:
        out += [s.strip() for s in v.split(",") if s.strip()]
    return out


# -- run ----------------------------------------------------------------------------------


def _validate(args) -> None:
    single = {
        k: getattr(args, k)
        for k in ("scene", "density", "uavs", "range_sigma")
        if getattr(args, k) is not None
    }
    if args.sweep and single:
        raise ValueError(
            f"--sweep {args.sweep} fixes the conditions itself; drop "
            f"{', '.join('--' + k.replace('_', '-') for k in single)}"
        )
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.density is not None:
        from mardpg_sim.density import check_density

        check_density(args.density, args.density_scale, "--density")
    if args.uavs is not None and args.uavs < 1:
        raise ValueError(f"--uavs must be >= 1, got {args.uavs}")
    if args.range_sigma is not None and args.range_sigma < 0:
        raise ValueError(f"--range-sigma must be >= 0, got {args.range_sigma}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.ray is not None and args.workers is not None:
        raise ValueError(
            "--ray and --workers contradict each other: Ray schedules the tasks itself"
        )
    if args.max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.plot_episodes < 0:
        raise ValueError(f"--plot-episodes must be >= 0, got {args.plot_episodes}")
    if args.select and (args.from_json or args.training_curves):
        raise ValueError(
            "--select chooses among evaluated --policy checkpoints; "
            "--training-curves and --from-json only plot"
        )
    if args.from_json and args.policy:
        raise ValueError(
            "--from-json only re-plots a saved sweep; it cannot be combined with --policy"
        )


def _convergence(args) -> int:
    from mardpg_sim import plots

    rows = [plots.convergence_summary(r) for r in args.convergence]
    rows.sort(key=lambda r: (r["algo"], r["uavs"]))
    print(
        "| run | algo | UAVs | best eval success | converged: min / episodes / updates | "
        "final return |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['run']} | {r['algo']} | {r['uavs']} | {r['best_success']:.3f} | "
            f"{r['converged_min']:.1f} / {r['converged_episodes']} / {r['converged_updates']} | "
            f"{r['final_return']:.1f} |"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2))
    if args.plot:
        print(f"wrote {plots.plot_convergence_vs_uavs(rows, Path(args.plot) / 'fig10.png')}")
    return 0


def run(args) -> int:
    if getattr(args, "convergence", None):
        if args.policy or args.sweep or args.training_curves or args.from_json:
            raise ValueError("--convergence only summarises run folders; give it alone")
        return _convergence(args)
    _validate(args)
    if args.training_curves or args.from_json:
        if not args.plot:
            raise ValueError("--training-curves / --from-json need --plot DIR for the PNG")
        from mardpg_sim import plots

        if args.training_curves:
            out = plots.plot_training_curves(
                args.training_curves, Path(args.plot) / "training_curves.png"
            )
            print(f"wrote {out}")
            try:
                out = plots.plot_eval_curves(
                    args.training_curves, Path(args.plot) / "eval_curves.png", x=args.curves_x
                )
                print(f"wrote {out}")
            except ValueError:  # runs without periodic evaluation: the reward curve only
                pass
        if args.from_json:
            try:
                report = json.loads(Path(args.from_json).read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ValueError(
                    f"--from-json {args.from_json}: cannot read a results JSON ({e})"
                ) from None
            out = plots.plot_metrics_vs_density(report, Path(args.plot) / "fig9.png")
            print(f"wrote {out}")
        if not args.policy:
            return 0
    names = _policy_args(args.policy)
    if not names:
        raise ValueError(
            "--policy is required (PATH.onnx, model folder, CHECKPOINT, orca3d, greedy, "
            "gap or oracle)"
        )
    return evaluate_cli(args, names)


def evaluate_cli(args, names: list[str]) -> int:
    """``mardpg eval --policy …``: evaluate, print the table, write the JSON and plots; 0."""
    factories = build_policies(args, names)
    conditions = build_conditions(args)
    if args.select:
        check_selectable(factories)
    report = evaluate(args, factories, conditions)
    write_outputs(args, report, factories, conditions)
    if args.select:
        write_selection(args, report, factories)
    return 0


def check_selectable(factories: dict) -> None:
    """``--select`` copies a checkpoint's actors: every candidate must be one, unshielded."""
    bad = [
        label
        for label, f in factories.items()
        if f.args[0] != "checkpoint" or f.keywords.get("shield")
    ]
    if bad:
        raise ValueError(
            f"--select chooses among torch checkpoints (e.g. RUN/evals/actors-*.pt); "
            f"not one: {', '.join(bad)}"
        )


def selection_key(overall: dict):
    """The order ``--select`` ranks policies by: success, then fewer collisions, then reward."""
    return (overall["success_rate"], -overall["collision_rate"], overall["mean_reward"])


def write_selection(args, report: dict, factories: dict) -> None:
    """Write the best policy's actors to ``--select`` FILE; one line on stdout names it."""
    from mardpg_train.checkpoint import write_selected

    label = max(report["overall"], key=lambda k: selection_key(report["overall"][k]))
    best = report["overall"][label]
    meta = report["meta"]
    selection = {
        "source": factories[label].args[1],
        "candidates": len(factories),
        "command": meta["command"],
        "sweep": meta["sweep"],
        "seed": meta["seed"],
        "episodes_per_condition": meta["episodes"],
        **{
            k: best[k]
            for k in ("episodes", "success_rate", "success_ci95", "collision_rate", "mean_reward")
        },
    }
    out = write_selected(factories[label].args[1], args.select, selection)
    ci = best.get("success_ci95")  # None on too few episodes for an interval
    ci_txt = f" ({100 * ci[0]:.1f}-{100 * ci[1]:.1f})" if ci else ""
    print(
        f"selected {label}: success {100 * best['success_rate']:.1f} %{ci_txt} over "
        f"{best['episodes']} episodes, the best of {len(factories)}; wrote {out}"
    )


def build_policies(args, names: list[str]) -> dict:
    """``--policy`` values (and ``--shield``) -> ``{label: factory}``, each factory built once
    here so that a bad file or a spec mismatch fails in this process."""
    import functools

    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_sim.evaluation import check_policy_spec

    factories = {}
    suffix = "+shield"
    described = [
        (
            arg,
            arg.endswith(suffix),
            *describe_policy(arg[: -len(suffix)] if arg.endswith(suffix) else arg),
        )
        for arg in names
    ]
    described = _unique_labels(described)
    learned = ("onnx", "checkpoint")
    if getattr(args, "shield", False) and not any(
        kind in learned for _, _, _, kind, _ in described
    ):
        raise ValueError("--shield needs a learned --policy (a model folder, .onnx or checkpoint)")
    for arg, plus, label, kind, path in described:
        shield = plus or (bool(getattr(args, "shield", False)) and kind in learned)
        if shield:
            label += "+shield"
        if label in factories:
            raise ValueError(f"--policy {arg!r} given twice (label {label!r})")
        extra = {"shield": True} if shield else {}
        factory = functools.partial(make_policy, kind, path, **extra)
        probe = factory()  # fail fast in this process: bad file, spec mismatch
        check_policy_spec(probe, DEFAULT_SPEC)
        del probe
        factories[label] = factory
    return factories


def build_conditions(args) -> list:
    """The conditions to fly: the ``--sweep`` table's, or the one single condition."""
    from mardpg_sim.evaluation import Condition
    from mardpg_sim.sweeps import sweep_conditions

    if args.sweep:
        return [
            Condition(
                c.scene,
                c.density,
                c.uavs,
                c.range_sigma,
                args.max_steps,
                density_scale=args.density_scale,
                response=args.response,
            )
            for c in sweep_conditions(args.sweep, args.density_scale)
        ]
    return [
        Condition(
            scene=args.scene or "pillars",
            density=0.2 if args.density is None else args.density,
            uavs=5 if args.uavs is None else args.uavs,
            range_sigma=0.0 if args.range_sigma is None else args.range_sigma,
            max_steps=args.max_steps,
            density_scale=args.density_scale,
            response=args.response,
        )
    ]


def evaluate(args, factories: dict, conditions: list) -> dict:
    """The sweep's report (:func:`~mardpg_sim.evaluation.run_sweep`'s shape) with its ``meta``."""
    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_sim.evaluation import eval_seeds, run_sweep, sweep_meta

    seeds = eval_seeds(args.seed, args.episodes)

    def progress(done: int, total: int) -> None:
        if not args.quiet:
            print(
                f"\r  {done}/{total} tasks",
                end="" if done < total else "\n",
                file=sys.stderr,
                flush=True,
            )

    report = run_sweep(
        factories,
        conditions,
        seeds,
        workers=args.workers,
        ray_address=args.ray,
        progress=progress,
        all_pairs=args.all_pairs,
    )
    report["meta"] = sweep_meta(
        command="mardpg eval " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "mardpg eval",
        sweep=args.sweep,
        density_scale=args.density_scale,
        episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        spec_hash=DEFAULT_SPEC.hash(),
        policies={
            label: {"kind": f.args[0], "path": f.args[1], "shield": bool(f.keywords.get("shield"))}
            for label, f in factories.items()
        },
    )
    return report


def write_outputs(args, report: dict, factories: dict, conditions: list) -> None:
    """The Markdown table on stdout; ``--json`` FILE and its .md; ``--plot`` PNGs."""
    from mardpg_sim.evaluation import eval_seeds, evaluate_records
    from mardpg_sim.sweeps import ALL_COLUMNS, SWEEP_COLUMNS, markdown_table

    cols = SWEEP_COLUMNS.get(args.sweep, ALL_COLUMNS) if args.sweep else ALL_COLUMNS
    md = markdown_table(report, cols)
    print(md)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2) + "\n")
        md_path = out.with_suffix(".md")
        title = f"# mardpg eval {args.sweep or 'condition'}: {', '.join(factories)}\n\n"
        md_path.write_text(title + f"`{report['meta']['command']}`\n\n" + md + "\n")
        print(f"wrote {out} and {md_path}", file=sys.stderr)
    if args.plot:
        from mardpg_sim import plots

        pdir = Path(args.plot)
        if args.sweep == "fig9":
            print(
                f"wrote {plots.plot_metrics_vs_density(report, pdir / 'fig9.png')}", file=sys.stderr
            )
        seeds = eval_seeds(args.seed, args.episodes)
        k = min(args.plot_episodes, len(seeds))
        if k:
            cond = conditions[0]
            for label, factory in factories.items():
                pol = factory()
                cfg = cond.sim_config(spec=getattr(pol, "spec", None))
                for rec in evaluate_records(pol, cfg, seeds[:k], keep_trajectories=True):
                    stem = label.replace("/", "_")  # a run-qualified label names no folder
                    name = f"traj_{stem}_{rec.scene}_d{cond.density:g}_n{cond.uavs}_{rec.seed}.png"
                    title = (
                        f"{label}: {rec.scene}, density {cond.density:g}, {cond.uavs} UAVs, "
                        f"seed {rec.seed}"
                    )
                    print(
                        f"wrote {plots.plot_trajectories(rec, pdir / name, title)}", file=sys.stderr
                    )
