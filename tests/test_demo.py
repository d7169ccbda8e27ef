"""`mardpg demo` (the README's main job): both of its paths run and leave their outputs."""

import json
import socket

import pytest
from pngcheck import assert_colours, pixels_of, read_png

from mardpg_nav.cli import main


def _free_port_block(n: int) -> int:
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n < 65000:
            try:
                socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
                for i, s in enumerate(socks):
                    s.bind(("127.0.0.1", base + i))
                for s in socks:
                    s.close()
                return base
            except OSError:
                for s in socks:
                    s.close()
    raise RuntimeError("no free port block")


def _hil_demo(out, *extra: str) -> int:
    """`mardpg demo` through HIL with 2 UAVs for 1 episode on free ports, plus ``extra``."""
    return main(
        [
            "demo",
            *extra,
            "--uavs",
            "2",
            "--episodes",
            "1",
            "--out",
            str(out),
            "--base-port",
            str(_free_port_block(2)),
        ]
    )


def test_demo_flies_a_model_through_hil(tmp_path, capsys):
    from fixture_models import export_goal_seeker

    model = export_goal_seeker(tmp_path / "actor.onnx")
    out = tmp_path / "out"
    rc = _hil_demo(out, "--model", str(model), "--density", "0.0")
    assert rc == 0
    table = capsys.readouterr().out
    assert "| pillars | 0 | 2 |" in table and "hil:" in table
    report = json.loads((out / "demo.json").read_text())
    (overall,) = report["overall"].values()  # one policy
    assert overall["success_rate"] == pytest.approx(1.0)  # free space: both arrive
    _check_lockstep_ticks(report, overall)
    img = read_png(out / "demo_trajectories.png", (12, 5.5))
    assert pixels_of(img, "tab:green") > 200  # both paths drawn as arrived, not just the legend


def _check_lockstep_ticks(report: dict, overall: dict) -> list[dict]:
    """Lock-step HIL: every runtime ticks on every simulator step until the episode ends (no
    missed period), and a UAV that arrived decided one policy step per step it flew (its
    flight time). Returns the episode's runtime summaries."""
    h = report["hil"]
    (ep,) = h["episodes"]
    runtimes = ep["runtimes"]
    ticks = [rt["counts"]["ticks"] for rt in runtimes]
    assert len(set(ticks)) == 1 and h["runtime_ticks"] == sum(ticks)
    assert h["runtime_missed_periods"] == 0
    arrived = [rt["policy_ticks"] for rt, o in zip(runtimes, ep["outcome"], strict=True) if o == 1]
    assert arrived, ep["outcome"]
    assert max(arrived) < ticks[0]  # set-up ticks come first
    assert sum(arrived) == round(overall["flight_time_s"] / 0.1 * len(arrived))
    assert h["policy_ticks"] == sum(rt["policy_ticks"] for rt in runtimes)
    return runtimes


def test_demo_flies_the_model_under_the_shield(tmp_path, capsys):
    from fixture_models import export_goal_seeker

    model = export_goal_seeker(tmp_path / "actor.onnx")
    out = tmp_path / "out"
    rc = _hil_demo(out, "--model", str(model), "--shield", "--density", "0.0")
    assert rc == 0
    report = json.loads((out / "demo.json").read_text())
    (overall,) = report["overall"].values()  # one policy
    assert overall["policy"] == "hil:actor.onnx+shield"
    assert overall["success_rate"] == pytest.approx(1.0)
    runtimes = _check_lockstep_ticks(report, overall)
    # the shield decides every policy step; lock-step is deterministic: its vetoes are exact
    assert [rt["counts"]["shield_decisions"] for rt in runtimes] == [121, 123]
    assert [rt["policy_ticks"] for rt in runtimes] == [121, 123]
    assert [rt["counts"]["shield_vetoes"] for rt in runtimes] == [81, 83]
    assert main(["demo", "--baselines", "--shield", "--out", str(out)]) == 2
    assert "--shield needs a model" in capsys.readouterr().err


def test_demo_without_model_runs_the_baselines(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "demo",
            "--model",
            str(tmp_path / "missing"),
            "--baselines",
            "--episodes",
            "1",
            "--uavs",
            "2",
            "--out",
            str(out),
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    table = capsys.readouterr().out
    assert "greedy" in table and "orca3d" in table
    img = read_png(out / "demo_trajectories.png", (12, 5.5))
    assert_colours(img, ["tab:blue", "gold", "0.75"])  # starts, goals, pillars


def test_demo_rejects_a_bad_model_path(tmp_path, capsys):
    rc = main(["demo", "--model", str(tmp_path / "nope.txt")])
    assert rc == 2
    assert "--model" in capsys.readouterr().err


def test_demo_default_flies_the_shipped_mardpg(tmp_path, capsys):
    """`make demo` = `mardpg demo` with its defaults: the shipped onnx_models/mardpg through HIL."""
    from mardpg_nav.commands.demo import DEFAULT_MODEL

    assert any(DEFAULT_MODEL.glob("actor*.onnx")), f"no shipped model in {DEFAULT_MODEL}"
    out = tmp_path / "out"
    rc = _hil_demo(out)
    assert rc == 0
    assert "hil:" in capsys.readouterr().out
    report = json.loads((out / "demo.json").read_text())
    (overall,) = report["overall"].values()  # one policy
    assert overall["episodes"] == 1
    _check_lockstep_ticks(report, overall)
