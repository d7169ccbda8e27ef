"""``mardpg train``: MARDPG / MADDPG / RDPG on the batched simulator (see docs/TRAINING.md).

Arguments are generated from :class:`mardpg_train.config.TrainConfig` (field help text,
defaults shown). Only the standard library is imported at module level.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def _fields():
    # the config module imports nothing heavy at top level (stdlib only)
    from mardpg_train.config import TrainConfig, help_of

    return TrainConfig, help_of


def add_config_arguments(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """One ``--field-name`` per TrainConfig field; unset ones stay absent (SUPPRESS)."""
    cls, help_of = _fields()
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = getattr(defaults, f.name)
        flags = ["--" + f.name.replace("_", "-")]
        help_ = f"{help_of(f)} (default: {default!r})"
        kw: dict = {"dest": f.name, "default": argparse.SUPPRESS, "help": help_}
        if isinstance(default, bool):
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = type(default)
            if "choices" in f.metadata:
                kw["choices"] = f.metadata["choices"]
            kw["metavar"] = f.name.upper() if "choices" not in f.metadata else None
        parser.add_argument(*flags, **kw)


def given(args: argparse.Namespace) -> dict:
    cls, _ = _fields()
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}


def configure(parser: argparse.ArgumentParser) -> None:
    from mardpg_train.config import RECIPES

    parser.add_argument(
        "--recipe",
        choices=tuple(RECIPES),
        default=None,
        help="start from a named recipe's options (table1: Table I's worlds, RL only, "
        "docs/TRAINING.md); options given beside it override its values",
    )
    add_config_arguments(parser)
    parser.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue the run in RUN_DIR exactly (budget flags may be raised)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace):
    """(config, run_dir, resume) from parsed arguments; ValueError on bad input."""
    cls, _ = _fields()
    from mardpg_train.config import ALGOS
    from mardpg_train.trainer import RESUMABLE_OVERRIDES, load_run_config

    kw = given(args)
    if args.recipe and args.resume:
        raise ValueError(
            f"--recipe {args.recipe} sets up a new run; --resume continues one as saved"
        )
    if args.recipe:
        from mardpg_train.config import RECIPES

        kw = {**RECIPES[args.recipe], **kw}
    if "algo" in kw and kw["algo"] not in ALGOS:
        raise ValueError(f"--algo {kw['algo']!r} is unknown; expected one of {sorted(ALGOS)}")
    if args.resume:
        cfg = load_run_config(args.resume)
        if "algo" in kw and kw["algo"] != cfg.algo:
            raise ValueError(f"--resume {args.resume} is a {cfg.algo} run, not {kw['algo']}")
        bad = sorted(
            k for k in kw if k not in RESUMABLE_OVERRIDES + ("algo",) and kw[k] != getattr(cfg, k)
        )
        if bad:
            raise ValueError(
                "--resume: cannot change "
                f"{', '.join('--' + b.replace('_', '-') for b in bad)} of a run"
            )
        cfg = dataclasses.replace(cfg, **{k: v for k, v in kw.items() if k in RESUMABLE_OVERRIDES})
        return cfg.validate(), args.resume, True
    if kw.get("algo") == "rdpg" and "sharing" not in kw:
        kw["sharing"] = "full"  # Ind-RDPG: one shared policy
    cfg = cls(**kw).validate()
    return cfg, cfg.run_dir or None, False


def run(args: argparse.Namespace) -> int:
    cfg, run_dir, resume = build_config(args)
    from mardpg_train.trainer import Trainer

    with Trainer(cfg, run_dir, resume=resume, progress=not args.no_progress) as tr:
        print(f"run folder: {tr.run_dir}", file=sys.stderr)
        res = tr.train()
    print(json.dumps(res, indent=2, default=str))
    if res["interrupted"]:
        return 130
    average = tr.run_dir / "evals" / "average.pt"
    if tr.cfg.keep_eval_actors and average.exists():
        print(
            f"policy to fly: {average} (the weight average of the kept target evaluations)",
            file=sys.stderr,
        )
    return 0
