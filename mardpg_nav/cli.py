"""``mardpg`` — one entry point, one subcommand per module under ``mardpg_nav.commands``.

Each command module has ``configure(parser)`` (argparse arguments, with units and
defaults in the help) and ``run(args) -> int``. Module top levels import only the
standard library, so ``mardpg fly`` on a companion computer never loads torch or
pybullet; heavy imports happen inside ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__

# name -> (module under mardpg_nav.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "fly the shipped model end to end and print the metrics table"),
    "eval": (
        "eval",
        "evaluate a policy (ONNX, checkpoint, orca3d, greedy, gap, oracle) on seeded worlds",
    ),
    "train": ("train", "train MARDPG / MADDPG / RDPG"),
    "export": ("export", "export a trained actor to ONNX with its spec in the metadata"),
    "fly": ("fly", "onboard runtime: fly one UAV over MAVLink with an ONNX policy"),
    "mock-autopilot": (
        "mock_autopilot",
        "PX4-like (or ArduPilot-like) mock autopilot over MAVLink",
    ),
    "hil": ("hil", "hardware-in-the-loop: PyBullet bridge + mock autopilots + runtimes"),
}
BENCHES: dict[str, tuple[str, str]] = {
    "sim": ("bench_sim", "simulator agent-steps/s and env/bare-ray ratio"),
    "train": ("bench_train", "learner updates/s and collector agent-steps/s"),
    "policy": ("bench_policy", "one UAV decision in onnxruntime vs torch, µs"),
    "deploy": ("bench_deploy", "sensor frame in -> setpoint out latency with N runtimes"),
    "wall": (
        "bench_wall",
        "HIL flights at a wall across the path against a slow vehicle: wall touches",
    ),
    "explore": ("bench_explore", "collision share of training episodes per noise scale"),
}


def _load(mod: str):
    return importlib.import_module(f"mardpg_nav.commands.{mod}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mardpg",
        description="MARDPG-Nav: train multi-UAV navigation in PyBullet, export ONNX, "
        "fly over MAVLink.",
    )
    p.add_argument("--version", action="version", version=f"mardpg-nav {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    fmt = argparse.ArgumentDefaultsHelpFormatter
    for name, (mod, help_) in COMMANDS.items():
        try:
            m = _load(mod)
        except ModuleNotFoundError as e:
            if e.name != f"mardpg_nav.commands.{mod}":
                raise
            continue  # command not built yet
        sp = sub.add_parser(name, help=help_, description=help_, formatter_class=fmt)
        m.configure(sp)
        sp.set_defaults(_run=m.run)
    bench = sub.add_parser("bench", help="benchmarks that print figures (and write JSON)")
    bsub = bench.add_subparsers(dest="bench", metavar="BENCH")
    for name, (mod, help_) in BENCHES.items():
        try:
            m = _load(mod)
        except ModuleNotFoundError as e:
            if e.name != f"mardpg_nav.commands.{mod}":
                raise
            continue
        sp = bsub.add_parser(name, help=help_, description=help_, formatter_class=fmt)
        m.configure(sp)
        sp.set_defaults(_run=m.run)
    bench.set_defaults(_run=lambda _a: (bench.print_help(), 2)[1])
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    run = getattr(args, "_run", None)
    if run is None:
        parser.print_help()
        return 2
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError) as e:
        # bad input: one clear line, no traceback from three layers down
        print(f"mardpg {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
