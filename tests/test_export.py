"""ONNX export: parity with torch over whole episodes, metadata, checker, dynamic batch, spec
checks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from deploy.policy import OnnxPolicy  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC, Spec  # noqa: E402
from mardpg_train.export import OPSET, export_actor, export_actors  # noqa: E402
from mardpg_train.networks import Actor  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
KW = dict(algo="mardpg", sharing="none", train_config={"lr": 1e-3, "seed": 3}, spec=DEFAULT_SPEC)


def _actor(seed: int, recurrent: bool = True, hidden: int = 32) -> Actor:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return Actor(DEFAULT_SPEC, hidden_size=hidden, recurrent=recurrent).eval()


def _episode_obs(rng: np.random.Generator, t: int, b: int) -> np.ndarray:
    """(T, B, 30) plausible observations: angles in [-1, 1], rays in [0, 1], goal terms."""
    obs = rng.uniform(-1, 1, size=(t, b, DEFAULT_SPEC.obs_dim)).astype(np.float32)
    obs[..., 2:27] = rng.uniform(0, 1, size=(t, b, 25))
    obs[..., 27] = rng.uniform(0, 3, size=(t, b))
    return obs


def _torch_episode(actor: Actor, obs: np.ndarray) -> np.ndarray:
    t, b, _ = obs.shape
    h, c = actor.initial_state(b) if actor.recurrent else (None, None)
    out = []
    with torch.inference_mode():
        for k in range(t):
            a, h, c = actor.step(torch.from_numpy(obs[k]), h, c)
            out.append(a.numpy())
    return np.stack(out)


def _onnx_episode(path, obs: np.ndarray) -> np.ndarray:
    pol = OnnxPolicy(path)
    pol.reset_n(obs.shape[1])
    return np.stack([pol.step(o) for o in obs])


@pytest.mark.parametrize("recurrent", [True, False])
def test_parity_whole_episode(tmp_path, recurrent):
    actor = _actor(1, recurrent)
    path = export_actor(actor, tmp_path / "a.onnx", agent_index=0, metrics={"success": 0.9}, **KW)
    obs = _episode_obs(np.random.default_rng(0), 300, 4)
    ref = _torch_episode(actor, obs)
    got = _onnx_episode(path, obs)
    assert np.max(np.abs(got - ref)) <= 1e-5
    # the state really carries: a fresh state gives a different action late in the episode
    if recurrent:
        pol2 = OnnxPolicy(path)
        pol2.reset_n(4)
        assert np.max(np.abs(pol2.step(obs[-1]) - got[-1])) > 1e-4


def test_metadata_checker_and_dynamic_batch(tmp_path):
    actor = _actor(2)
    path = export_actor(
        actor, tmp_path / "a.onnx", agent_index=3, metrics={"success_rate": 0.75}, **KW
    )
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert model.opset_import[0].version == OPSET
    meta = {p.key: p.value for p in model.metadata_props}
    assert Spec.from_json(meta["spec_json"]) == DEFAULT_SPEC
    assert meta["spec_hash"] == DEFAULT_SPEC.hash()
    assert meta["algo"] == "mardpg" and meta["agent_index"] == "3" and meta["sharing"] == "none"
    assert json.loads(meta["train_config"]) == {"lr": 1e-3, "seed": 3}
    assert json.loads(meta["metrics"]) == {"success_rate": 0.75}
    assert meta["code_version"].startswith("0.1.0")
    assert [i.name for i in model.graph.input] == ["obs", "h", "c"]
    assert [o.name for o in model.graph.output] == ["action", "h_out", "c_out"]
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    pol = OnnxPolicy(path)
    assert (
        pol.recurrent and pol.hidden_size == 32 and pol.metadata["metrics"]["success_rate"] == 0.75
    )
    for b in (1, 7):
        a, h, c = pol.run_file(
            0, np.zeros((b, 30), np.float32), np.zeros((b, 32)), np.zeros((b, 32))
        )
        assert a.shape == (b, 2) and h.shape == (b, 32) and c.shape == (b, 32)
    ff = export_actor(
        _actor(2, recurrent=False), tmp_path / "ff.onnx", agent_index=0, metrics=None, **KW
    )
    assert [i.name for i in onnx.load(str(ff)).graph.input] == ["obs"]


def test_folder_export_per_agent_files(tmp_path):
    actors = [_actor(s) for s in (10, 11, 12)]
    paths = export_actors(
        actors,
        tmp_path / "team",
        algo="mardpg",
        sharing="encoder",
        train_config={},
        metrics=None,
        spec=DEFAULT_SPEC,
    )
    assert [p.name for p in paths] == ["actor_0.onnx", "actor_1.onnx", "actor_2.onnx"]
    assert (tmp_path / "team" / "MODEL_CARD.md").read_text().startswith("# Model card")
    n = 5  # UAV i uses file i % 3, agents sharing a file are batched
    obs = _episode_obs(np.random.default_rng(1), 40, n)
    pol = OnnxPolicy(tmp_path / "team")
    assert pol.n_files == 3
    pol.reset(type("Sim", (), {"n_uavs": n, "spec": DEFAULT_SPEC})())
    got = np.stack([pol.act(o, None) for o in obs])
    for i in range(n):
        ref = _torch_episode(actors[i % 3], obs[:, i : i + 1])
        assert np.max(np.abs(got[:, i] - ref[:, 0])) <= 1e-5
    # resetting one agent's state only changes that agent
    pol.reset_agents(np.array([True, False, False, False, False]))
    assert np.all(pol.state[0][0] == 0) and np.any(pol.state[0][1] != 0)


def test_spec_mismatch_refused(tmp_path):
    path = export_actor(_actor(3), tmp_path / "a.onnx", agent_index=0, metrics=None, **KW)
    other = Spec(range_max_m=12.0)
    with pytest.raises(ValueError, match="range_max_m"):
        OnnxPolicy(path, spec=other)
    pol = OnnxPolicy(path)
    with pytest.raises(ValueError, match="was exported for spec"):
        pol.reset(type("Sim", (), {"n_uavs": 2, "spec": other})())
    with pytest.raises(ValueError, match="spec hash"):
        export_actor(
            _actor(3),
            tmp_path / "b.onnx",
            agent_index=0,
            metrics=None,
            algo="x",
            sharing="none",
            train_config={},
            spec=other,
        )
    # a tampered hash is caught too
    m = onnx.load(str(path))
    for p in m.metadata_props:
        if p.key == "spec_hash":
            p.value = "0000000000000000"
    onnx.save(m, str(tmp_path / "bad.onnx"))
    with pytest.raises(ValueError, match="hashes to"):
        OnnxPolicy(tmp_path / "bad.onnx")


@pytest.mark.integration
def test_cli_export_untrained(tmp_path):
    out = tmp_path / "m"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "export",
            "--untrained",
            "--algo",
            "mardpg",
            "--n-actors",
            "2",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "MODEL_CARD.md",
        "actor_0.onnx",
        "actor_1.onnx",
    ]
    pol = OnnxPolicy(out)
    assert pol.metadata["train_config"]["untrained"] is True
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mardpg_nav.cli",
            "export",
            "--checkpoint",
            str(tmp_path / "nope.pt"),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "error:" in r.stderr
