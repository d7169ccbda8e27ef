"""ONNX actors in onnxruntime, with the LSTM state carried per agent.

``OnnxPolicy(path)`` takes one ``.onnx`` file or a folder holding ``actor.onnx``
(one actor shared by every UAV) or ``actor_0.onnx … actor_{k-1}.onnx`` (UAV i uses
file ``i % k``). The observation/action spec is read from the files' metadata and
checked against the caller's spec: a model trained on another sensor layout,
range or speed is refused with one clear ValueError.

Depends on numpy and onnxruntime only (plus the pure-numpy ``mardpg_core.spec``).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from mardpg_core.spec import Spec


def _session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ValueError(f"model file {path} is not a loadable ONNX model: {e}") from None


def _parse_metadata(path: Path, raw: dict[str, str]) -> dict[str, Any]:
    if "spec_json" not in raw:
        raise ValueError(
            f"model file {path} has no 'spec_json' metadata; export it with `mardpg export`"
        )
    meta: dict[str, Any] = dict(raw)
    for k in ("train_config", "metrics"):
        if k in meta:
            try:
                meta[k] = json.loads(meta[k])
            except json.JSONDecodeError:
                pass
    for k in ("agent_index", "hidden_size", "opset", "mardpg_format"):
        if k in meta:
            meta[k] = int(meta[k])
    meta["recurrent"] = meta.get("recurrent", "0") == "1"
    return meta


def model_files(path: str | os.PathLike) -> list[Path]:
    """The ONNX files behind ``path`` in agent order (see the module docstring)."""
    p = Path(path)
    if p.is_file():
        return [p]
    if not p.exists():
        raise FileNotFoundError(f"model path {p} does not exist")
    if (p / "actor.onnx").is_file():
        return [p / "actor.onnx"]
    numbered = {}
    for f in p.glob("actor_*.onnx"):
        m = re.fullmatch(r"actor_(\d+)\.onnx", f.name)
        if m:
            numbered[int(m.group(1))] = f
    if not numbered:
        raise ValueError(f"model folder {p} holds neither actor.onnx nor actor_0.onnx")
    k = len(numbered)
    if sorted(numbered) != list(range(k)):
        raise ValueError(
            f"model folder {p} must hold actor_0.onnx … actor_{k - 1}.onnx without gaps"
        )
    return [numbered[i] for i in range(k)]


class OnnxPolicy:
    """Evaluation :class:`mardpg_sim.policy.Policy` and runtime policy over exported actors.

    Attributes: ``spec`` (Spec from the metadata), ``recurrent``, ``hidden_size``,
    ``metadata`` (dict of the first file; ``metadatas`` for all), ``n_files``.
    """

    def __init__(self, path: str | os.PathLike, spec: Spec | None = None, name: str | None = None):
        self.files = model_files(path)
        self.sessions = [_session(f) for f in self.files]
        self.metadatas = [
            _parse_metadata(f, s.get_modelmeta().custom_metadata_map)
            for f, s in zip(self.files, self.sessions, strict=True)
        ]
        self.metadata = self.metadatas[0]
        self.spec = Spec.from_json(self.metadata["spec_json"])
        for f, m in zip(self.files, self.metadatas, strict=True):
            fs = Spec.from_json(m["spec_json"])
            if m.get("spec_hash", fs.hash()) != fs.hash():
                raise ValueError(
                    f"model file {f} says spec hash {m['spec_hash']} but its spec JSON "
                    f"hashes to {fs.hash()}"
                )
            if fs.hash() != self.spec.hash():
                raise ValueError(f"model file {f} has a different spec from {self.files[0]}")
        self.recurrent = bool(self.metadata["recurrent"])
        self.hidden_size = int(self.metadata.get("hidden_size", 0)) if self.recurrent else 0
        if any(m["recurrent"] != self.recurrent for m in self.metadatas):
            raise ValueError(f"model folder {path} mixes recurrent and feed-forward actors")
        if any(
            int(m.get("hidden_size", 0)) != int(self.metadata.get("hidden_size", 0))
            for m in self.metadatas
        ):
            raise ValueError(f"model folder {path} mixes LSTM hidden sizes")
        for f, s in zip(self.files, self.sessions, strict=True):
            ins = [i.name for i in s.get_inputs()]
            want = ["obs", "h", "c"] if self.recurrent else ["obs"]
            if ins != want:
                raise ValueError(f"model file {f} has inputs {ins}, expected {want}")
        self.name = name or f"onnx:{self.metadata.get('algo', Path(path).stem)}"
        self.n_files = len(self.files)
        if spec is not None:
            self.check_spec(spec)
        self._h = np.zeros((0, self.hidden_size), np.float32)
        self._c = np.zeros((0, self.hidden_size), np.float32)

    # --- spec -------------------------------------------------------------------------
    def check_spec(self, spec: Spec) -> None:
        """Raise ValueError unless ``spec`` is the spec the model was trained on."""
        if spec.hash() != self.spec.hash():
            diff = [k for k, v in spec.to_dict().items() if self.spec.to_dict().get(k) != v]
            raise ValueError(
                f"model {self.files[0]} was exported for spec {self.spec.hash()} but the "
                "environment "
                f"uses spec {spec.hash()} (differs in {', '.join(diff) or 'hash'})"
            )

    # --- state ----------------------------------------------------------------------
    def reset_n(self, n: int) -> None:
        """Zero the LSTM state of ``n`` agents."""
        self._h = np.zeros((n, self.hidden_size), np.float32)
        self._c = np.zeros((n, self.hidden_size), np.float32)

    def reset_agents(self, mask: np.ndarray) -> None:
        """Zero the LSTM state of the agents where ``mask`` (n,) is True."""
        m = np.asarray(mask, dtype=bool)
        self._h[m] = 0.0
        self._c[m] = 0.0

    @property
    def n_agents(self) -> int:
        return self._h.shape[0]

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(h, c), each (n_agents, H) float32 (copies)."""
        return self._h.copy(), self._c.copy()

    # --- inference --------------------------------------------------------------------
    def run_file(
        self, k: int, obs: np.ndarray, h: np.ndarray | None = None, c: np.ndarray | None = None
    ):
        """One session call on file ``k``: obs (B, D) -> (action (B, 2), h_out, c_out) float32."""
        feeds = {"obs": np.ascontiguousarray(obs, dtype=np.float32)}
        if self.recurrent:
            feeds["h"] = np.ascontiguousarray(h, dtype=np.float32)
            feeds["c"] = np.ascontiguousarray(c, dtype=np.float32)
            a, h2, c2 = self.sessions[k].run(None, feeds)
            return a, h2, c2
        (a,) = self.sessions[k].run(None, feeds)
        return a, h, c

    def step(self, obs: np.ndarray, agent_ids: np.ndarray | None = None) -> np.ndarray:
        """obs (m, obs_dim) of agents ``agent_ids`` (m,) -> actions (m, 2) float32; carries h/c.

        Agents sharing a file are batched into one session call. Outputs are not
        clipped or checked here: the runtime decides what a non-finite action means.
        """
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (m, {self.spec.obs_dim}), got {obs.shape}")
        ids = (
            np.arange(obs.shape[0]) if agent_ids is None else np.asarray(agent_ids, dtype=np.int64)
        )
        if ids.shape != (obs.shape[0],):
            raise ValueError(f"agent_ids must have shape ({obs.shape[0]},), got {ids.shape}")
        if ids.size and ids.max() >= self.n_agents:
            self._grow(int(ids.max()) + 1)
        out = np.empty((obs.shape[0], 2), np.float32)
        if self.n_files == 1:
            groups = [(0, slice(None))]
        else:
            fk = ids % self.n_files
            groups = [(k, np.nonzero(fk == k)[0]) for k in np.unique(fk)]
        for k, sel in groups:
            sid = ids[sel]
            if self.recurrent:
                a, h2, c2 = self.run_file(k, obs[sel], self._h[sid], self._c[sid])
                self._h[sid] = h2
                self._c[sid] = c2
            else:
                a, _, _ = self.run_file(k, obs[sel])
            out[sel] = a
        return out

    def step_one(self, obs: np.ndarray, agent_id: int) -> np.ndarray:
        """One agent's decision, the onboard runtime's path: obs (1, obs_dim) -> action (2,)
        float32.

        The same session call on the same inputs as ``step(obs, [agent_id])`` (the same result,
        bit for bit), without the batching bookkeeping; carries that agent's h/c."""
        o = np.ascontiguousarray(obs, dtype=np.float32).reshape(1, -1)
        if o.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (1, {self.spec.obs_dim}), got {np.shape(obs)}")
        i = int(agent_id)
        if i >= self.n_agents:
            self._grow(i + 1)
        sess = self.sessions[i % self.n_files]
        if not self.recurrent:
            (a,) = sess.run(None, {"obs": o})
            return a[0]
        a, h2, c2 = sess.run(None, {"obs": o, "h": self._h[i : i + 1], "c": self._c[i : i + 1]})
        self._h[i] = h2[0]
        self._c[i] = c2[0]
        return a[0]

    def _grow(self, n: int) -> None:
        h = np.zeros((n, self.hidden_size), np.float32)
        c = np.zeros((n, self.hidden_size), np.float32)
        h[: self.n_agents] = self._h
        c[: self.n_agents] = self._c
        self._h, self._c = h, c

    # --- mardpg_sim.policy.Policy -----------------------------------------------------
    def reset(self, sim: Any) -> None:
        sim_spec = getattr(sim, "spec", None) or getattr(getattr(sim, "config", None), "spec", None)
        if sim_spec is not None:
            self.check_spec(sim_spec)
        self.reset_n(int(sim.n_uavs))

    def act(self, obs: np.ndarray, sim: Any = None) -> np.ndarray:
        """obs (n_uavs, obs_dim) -> actions (n_uavs, 2) in [-1, 1] (tanh head)."""
        obs = np.asarray(obs, dtype=np.float32)
        if self.n_agents != obs.shape[0]:
            self.reset_n(obs.shape[0])
        return self.step(obs)
