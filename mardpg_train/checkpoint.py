"""Checkpoints: atomic writes, resume state, and the actor loaders other layers use.

A run folder holds ``config.json``, ``checkpoint.pt`` (the latest full state: learner,
collector, counters; its replay lives beside it in ``replay-<updates>.npz``) and
``best.pt`` (actors + metadata of the best evaluation). Every file is written to a
temporary name, fsynced and renamed, so a kill at any moment leaves the previous
checkpoint intact; the replay file is written before the checkpoint that names it.

:func:`load_actors` reads either file and returns the actors and their metadata (algo,
sharing, spec JSON, train config, eval metrics) — ``mardpg export`` and ``mardpg eval``
call it (via :func:`load_policy`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from mardpg_core.spec import Spec

from .config import drop_retired
from .networks import ActorGroup

FORMAT = "mardpg-train-checkpoint/1"


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    except OSError:
        pass


def actors_meta(cfg, spec: Spec, eval_metrics: dict | None, counters: dict) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "algo": cfg.algo,
        "sharing": cfg.sharing,
        "recurrent": cfg.recurrent,
        "centralized": cfg.centralized,
        "n_agents": cfg.uavs,
        "hidden_size": cfg.actor_hidden,
        "conv_channels": cfg.conv_channels,
        "enc_dim": cfg.enc_dim,
        "spec_json": spec.to_json(),
        "spec_hash": spec.hash(),
        "train_config": cfg.to_dict(),
        "eval": eval_metrics,
        **counters,
    }


def resolve(path: str | os.PathLike) -> Path:
    """A checkpoint file, or a run folder (its best.pt, else checkpoint.pt)."""
    p = Path(path)
    if p.is_dir():
        for name in ("best.pt", "checkpoint.pt"):
            if (p / name).is_file():
                return p / name
        raise FileNotFoundError(f"run folder {p} has no best.pt or checkpoint.pt")
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    return p


def _load(path: Path) -> dict[str, Any]:
    try:
        d = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"checkpoint {path} cannot be read: {type(e).__name__}: {e}") from None
    if not isinstance(d, dict) or d.get("meta", {}).get("format") != FORMAT:
        raise ValueError(f"{path} is not a mardpg_train checkpoint ({FORMAT})")
    return d


def build_group(meta: dict[str, Any]) -> ActorGroup:
    # checkpoints of older builds record actor_base; only the default (no base) loads
    drop_retired({k: v for k, v in meta.items() if k == "actor_base"}, "checkpoint")
    spec = Spec.from_json(meta["spec_json"])
    return ActorGroup(
        spec,
        meta["n_agents"],
        meta["sharing"],
        meta["hidden_size"],
        meta["recurrent"],
        meta["conv_channels"],
        meta["enc_dim"],
    )


def load_actor_group(path: str | os.PathLike):
    """``(group: ActorGroup, meta: dict)`` from a checkpoint file or run folder."""
    p = resolve(path)
    d = _load(p)
    meta = d["meta"]
    group = build_group(meta)
    group.load_state_dict(d["actors"])
    group.eval()
    return group, dict(meta, path=str(p))


def load_actors(path: str | os.PathLike):
    """``(actors: list[Actor], meta: dict)`` from a checkpoint file or run folder.

    UAV ``i`` of a team is flown by ``actors[i % len(actors)]``. With ``sharing='lower'``
    the actors share one encoder module (exporting each actor exports the encoder too).
    """
    group, meta = load_actor_group(path)
    return list(group.actors), meta


def write_selected(src: str | os.PathLike, dst: str | os.PathLike, selection: dict) -> Path:
    """Copy checkpoint ``src``'s actors and metadata to ``dst`` (atomic), with ``selection``
    (how it was chosen: worlds, episodes, figures) in ``meta["selection"]``. Learner and
    collector state are left behind: the copy is what ``best.pt`` is, a policy file."""
    d = _load(resolve(src))
    out = Path(dst)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_torch_save({"meta": dict(d["meta"], selection=selection), "actors": d["actors"]}, out)
    return out


def average_actors(paths: list[str | os.PathLike]) -> dict[str, torch.Tensor]:
    """The uniform average of the actor weights in checkpoint files ``paths`` (one architecture;
    summed in float64, stored in each tensor's own dtype): a stochastic weight average (SWA,
    Izmailov et al. 2018) over a run's kept evaluations."""
    if not paths:
        raise ValueError("average_actors needs at least one checkpoint")
    states = [_load(resolve(p))["actors"] for p in paths]
    keys = set(states[0])
    for p, st in zip(paths, states, strict=True):
        if set(st) != keys or any(st[k].shape != states[0][k].shape for k in keys):
            raise ValueError(f"{p}: its actors differ in shape from {paths[0]}'s; cannot average")
    return {
        k: (sum(st[k].double() for st in states) / len(states)).to(states[0][k].dtype)
        for k in states[0]
    }


def load_policy(path: str | os.PathLike, name: str | None = None):
    """A :class:`~mardpg_train.policy.NumpyPolicy` from a checkpoint file or run folder."""
    from .policy import NumpyPolicy

    actors, meta = load_actors(path)
    return NumpyPolicy(actors, name=name or meta["algo"])
