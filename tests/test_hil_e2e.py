"""HIL end to end: bridge + mock autopilots + runtime processes over real UDP MAVLink sockets."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("onnxruntime")
pytest.importorskip("torch")

from procs import default_sigint  # noqa: E402

from hil.faults import FaultConfig  # noqa: E402
from hil.launcher import REPO_ROOT, HilConfig, run_hil  # noqa: E402


def _port(offset: int) -> int:
    """Distinct UDP ports per xdist worker and per test."""
    w = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    wi = int(w[2:]) if w.startswith("gw") and w[2:].isdigit() else 0
    return 21000 + 1000 * wi + offset


@pytest.fixture(scope="module")
def goal_seeker(tmp_path_factory) -> str:
    from fixture_models import export_goal_seeker

    return str(export_goal_seeker(tmp_path_factory.mktemp("gs") / "actor.onnx"))


@pytest.fixture(scope="module")
def lstm_actor(tmp_path_factory) -> str:
    import torch

    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_train.export import export_actors
    from mardpg_train.networks import Actor

    torch.manual_seed(3)
    out = tmp_path_factory.mktemp("lstm")
    export_actors(
        [Actor(DEFAULT_SPEC, hidden_size=32)],
        out,
        algo="mardpg",
        sharing="all",
        train_config={"untrained": True},
        metrics=None,
        spec=DEFAULT_SPEC,
    )
    return str(out)


def _free_space_pair(model: str, tmp_path, port_offset: int, **kw) -> dict:
    """`run_hil` of one episode with 2 UAVs in an empty world (both arrive when nothing fails)."""
    return run_hil(
        HilConfig(
            model=model,
            uavs=2,
            density=0.0,
            episodes=1,
            base_port=_port(port_offset),
            log_dir=str(tmp_path),
            **kw,
        )
    )


def _procs_on_port(port: int) -> list[int]:
    """PIDs (not zombies) whose command line holds our runtime's udpin port."""
    pids = []
    needle = f"udpin:0.0.0.0:{port}".encode()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if needle in (d / "cmdline").read_bytes() and " Z " not in (d / "stat").read_text():
                pids.append(int(d.name))
        except OSError:
            continue
    return pids


def test_lockstep_team_arrives_over_sockets(goal_seeker, tmp_path):
    n, port = 3, _port(0)
    rep = run_hil(
        HilConfig(
            model=goal_seeker,
            uavs=n,
            density=0.0,
            episodes=1,
            base_port=port,
            log_dir=str(tmp_path),
        )
    )
    (overall,) = rep["overall"].values()  # one policy
    assert overall["success_rate"] == 1.0
    ep = rep["hil"]["episodes"][0]
    for i, (link, rt) in enumerate(zip(ep["links"], ep["runtimes"], strict=True)):
        # every tick: HEARTBEAT-rate extras + ATTITUDE + LOCAL_POSITION_NED + 25 DISTANCE_SENSOR +
        # beacon
        assert link["packets_sent"] > 28 * 100
        # every policy step reached the autopilot as a setpoint; lock-step misses no period
        assert link["setpoints_received"] >= rt["policy_ticks"] > 100, f"UAV {i}"
        assert rt["counts"]["missed_periods"] == 0
        assert rt["final_state"] == "ARRIVED"
        assert rt["counts"]["received"] > 25 * 100 and rt["counts"]["foreign_sysid"] == 0
        assert Path(rt["log"]).is_file() and Path(rt["log"]).with_suffix(".csv").is_file()
    assert all(c == 0 for c in ep["exit_codes"])
    assert all(not _procs_on_port(port + i) for i in range(n))
    assert set(overall) >= {
        "success_rate",
        "collision_rate",
        "trapped_rate",
        "path_efficiency",
    }


@pytest.mark.parametrize("model", ["goal_seeker", "lstm_actor"])
def test_lockstep_parity_with_eval(model, request, tmp_path):
    """Same policy, same worlds: HIL over MAVLink gives the same per-agent outcomes as
    MultiUAVSim."""
    from deploy.policy import OnnxPolicy
    from mardpg_sim.core import SimConfig
    from mardpg_sim.evaluation import eval_seeds, evaluate_records

    path = request.getfixturevalue(model)
    n, eps, dens = (
        3,
        (3 if model == "goal_seeker" else 2),
        (0.05 if model == "goal_seeker" else 0.2),
    )
    rep = run_hil(
        HilConfig(
            model=path,
            uavs=n,
            density=dens,
            density_scale="volume",
            episodes=eps,
            base_port=_port(10 if model == "goal_seeker" else 20),
            log_dir=str(tmp_path),
        )
    )
    ref = evaluate_records(
        OnnxPolicy(path),
        SimConfig(uavs=n, density=dens, density_scale="volume"),
        eval_seeds(0, eps),
    )
    hil_out = np.concatenate([r.outcome for r in rep["_records"]])
    ref_out = np.concatenate([r.outcome for r in ref])
    assert abs(np.mean(hil_out == 1) - np.mean(ref_out == 1)) <= 0.03
    assert (hil_out == ref_out).mean() >= 0.9, (hil_out, ref_out)
    if model == "goal_seeker":
        assert 0 < np.mean(ref_out == 1) < 1  # non-trivial worlds


@pytest.mark.parametrize(
    "faults,offset",
    [
        (FaultConfig(drop=0.3), 30),
        (FaultConfig(delay_ms=100, jitter_ms=20), 40),
        (FaultConfig(sensor_dropout=0.05), 50),
    ],
    ids=["drop30", "delay100", "sensor_dropout5"],
)
def test_fault_modes_run_and_arrive(goal_seeker, tmp_path, faults, offset):
    rep = _free_space_pair(goal_seeker, tmp_path, offset, faults=faults)
    ep = rep["hil"]["episodes"][0]
    fc = [link["faults"] for link in ep["links"]]
    for f in fc:
        for d in ("up", "down"):
            sent, lost = f[f"{d}_sent"], f[f"{d}_dropped"]
            # each message is lost with probability `drop` (a binomial count: within 5 sigma)
            assert sent > 100 and abs(lost - faults.drop * sent) <= 5 * math.sqrt(
                faults.drop * (1 - faults.drop) * sent
            ), (d, lost, sent)
            # nothing else is lost; what was not dropped arrives (a delayed few may be in flight)
            assert f[f"{d}_outage"] == 0
            kept = sent - lost - (f["sensor_dropped"] if d == "down" else 0)
            assert 0 <= kept - f[f"{d}_delivered"] <= (150 if faults.delay_ms else 30)
        # DISTANCE_SENSOR (25 of the about 28 messages a tick) only: 0.05 of 25/28 of downlink
        frac = f["sensor_dropped"] / f["down_sent"]
        want = faults.sensor_dropout * 25 / 28
        assert abs(frac - want) <= max(0.3 * want, 5 * math.sqrt(want / f["down_sent"])), frac
    assert all(Path(rt["log"]).is_file() for rt in ep["runtimes"])  # flight logs survive
    (overall,) = rep["overall"].values()  # one policy
    assert overall["success_rate"] == 1.0  # free space: the team still arrives


@pytest.mark.parametrize("autopilot,offset", [("ardupilot", 60), ("px4", 100)])
def test_outage_vehicles_hold_then_finish(goal_seeker, tmp_path, autopilot, offset):
    """2 s outage mid-flight: after the autopilot's setpoint timeout the vehicles hold, then finish.

    ArduPilot stays in GUIDED; PX4 leaves OFFBOARD for Position mode and the runtime (--reengage),
    which saw the link fail, re-streams setpoints and asks for OFFBOARD again (REENGAGE) instead
    of standing by."""
    timeout_s = 0.5
    rep = _free_space_pair(
        goal_seeker,
        tmp_path,
        offset,
        autopilot=autopilot,
        offboard_timeout_s=timeout_s,
        reengage=True,
        faults=FaultConfig(outage_s=2.0, outage_at_s=3.0),
    )
    rec = rep["_records"][0]
    t = rec.extra["vehicle_t_s"] - rec.extra["episode_t0_s"]
    p = rec.extra["vehicle_ned_m"]
    held = (t >= 3.0 + timeout_s + 0.15) & (t < 5.0)
    before = (t >= 2.0) & (t < 3.0)
    drift = np.linalg.norm(p[held] - p[held][0], axis=-1).max()
    assert drift < 0.05, f"vehicles moved {drift:.3f} m during the outage"
    assert np.linalg.norm(p[before][-1] - p[before][0], axis=-1).min() > 3.0  # flying before it
    blind = np.linalg.norm(p[held][0] - p[t >= 3.0][0], axis=-1).max()
    assert blind <= 5.0 * (timeout_s + 0.2) + 0.1  # at most v * (timeout + a tick) flown blind
    ep = rep["hil"]["episodes"][0]
    assert all("HOLD" in rt["states"] for rt in ep["runtimes"])
    if autopilot == "px4":
        assert all(
            "REENGAGE" in rt["states"] and "STANDBY" not in rt["states"] for rt in ep["runtimes"]
        )
    assert all(rt["final_state"] == "ARRIVED" for rt in ep["runtimes"])
    for link in ep["links"]:
        f = link["faults"]
        # the 2 s outage at the lock-step 10 Hz: at least the 25 DISTANCE_SENSOR messages of
        # each of its 20 ticks lost (and the pose), and the runtime's setpoints of those ticks
        assert 2.0 * 10 * 25 <= f["down_outage"] <= 2.0 * 10 * 40, f
        assert 2.0 * 10 <= f["up_outage"] <= 2.0 * 10 * 3, f
    (overall,) = rep["overall"].values()  # one policy
    assert overall["success_rate"] == 1.0


def test_realtime_mardpg_fly_team(goal_seeker, tmp_path):
    """Real rates, unmodified `mardpg fly` runtimes: the team arrives on real-time links. (Missed
    control periods depend on the machine's load: `mardpg bench deploy` prints them.)"""
    rep = _free_space_pair(goal_seeker, tmp_path, 70, realtime=True)
    (overall,) = rep["overall"].values()  # one policy
    assert overall["success_rate"] == 1.0
    ep = rep["hil"]["episodes"][0]
    assert all(rt["final_state"] == "ARRIVED" for rt in ep["runtimes"])
    assert all(link["setpoints_received"] > 50 for link in ep["links"])


@pytest.mark.parametrize(
    "sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 128 + 15)], ids=["sigint", "sigterm"]
)
def test_no_child_left_after_signal(goal_seeker, tmp_path, sig, code):
    port = _port(80 if sig == signal.SIGINT else 90)
    # two episodes: on a loaded machine the first may be over before the signal goes out, and
    # the launcher must still be flying when it does
    cmd = [
        sys.executable,
        "-m",
        "mardpg_nav.cli",
        "hil",
        "--model",
        goal_seeker,
        "--uavs",
        "2",
        "--density",
        "0",
        "--realtime",
        "--episodes",
        "2",
        "--base-port",
        str(port),
        "--log-dir",
        str(tmp_path),
    ]
    # its own process group: a launcher killed after a failed check takes its runtimes along,
    # so they do not hold the ports of the next test
    p = subprocess.Popen(
        cmd,
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=default_sigint,
    )
    try:
        t_end = time.monotonic() + 60
        up = False
        while time.monotonic() < t_end and not up:
            time.sleep(0.2)
            up = len(_procs_on_port(port)) == 1 and len(_procs_on_port(port + 1)) == 1
        assert up, "runtimes did not start"
        time.sleep(1.0)
        assert p.poll() is None, "the launcher finished before the signal"
        p.send_signal(sig)
        out, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:  # a failed check: the launcher and its runtimes go
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == code, out.decode(errors="replace")[-2000:]
    assert not _procs_on_port(port) and not _procs_on_port(port + 1)
    logs = sorted((tmp_path / "flight_logs").glob("*.json"))
    assert len(logs) in (2, 4) and all(
        json.loads(f.read_text())["counts"]["ticks"] > 0 for f in logs
    )


def test_cli_bad_input_one_line(goal_seeker, tmp_path):
    from mardpg_nav.cli import main

    assert main(["hil", "--model", goal_seeker, "--drop", "2", "--log-dir", str(tmp_path)]) == 2
    assert main(["hil", "--model", str(tmp_path / "nope.onnx")]) == 2
    with pytest.raises(ValueError, match="--range-sigma must be a sigma >= 0 in m, got -0.5"):
        HilConfig(model=goal_seeker, range_sigma=-0.5, log_dir=str(tmp_path)).validate()


def test_busy_port_refused(goal_seeker, tmp_path):
    """A second HIL (or SITL) on our ports would silently share them (SO_REUSEADDR): refuse
    instead."""
    import socket

    port = _port(110)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        other.bind(("0.0.0.0", port + 1))
        with pytest.raises(ValueError, match=f"UDP port {port + 1} \\(UAV 1\\) is in use"):
            run_hil(
                HilConfig(
                    model=goal_seeker, uavs=2, density=0.0, base_port=port, log_dir=str(tmp_path)
                )
            )
    assert all(not _procs_on_port(port + i) for i in range(2))


def test_relative_model_and_log_paths_from_another_folder(goal_seeker, tmp_path, monkeypatch):
    """The runtimes run in the repository: relative paths given in the user's cwd still work."""
    import shutil

    shutil.copy(goal_seeker, tmp_path / "actor.onnx")
    monkeypatch.chdir(tmp_path)
    rep = run_hil(
        HilConfig(
            model="actor.onnx",
            uavs=1,
            density=0.0,
            episodes=1,
            base_port=_port(200),
            log_dir="logs",
        )
    )
    (overall,) = rep["overall"].values()  # one policy
    assert overall["success_rate"] == 1.0
    assert list((tmp_path / "logs" / "flight_logs").glob("*.json"))


def test_lockstep_runtime_that_missed_the_handshake_heartbeat_starts_on_tick_0(
    goal_seeker, tmp_path, monkeypatch
):
    """A runtime that binds its port while the handshake sends sees the beacon but not the 1 Hz
    HEARTBEAT before it (UDP to an unbound port is lost). Tick 0 resends the whole frame, so it
    leaves WAIT_LINK at t = 0 like the others instead of a virtual second later."""
    from hil.bridge import Bridge
    from hil.mock_autopilot import MockVehicle

    dropped: list[int] = []
    handshaking = [False]
    send, handshake = MockVehicle._send_heartbeat, Bridge._handshake

    def lossy(self):
        if self.sysid == 2 and handshaking[0]:
            dropped.append(self.sysid)  # every handshake HEARTBEAT to UAV 1 is lost
            return
        send(self)

    def handshake_of_a_late_runtime(self):
        handshaking[0] = True
        try:
            handshake(self)
        finally:
            handshaking[0] = False

    monkeypatch.setattr(MockVehicle, "_send_heartbeat", lossy)
    monkeypatch.setattr(Bridge, "_handshake", handshake_of_a_late_runtime)
    rep = _free_space_pair(goal_seeker, tmp_path, 120)
    assert dropped and set(dropped) == {2}
    ep = rep["hil"]["episodes"][0]
    starts = []
    for rt in ep["runtimes"]:
        tr = json.loads(Path(rt["log"]).read_text())["transitions"]
        starts.append([(t["from"], t["to"], t["t_s"]) for t in tr[:1]])
        assert rt["final_state"] == "ARRIVED"
    assert starts == [[("WAIT_LINK", "PREFLIGHT", 0.0)]] * 2
