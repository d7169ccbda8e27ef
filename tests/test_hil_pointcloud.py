"""HIL with the point-cloud source: PyBullet ray grid -> PointCloud2 over DDS -> runtimes -> same
outcomes as eval."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("onnxruntime")
pytest.importorskip("cyclonedds")

from hil.bridge import cloud_grid  # noqa: E402
from hil.launcher import HilConfig, run_hil  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC, Spec, ray_directions_body  # noqa: E402


def _port(offset: int) -> int:
    w = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    wi = int(w[2:]) if w.startswith("gw") and w[2:].isdigit() else 0
    return 26000 + 1000 * wi + offset


@pytest.fixture(scope="module")
def goal_seeker(tmp_path_factory) -> str:
    from fixture_models import export_goal_seeker

    return str(export_goal_seeker(tmp_path_factory.mktemp("gs") / "actor.onnx"))


def test_cloud_grid_spans_the_fan_and_its_cone():
    g = cloud_grid(DEFAULT_SPEC, 2.5)
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0)
    # 2.5 deg (the default) puts a grid point on every ray of the default spec
    cos = ray_directions_body(DEFAULT_SPEC) @ g.T
    assert np.allclose(cos.max(axis=1), 1.0) and len(g) == 51 * 39
    # 2 deg: the +-22.5 and +-45 deg rows lie 0.5 and 1 deg from the nearest grid points (tolerance
    # 1.5)
    cos2 = ray_directions_body(DEFAULT_SPEC) @ cloud_grid(DEFAULT_SPEC, 2.0).T
    assert np.degrees(np.arccos(np.clip(cos2.max(axis=1), -1, 1))).max() == pytest.approx(
        1.0, abs=1e-6
    )
    wide = cloud_grid(Spec(ray_cone_half_angle_deg=10.0), 2.5)
    assert len(wide) > len(g)
    with pytest.raises(ValueError, match="cloud grid spacing"):
        cloud_grid(DEFAULT_SPEC, 0.0)


def test_lockstep_pointcloud_parity_with_eval(goal_seeker, tmp_path):
    """Same policy, same worlds: runtimes reading PointCloud2 over DDS give eval's per-agent
    outcomes."""
    from deploy.policy import OnnxPolicy
    from mardpg_sim.core import SimConfig
    from mardpg_sim.evaluation import eval_seeds, evaluate_records

    n, eps, dens = 3, 2, 0.05
    rep = run_hil(
        HilConfig(
            model=goal_seeker,
            uavs=n,
            density=dens,
            episodes=eps,
            base_port=_port(0),
            sensors="pointcloud",
            log_dir=str(tmp_path),
        )
    )
    ref = evaluate_records(
        OnnxPolicy(goal_seeker), SimConfig(uavs=n, density=dens), eval_seeds(0, eps)
    )
    hil_out = np.concatenate([r.outcome for r in rep["_records"]])
    ref_out = np.concatenate([r.outcome for r in ref])
    assert abs(np.mean(hil_out == 1) - np.mean(ref_out == 1)) <= 0.03
    assert (hil_out == ref_out).mean() >= 0.9, (hil_out, ref_out)
    for ep in rep["hil"]["episodes"]:
        for rt in ep["runtimes"]:
            assert "POLICY" in rt["states"] and "hold_reasons" not in rt["counts"]
            log = json.loads(Path(rt["log"]).read_text())
            assert "pointcloud ranges fill the 25 rays" in log["transitions"][0]["reason"]
