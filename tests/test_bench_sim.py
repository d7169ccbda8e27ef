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


def test_bench_sim_times_resets_when_asked(tmp_path, capsys):
    pytest.importorskip("pybullet")
    from mardpg_nav.cli import main

    out = tmp_path / "bench.json"
    argv = ["bench", "sim", "--scene", "pillars", "--uavs", "2", "--densities", "0.1"]
    rc = main([*argv, "--steps", "2", "--resets", "3", "--clock", "cpu", "--json", str(out)])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    reset = [ln.split() for ln in lines if ln.startswith("reset ")]
    assert len(reset) == 1 and reset[0][1:4] == ["pillars", "2", "0.10"]
    assert float(reset[0][4]) > 0 and "MultiUAVSim.reset" in lines[-2]
    (r,) = json.loads(out.read_text())["resets"]
    assert (r["scene"], r["uavs"], r["density"], r["resets"]) == ("pillars", 2, 0.1, 3)
    assert r["reset_us"] == pytest.approx(float(reset[0][4]), abs=0.5)


def test_bench_sim_rejects_negative_resets(capsys):
    from mardpg_nav.cli import main

    rc = main(["bench", "sim", "--uavs", "1", "--densities", "0.1", "--resets", "-1"])
    assert rc == 2
    cap = capsys.readouterr()
    assert cap.err.strip() == "mardpg bench: error: --resets must be >= 0, got -1"
    assert cap.out == ""
