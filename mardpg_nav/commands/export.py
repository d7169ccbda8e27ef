"""``mardpg export``: trained actors -> ONNX files with the spec and provenance in their
metadata."""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--checkpoint", help="training checkpoint (read with mardpg_train.checkpoint.load_actors)"
    )
    src.add_argument(
        "--untrained",
        action="store_true",
        help="export freshly initialised actors (tests, HIL plumbing before training)",
    )
    p.add_argument(
        "--out", required=True, help="output folder (actor.onnx or actor_<i>.onnx + MODEL_CARD.md)"
    )
    p.add_argument(
        "--algo",
        default="mardpg",
        choices=("mardpg", "maddpg", "rdpg"),
        help="with --untrained: algorithm (maddpg = feed-forward actor)",
    )
    p.add_argument(
        "--n-actors", type=int, default=1, help="with --untrained: number of actor files"
    )
    p.add_argument("--hidden", type=int, default=64, help="with --untrained: LSTM/MLP hidden size")
    p.add_argument(
        "--seed", type=int, default=0, help="with --untrained: torch seed for the initial weights"
    )
    p.add_argument(
        "--metrics", default=None, help="JSON file of evaluation metrics to store in the metadata"
    )
    p.add_argument(
        "--notes",
        default=None,
        help="markdown file placed near the top of MODEL_CARD.md (e.g. the held-out evaluation)",
    )


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import torch

    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_train.export import export_actors

    metrics = None
    notes = None
    training = None
    if args.notes:
        if not Path(args.notes).is_file():
            raise ValueError(f"--notes {args.notes}: no such markdown file")
        notes = Path(args.notes).read_text()
    if args.metrics:
        try:
            metrics = json.loads(Path(args.metrics).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"--metrics file {args.metrics} is not valid JSON: {e}") from None
    if args.untrained:
        from mardpg_train.networks import Actor

        if args.n_actors < 1:
            raise ValueError(f"--n-actors must be >= 1, got {args.n_actors}")
        with torch.random.fork_rng():  # nn.Module init draws from the global RNG; keep it local
            torch.manual_seed(args.seed)
            actors = [
                Actor(DEFAULT_SPEC, hidden_size=args.hidden, recurrent=args.algo != "maddpg")
                for _ in range(args.n_actors)
            ]
        meta = {
            "algo": args.algo,
            "sharing": "none" if args.n_actors > 1 else "all",
            "train_config": {"untrained": True, "seed": args.seed, "hidden_size": args.hidden},
        }
        spec = DEFAULT_SPEC
    else:
        try:
            from mardpg_train.checkpoint import load_actors
        except ImportError:
            raise ValueError(
                "--checkpoint needs mardpg_train.checkpoint.load_actors, which this tree "
                "does not have yet; "
                "use --untrained"
            ) from None
        if not Path(args.checkpoint).exists():
            raise FileNotFoundError(f"checkpoint {args.checkpoint} does not exist")
        actors, meta = load_actors(args.checkpoint)
        spec = getattr(actors[0], "spec", DEFAULT_SPEC)
        metrics = metrics if metrics is not None else (meta.get("metrics") or meta.get("eval"))
        training = {k: meta[k] for k in ("wall_s", "updates", "env_steps", "episodes") if k in meta}
    paths = export_actors(
        actors,
        args.out,
        algo=str(meta.get("algo", args.algo)),
        sharing=str(meta.get("sharing", "unknown")),
        train_config=meta.get("train_config")
        or meta.get("config")
        or {k: v for k, v in meta.items() if k not in ("spec_json", "metrics")},
        metrics=metrics,
        spec=spec,
        training=training,
        notes=notes,
    )
    for pth in paths:
        print(f"wrote {pth}")
    print(f"wrote {Path(args.out) / 'MODEL_CARD.md'}")
    return 0
