"""`mardpg bench sim` prints what it measures and writes the same figures as JSON."""

import json

import pytest


def test_bench_sim_prints_its_columns_and_writes_json(tmp_path, capsys):
    pytest.importorskip("pybullet")
    from mardpg_nav.cli import main

    out = tmp_path / "bench.json"
    argv = ["bench", "sim", "--scene", "rings", "--uavs", "2,3", "--densities", "0.1"]
    rc = main([*argv, "--steps", "4", "--clock", "cpu", "--json", str(out)])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("cpu clock, one thread, 4 steps per row")
    assert lines[1].split()[:3] == ["scene", "uavs", "dens"]
    assert all(c in lines[1] for c in ("env/bare", "rays/s", "other µs", "Bullet %"))
    rows = [ln.split() for ln in lines[2:4]]
    assert [r[:2] for r in rows] == [["rings", "2"], ["rings", "3"]]
    assert all(len(r) == 11 for r in rows)
    data = json.loads(out.read_text())
    assert data["clock"] == "cpu" and len(data["results"]) == 2
    r = data["results"][1]
    assert r["uavs"] == 3 and r["scene"] == "rings"
    assert 0.0 <= r["bullet_ray_share"] <= 1.0
    assert r["rays_per_step"] <= 3 * 25
    assert r["env_over_bare_ray_ratio"] == pytest.approx(r["env_step_us"] / r["bare_ray_us"])
