"""The shipped models in onnx_models/: they load, match the spec, pass export parity against
their training checkpoint, and fly a small fixed evaluation exactly as when they shipped."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

from deploy.policy import OnnxPolicy, model_files  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "onnx_models"
SHIPPED = sorted(p.name for p in MODELS.iterdir() if p.is_dir() and any(p.glob("*.onnx")))
# the pinned figures of each model on the fixed evaluation below (deterministic: the same
# worlds, the same ONNX inference); the larger evaluations are in MODEL_CARD.md / RESULTS.md
PINNED = json.loads((MODELS / "regression.json").read_text())


def test_mardpg_is_shipped():
    assert "mardpg" in SHIPPED, f"onnx_models/mardpg/ has no ONNX actor (shipped: {SHIPPED})"
    assert set(SHIPPED) <= set(PINNED), "every shipped model needs its figures in regression.json"


@pytest.mark.parametrize("name", SHIPPED)
def test_loads_matches_spec_and_has_a_card(name):
    folder = MODELS / name
    pol = OnnxPolicy(folder)
    pol.check_spec(DEFAULT_SPEC)
    assert pol.metadata["algo"] == name
    card = (folder / "MODEL_CARD.md").read_text()
    for needle in ("mardpg train", "wall time", "spec hash", DEFAULT_SPEC.hash()):
        assert needle in card, f"{name}/MODEL_CARD.md lacks {needle!r}"


@pytest.mark.parametrize("name", SHIPPED)
def test_export_parity_with_the_training_checkpoint(name):
    from mardpg_train.checkpoint import load_actors

    folder = MODELS / name
    actors, meta = load_actors(folder / "actors.pt")
    files = model_files(folder)
    assert len(files) == len(actors)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, size=(60, 3, DEFAULT_SPEC.obs_dim)).astype(np.float32)
    obs[..., 2:27] = rng.uniform(0.05, 1, size=(60, 3, 25))
    obs[..., 27] = rng.uniform(0, 1.5, size=(60, 3))
    for actor, f in zip(actors, files, strict=True):
        actor.eval()
        h, c = actor.initial_state(3) if actor.recurrent else (None, None)
        pol = OnnxPolicy(f)
        pol.reset_n(3)
        worst = 0.0
        with torch.inference_mode():
            for o in obs:
                a, h, c = actor.step(torch.from_numpy(o), h, c)
                worst = max(worst, float(np.abs(pol.step(o) - a.numpy()).max()))
        assert worst <= 1e-5, f"{f.name}: ONNX differs from torch by {worst:.2e}"


@pytest.mark.parametrize("name", SHIPPED)
def test_pinned_figures_on_a_fixed_evaluation(name):
    pytest.importorskip("pybullet")
    from mardpg_sim.core import SimConfig
    from mardpg_sim.evaluation import eval_seeds, evaluate

    pin = PINNED[name]
    cfg = SimConfig(
        scene=pin["scene"],
        density=pin["density"],
        density_scale=pin["density_scale"],
        uavs=pin["uavs"],
    )
    res = evaluate(OnnxPolicy(MODELS / name), cfg, eval_seeds(pin["seed"], pin["episodes"]))
    flights = pin["episodes"] * pin["uavs"]
    want = pin["expected"]
    got = {
        k: round(res[f"{r}_rate"] * flights)
        for k, r in (("arrived", "success"), ("collided", "collision"), ("trapped", "trapped"))
    }
    assert got == {k: want[k] for k in got}, f"{name} on {pin}"
    assert res["path_efficiency"] == pytest.approx(want["path_efficiency"], rel=1e-9, abs=0)
    assert res["mean_reward"] == pytest.approx(want["mean_reward"], rel=1e-9, abs=0)
