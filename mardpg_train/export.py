"""Export trained actors to ONNX with the observation/action spec inside the file.

One actor -> one ``.onnx`` file:

* recurrent actor: inputs ``obs`` (B, obs_dim) float32, ``h`` (B, H), ``c`` (B, H);
  outputs ``action`` (B, 2), ``h_out`` (B, H), ``c_out`` (B, H). The LSTM state is
  carried explicitly by the caller (the onboard runtime owns it). We use (B, H)
  rather than PyTorch's (1, B, H) so that agents batch along one axis.
* feed-forward actor: input ``obs``, output ``action``.

The batch axis is dynamic; the opset is pinned (:data:`OPSET`). ``metadata_props``
carry the spec JSON and hash, algorithm, agent index, sharing, training config,
code version and evaluation metrics (see :data:`METADATA_KEYS`), so a file is
self-describing and the runtime can refuse a model whose spec it cannot honour.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from mardpg_core.spec import Spec

OPSET = 17
FORMAT_VERSION = 1
METADATA_KEYS = (
    "mardpg_format",
    "spec_json",
    "spec_hash",
    "algo",
    "agent_index",
    "sharing",
    "recurrent",
    "hidden_size",
    "train_config",
    "code_version",
    "metrics",
    "opset",
)


class _RecurrentStep(nn.Module):
    """(obs (B, D), h (B, H), c (B, H)) -> (action (B, 2), h_out (B, H), c_out (B, H))."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        act, h2, c2 = self.actor.step(obs, h.unsqueeze(0), c.unsqueeze(0))
        return act, h2.squeeze(0), c2.squeeze(0)


class _FeedForwardStep(nn.Module):
    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor):
        act, _, _ = self.actor.step(obs)
        return act


def code_version() -> str:
    """Package version plus the git commit of the tree (``+dirty`` when modified), if known."""
    from importlib.metadata import PackageNotFoundError, version

    try:  # the installed distribution's version (not the CLI package: train sits below it)
        ver = version("mardpg-nav")
    except PackageNotFoundError:  # pragma: no cover - a source tree that was never installed
        ver = "unknown"
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        if sha:
            dirty = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=root,
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
            return f"{ver}+g{sha}{'.dirty' if dirty else ''}"
    except (OSError, subprocess.SubprocessError):
        pass
    return ver


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a model file is for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def export_actor(
    actor: nn.Module,
    path: str | os.PathLike,
    *,
    algo: str,
    agent_index: int,
    sharing: str,
    train_config: dict,
    metrics: dict | None,
    spec: Spec,
) -> Path:
    """Write ``actor`` to ``path`` as ONNX (opset :data:`OPSET`) with metadata; returns the path.

    ``spec`` must equal ``actor.spec`` (the file promises the observation layout the
    network was trained on). The file is checked with ``onnx.checker`` and written
    atomically (temporary file + ``os.replace``).
    """
    import onnx

    path = Path(path)
    actor_spec = getattr(actor, "spec", spec)
    if actor_spec.hash() != spec.hash():
        raise ValueError(
            f"spec hash {spec.hash()} does not match the actor's spec hash {actor_spec.hash()}"
        )
    recurrent = bool(getattr(actor, "recurrent", False))
    hidden = int(getattr(actor, "hidden_size", 0))
    was_training = actor.training
    actor.eval()
    obs = torch.zeros(2, spec.obs_dim, dtype=torch.float32)
    if recurrent:
        module: nn.Module = _RecurrentStep(actor)
        args: tuple = (obs, torch.zeros(2, hidden), torch.zeros(2, hidden))
        inputs, outputs = ["obs", "h", "c"], ["action", "h_out", "c_out"]
    else:
        module = _FeedForwardStep(actor)
        args = (obs,)
        inputs, outputs = ["obs"], ["action"]
    dyn = {name: {0: "batch"} for name in inputs + outputs}
    buf = io.BytesIO()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the tracer's LSTM batch-size/shape-check warnings do not apply (h0/c0 are graph
            # inputs, parity is tested); the legacy exporter's deprecation notice is known
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                args,
                buf,
                input_names=inputs,
                output_names=outputs,
                dynamic_axes=dyn,
                opset_version=OPSET,
                do_constant_folding=True,
                dynamo=False,
            )
    finally:
        actor.train(was_training)
    model = onnx.load_from_string(buf.getvalue())
    meta = {
        "mardpg_format": str(FORMAT_VERSION),
        "spec_json": spec.to_json(),
        "spec_hash": spec.hash(),
        "algo": str(algo),
        "agent_index": str(int(agent_index)),
        "sharing": str(sharing),
        "recurrent": "1" if recurrent else "0",
        "hidden_size": str(hidden),
        "train_config": json.dumps(train_config or {}, sort_keys=True, default=str),
        "code_version": code_version(),
        "metrics": json.dumps(metrics or {}, sort_keys=True, default=str),
        "opset": str(OPSET),
    }
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    model.producer_name = "mardpg-nav"
    model.producer_version = meta["code_version"]
    onnx.checker.check_model(model)
    _atomic_write_bytes(path, model.SerializeToString())
    return path


def _training_section(train_config: dict, training: dict | None) -> list[str]:
    """Wall time, machine and the exact command of the run behind a checkpoint."""
    if not training:
        return []
    import platform

    from .config import train_command

    lines = ["## Training", ""]
    if "wall_s" in training:
        lines.append(f"- wall time: {training['wall_s'] / 60:.1f} min (across resumes)")
    for k in ("updates", "env_steps", "episodes"):
        if k in training:
            lines.append(f"- {k.replace('_', ' ')}: {training[k]}")
    lines.append(
        f"- exported on: {platform.platform()}, {os.cpu_count()} CPUs, "
        f"python {platform.python_version()}, torch {torch.__version__}"
    )
    if train_config and "algo" in train_config:
        lines += ["", "Command:", "", "```", train_command(train_config), "```"]
    return lines + [""]


def _model_card(
    files: Sequence[Path],
    *,
    algo: str,
    sharing: str,
    spec: Spec,
    train_config: dict,
    metrics: dict | None,
    recurrent: bool,
    training: dict | None = None,
    notes: str | None = None,
) -> str:
    lines = [
        f"# Model card: {algo}",
        "",
        f"- files: {', '.join(p.name for p in files)} (UAV i uses file i % {len(files)})",
        f"- algorithm: {algo}; sharing: {sharing}; recurrent: {recurrent}",
        f"- spec hash: {spec.hash()}",
        f"- code version: {code_version()}",
        f"- ONNX opset {OPSET}; inputs obs (B, {spec.obs_dim})"
        + (
            ", h (B, H), c (B, H); outputs action (B, 2), h_out, c_out"
            if recurrent
            else "; output action (B, 2)"
        ),
        "",
        *([notes.rstrip(), ""] if notes else []),
        *_training_section(train_config, training),
        "## Spec",
        "",
        "```json",
        json.dumps(spec.to_dict(), indent=2, sort_keys=True),
        "```",
        "",
        "## Training config",
        "",
        "```json",
        json.dumps(train_config or {}, indent=2, sort_keys=True, default=str),
        "```",
        "",
        "## Evaluation metrics at export",
        "",
        "```json",
        json.dumps(metrics or {}, indent=2, sort_keys=True, default=str),
        "```",
        "",
        "Regenerate: `mardpg export --checkpoint CHECKPOINT --out DIR`.",
        "",
    ]
    return "\n".join(lines)


def export_actors(
    actors: Sequence[nn.Module],
    out_dir: str | os.PathLike,
    *,
    algo: str,
    sharing: str,
    train_config: dict,
    metrics: dict | None,
    spec: Spec,
    training: dict | None = None,
    notes: str | None = None,
) -> list[Path]:
    """Export a team: one actor -> ``actor.onnx``; k actors -> ``actor_0.onnx … actor_{k-1}.onnx``.

    Also writes ``MODEL_CARD.md`` (with ``training``: wall time, counters, machine and the
    ``mardpg train`` command; ``notes``: markdown placed after the header, e.g. the held-out
    evaluation). Returns the ONNX paths in agent order.
    """
    if len(actors) == 0:
        raise ValueError("export_actors needs at least one actor, got none")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = ["actor.onnx"] if len(actors) == 1 else [f"actor_{i}.onnx" for i in range(len(actors))]
    paths = [
        export_actor(
            a,
            out / n,
            algo=algo,
            agent_index=i,
            sharing=sharing,
            train_config=train_config,
            metrics=metrics,
            spec=spec,
        )
        for i, (a, n) in enumerate(zip(actors, names, strict=True))
    ]
    card = _model_card(
        paths,
        algo=algo,
        sharing=sharing,
        spec=spec,
        train_config=train_config,
        metrics=metrics,
        recurrent=bool(getattr(actors[0], "recurrent", False)),
        training=training,
        notes=notes,
    )
    _atomic_write_bytes(out / "MODEL_CARD.md", card.encode())
    return paths
