"""``mardpg hil``: the world, N mock autopilots and N runtime processes, episode after episode.

Per episode: the bridge builds world ``seed`` and N links (``udpout:127.0.0.1:{base_port+i}``,
sysid ``i+1``); N runtime processes start, each in its own process group, listening on
``udpin:0.0.0.0:{base_port+i}`` with ``--goal`` = that UAV's goal in NED (the mock's local
origin is the world origin) and ``--start-alt`` = the start's z. Lock-step runs
:mod:`hil.lockstep_runtime` (the runtime on the simulator's clock); ``--realtime`` runs the
unmodified ``mardpg fly``. After the episode the runtimes get SIGTERM (they write their
flight logs) and, if they do not exit within a few seconds, SIGKILL. The same happens on
exit, on an exception, on Ctrl-C (SIGINT) and on SIGTERM: no child outlives the launcher.

The metrics JSON has the shape of ``mardpg eval`` (``conditions``, ``overall``, ``meta``,
computed with :mod:`mardpg_sim.metrics`) plus a ``hil`` block: per episode the link
counters (packets/bytes each way, setpoints, fault counters) and per runtime its final
state, missed control periods, tick latency and lateness; CPU use of bridge and runtimes.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.faults import FaultConfig

REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass
class HilConfig:
    model: str
    uavs: int = 5
    scene: str = "pillars"
    density: float = 0.2
    density_scale: str = "paper"
    """paper | volume: the scale of ``density`` (mardpg_sim.density)."""
    episodes: int = 1
    seed: int = 0
    realtime: bool = False
    sensor_hz: float = 20.0
    autopilot: str = "px4"
    faults: FaultConfig = field(default_factory=FaultConfig)
    fault_seed: int = 0
    base_port: int = 14540
    max_steps: int = 400
    arrival_radius_m: float = 2.0
    range_sigma: float = 0.0
    """Gaussian rangefinder noise σ, m, on the bridge's readings (``--range-sigma``)."""
    offboard_timeout_s: float | None = None
    """The mock's setpoint-loss timeout, s; None: the autopilot's default (PX4 COM_OF_LOSS_T 1 s,
    ArduCopter GUID_TIMEOUT 3 s)."""
    reengage: bool = False
    """``mardpg fly --reengage``: ask for OFFBOARD again after a failsafe that followed a link
    gap."""
    log_dir: str = "hil_logs"
    obstacles: tuple | None = None
    """Custom world (tests): obstacle dicts with ``starts`` and ``goals``."""
    starts: tuple | None = None
    goals: tuple | None = None
    world_seeds: tuple | None = None
    """Explicit world seeds instead of ``eval_seeds(seed, episodes)``."""
    runtime_log_level: str = "WARNING"
    shield: bool = False
    """Fly the ONNX model under memplan's safety shield (``mardpg fly --shield``)."""
    response: str = "ideal"
    """Mock vehicle response (``mardpg_sim.vehicle.PRESETS``): ideal | px4 | arducopter | lag03."""
    sensors: str = "mavlink"
    """Range source of the runtimes (``mardpg fly --sensors``): mavlink | pointcloud."""
    cloud_grid_deg: float = 2.5
    """pointcloud: the bridge's ray-grid spacing, deg."""

    @property
    def is_planner(self) -> bool:
        from deploy.planner import PLANNER_NAMES

        return str(self.model) in PLANNER_NAMES

    def validate(self) -> None:
        if not isinstance(self.uavs, int) or not 1 <= self.uavs <= 200:
            raise ValueError(f"--uavs must be an integer in 1..200, got {self.uavs!r}")
        if not 1 <= self.base_port <= 65535 - self.uavs:
            raise ValueError(
                f"--base-port must leave room for {self.uavs} ports below 65536, got "
                f"{self.base_port}"
            )
        from mardpg_sim.vehicle import preset

        preset(self.response)  # ValueError naming the choices
        if self.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"--autopilot must be px4 or ardupilot, got {self.autopilot!r}")
        if not (math.isfinite(self.sensor_hz) and 1.0 <= self.sensor_hz <= 200.0):
            raise ValueError(f"--sensor-hz must be in [1, 200], got {self.sensor_hz}")
        if not (math.isfinite(self.range_sigma) and self.range_sigma >= 0.0):
            raise ValueError(f"--range-sigma must be a sigma >= 0 in m, got {self.range_sigma}")
        if self.obstacles is None:
            from mardpg_sim.density import check_density

            check_density(self.density, self.density_scale)
        if self.sensors not in ("mavlink", "pointcloud"):
            raise ValueError(f"--sensors must be mavlink or pointcloud, got {self.sensors!r}")
        if not 0.1 <= self.cloud_grid_deg <= 10.0:
            raise ValueError(f"--cloud-grid must be in [0.1, 10] deg, got {self.cloud_grid_deg}")
        if self.offboard_timeout_s is not None and not (
            math.isfinite(self.offboard_timeout_s) and self.offboard_timeout_s > 0
        ):
            raise ValueError(f"--offboard-timeout must be > 0 s, got {self.offboard_timeout_s}")
        from deploy.planner import check_model_args

        check_model_args(self.model, self.shield)
        if not self.is_planner and not Path(self.model).exists():
            raise FileNotFoundError(f"--model {self.model} does not exist")


class RuntimeGroup:
    """Child processes, each in its own process group (session); :meth:`stop` ends them all."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self._logs: list = []

    def start(self, argv: list[str], log_path: Path) -> subprocess.Popen:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        f = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
        env.setdefault("OMP_NUM_THREADS", "1")
        p = subprocess.Popen(
            argv,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=str(REPO_ROOT),
            env=env,
            start_new_session=True,
        )
        self.procs.append(p)
        self._logs.append(f)
        return p

    def alive(self, i: int) -> bool:
        return self.procs[i].poll() is None

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def stop(self, grace_s: float = 5.0) -> list[int | None]:
        """SIGTERM every group (flight logs get written), then SIGKILL whatever is left; reap
        all."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        t_end = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()
        for f in self._logs:
            f.close()
        codes = [p.returncode for p in self.procs]
        self.procs, self._logs = [], []
        return codes


def _runtime_argv(
    cfg: HilConfig,
    i: int,
    goal_ned: np.ndarray,
    start_z: float,
    stem: str,
    log_dir: Path,
    geofence_ned: np.ndarray | None = None,
    cloud: tuple[str, int] | None = None,
) -> list[str]:
    port = cfg.base_port + i
    common = [
        "--connect",
        f"udpin:0.0.0.0:{port}",
        "--model",
        str(cfg.model),
        "--goal=" + ",".join(repr(float(x)) for x in goal_ned),
        "--sysid",
        str(i + 1),
        "--uav-index",
        str(i),
        "--start-alt",
        repr(float(start_z)),
        "--arrival-radius",
        repr(float(cfg.arrival_radius_m)),
        "--autopilot",
        cfg.autopilot,
        "--log-dir",
        str(log_dir),
        "--log-name",
        stem,
        "--setup-timeout",
        "120",
        "--log-level",
        cfg.runtime_log_level,
    ]
    if cfg.reengage:
        common.append("--reengage")
    if cfg.shield:
        common += ["--shield", "--range-sigma", repr(float(cfg.range_sigma))]  # the bridge's noise
    if geofence_ned is not None:  # the world box, for memplan / the shield
        common.append("--geofence=" + ",".join(repr(float(x)) for x in np.ravel(geofence_ned)))
    if cloud is not None:  # the bridge's PointCloud2 topic and its points per cloud
        common += [
            "--sensors",
            "pointcloud",
            "--cloud-topic",
            cloud[0],
            "--cloud-min-points",
            str(cloud[1]),
        ]
    if cfg.realtime:
        return [sys.executable, "-m", "mardpg_nav.cli", "fly", *common]
    return [sys.executable, "-m", "hil.lockstep_runtime", *common]


def check_ports_free(base_port: int, n: int) -> None:
    """ValueError unless UDP ports ``base_port .. base_port + n - 1`` can be bound exclusively.

    pymavlink's ``udpin`` sets SO_REUSEADDR, so a second ``mardpg hil`` (or a SITL, or a
    runtime) on the same ports would bind silently and the two would exchange each other's
    traffic; binding without SO_REUSEADDR fails while anyone holds the port."""
    import socket

    for i in range(n):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("0.0.0.0", base_port + i))
            except OSError:
                raise ValueError(
                    f"UDP port {base_port + i} (UAV {i}) is in use (another `mardpg hil`, "
                    "a SITL or "
                    f"a runtime listens there); pick free ports with --base-port"
                ) from None


def _flight_summary(log_dir: Path, stem: str) -> dict:
    """Final state, counters and timing of one runtime from its flight log (JSON + CSV)."""
    out: dict = {"log": str(log_dir / f"{stem}.json")}
    j = log_dir / f"{stem}.json"
    if not j.is_file():
        out["error"] = "flight log JSON missing"
        return out
    s = json.loads(j.read_text())
    out.update(
        final_state=s.get("final_state"),
        final_reason=s.get("final_reason"),
        counts=s.get("counts"),
        latency_us=s.get("latency_us"),
        late_us=s.get("late_us"),
        states=sorted({t["to"] for t in s.get("transitions", [])}),
    )
    calc, late = [], []
    c = log_dir / f"{stem}.csv"
    if c.is_file():
        with open(c, newline="") as f:
            for row in csv.DictReader(f):
                if row.get("state") == "POLICY" and row.get("latency_us"):
                    calc.append(float(row["latency_us"]) / 1e3)
                    late.append(float(row.get("late_us") or 0.0))
    out["_calc_ms"] = calc
    # lateness of the control ticks while the policy flew (start-up of other processes excluded)
    la = np.asarray(late)
    out["policy_ticks"] = int(la.size)
    out["policy_late_p99_us"] = float(np.percentile(la, 99)) if la.size else None
    out["policy_late_over_50ms"] = int((la > 50e3).sum())
    return out


def _install_signal_handlers():
    """SIGTERM -> SystemExit so that ``finally`` blocks stop the children (main thread only)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    old = signal.getsignal(signal.SIGTERM)

    def _term(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _term)
    return old


def run_hil(cfg: HilConfig, progress=None) -> dict:
    """Fly ``cfg.episodes`` HIL episodes; returns the metrics report (see the module docstring).

    One shape for every configuration: ``conditions`` (one entry), ``overall`` keyed by the
    policy's name (as ``mardpg eval``'s), ``meta``, ``hil`` and ``_records`` (the episodes'
    :class:`~mardpg_sim.metrics.EpisodeRecord`, left out of the JSON by :func:`write_report`).
    """
    from hil.bridge import Bridge
    from mardpg_sim.evaluation import eval_seeds

    cfg.validate()
    # the runtimes run with the repository as their cwd: hand them absolute paths
    model = cfg.model if cfg.is_planner else str(Path(cfg.model).resolve())
    cfg = dataclasses.replace(cfg, model=model, log_dir=str(Path(cfg.log_dir).resolve()))
    seeds = (
        list(cfg.world_seeds) if cfg.world_seeds is not None else eval_seeds(cfg.seed, cfg.episodes)
    )
    spec = _model_spec(cfg)
    old_term = _install_signal_handlers()
    group = RuntimeGroup()
    bridge = Bridge(_bridge_config(cfg, spec))
    usage = _Usage()
    try:
        records, episodes = _fly_episodes(cfg, seeds, bridge, group, usage, progress)
    finally:
        group.stop()
        bridge.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    usage.finish()
    report = {
        **_metrics_report(cfg, records),
        "meta": _meta(cfg, seeds, spec, bridge),
        "hil": _hil_block(usage, episodes),
    }
    report["_records"] = records
    return report


def _model_spec(cfg: HilConfig):
    """The spec the runtimes fly: the model's (from its ONNX metadata) or the default."""
    from mardpg_core.spec import DEFAULT_SPEC

    try:
        from deploy.policy import OnnxPolicy

        return DEFAULT_SPEC if cfg.is_planner else OnnxPolicy(cfg.model).spec
    except ImportError:  # pragma: no cover - onnxruntime is part of the deploy layer
        return DEFAULT_SPEC


def _bridge_config(cfg: HilConfig, spec):
    from hil.bridge import BridgeConfig
    from mardpg_sim.core import SimConfig

    sim_cfg = SimConfig(
        scene="custom" if cfg.obstacles is not None else cfg.scene,
        density=float(cfg.density),
        density_scale=cfg.density_scale,
        uavs=cfg.uavs,
        range_sigma=float(cfg.range_sigma),
        max_steps=cfg.max_steps,
        arrival_radius_m=float(cfg.arrival_radius_m),
        spec=spec,
        obstacles=cfg.obstacles,
        starts=cfg.starts,
        goals=cfg.goals,
    )
    return BridgeConfig(
        sim=sim_cfg,
        lockstep=not cfg.realtime,
        base_port=cfg.base_port,
        sensor_hz=cfg.sensor_hz,
        autopilot=cfg.autopilot,
        offboard_timeout_s=cfg.offboard_timeout_s,
        faults=cfg.faults,
        fault_seed=cfg.fault_seed,
        response=cfg.response,
        sensors=cfg.sensors,
        cloud_grid_deg=cfg.cloud_grid_deg,
    )


class _Usage:
    """Wall time, flight time and CPU time (this process, the runtimes) of a HIL run."""

    def __init__(self) -> None:
        self._self0 = resource.getrusage(resource.RUSAGE_SELF)
        self._child0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        self._wall0 = time.monotonic()
        self.flight_s = 0.0

    def finish(self) -> None:
        self.wall_s = time.monotonic() - self._wall0
        s1 = resource.getrusage(resource.RUSAGE_SELF)
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.cpu_self = (s1.ru_utime - self._self0.ru_utime) + (s1.ru_stime - self._self0.ru_stime)
        self.cpu_child = (c1.ru_utime - self._child0.ru_utime) + (
            c1.ru_stime - self._child0.ru_stime
        )


def _fly_episodes(cfg: HilConfig, seeds, bridge, group: RuntimeGroup, usage: _Usage, progress):
    """Each seed's episode: open the world, start the runtimes, fly, stop them, collect the logs.
    Returns (records, per-episode link and runtime summaries)."""
    from mardpg_core.frames import sim_to_ned
    from mardpg_sim.metrics import compute_metrics

    flight_dir = Path(cfg.log_dir) / "flight_logs"
    records, episodes = [], []
    for e, seed in enumerate(seeds):
        check_ports_free(cfg.base_port, cfg.uavs)
        bridge.open(seed)
        goals = bridge.goals_ned()
        fence = None
        if cfg.is_planner or cfg.shield:
            fence = sim_to_ned(np.asarray(bridge.sim.world.bounds_m, dtype=np.float64))
        stems = [f"ep{e:03d}_uav{i:02d}" for i in range(cfg.uavs)]
        for i in range(cfg.uavs):
            cloud = None
            if cfg.sensors == "pointcloud":
                cloud = (bridge.cloud_topic(i), bridge.cloud_points_per_uav)
            argv = _runtime_argv(
                cfg,
                i,
                goals[i],
                float(bridge.sim.start[i, 2]),
                stems[i],
                flight_dir,
                fence,
                cloud,
            )
            group.start(argv, flight_dir / f"{stems[i]}.stderr")
        bridge.alive_check = group.alive
        t_fly = time.monotonic()
        res = bridge.run_realtime() if cfg.realtime else bridge.run_lockstep()
        usage.flight_s += time.monotonic() - t_fly
        codes = group.stop()
        fl = [_flight_summary(flight_dir, s) for s in stems]
        res.calc_ms = np.asarray([x for f in fl for x in f.pop("_calc_ms", [])], dtype=np.float64)
        records.append(res)
        episodes.append(
            {
                "seed": int(seed),
                "outcome": res.outcome.tolist(),
                "setup_s": res.extra["setup_s"],
                "wall_s": res.extra["wall_s"],
                "links": res.extra["links"],
                "runtimes": fl,
                "exit_codes": codes,
                "missed_bridge_ticks": getattr(bridge, "missed_bridge_ticks", 0),
            }
        )
        if progress is not None:
            m = compute_metrics([res])
            progress(
                f"episode {e + 1}/{len(seeds)} seed {seed}: success {m['success_rate']:.2f} "
                f"collision {m['collision_rate']:.2f} ({res.extra['wall_s']:.1f} s wall)"
            )
    return records, episodes


def policy_label(cfg: HilConfig) -> str:
    """The policy's name in the report: ``hil:<model>`` (``+shield`` when shielded)."""
    return f"hil:{Path(cfg.model).name}" + ("+shield" if cfg.shield else "")


def _metrics_report(cfg: HilConfig, records) -> dict:
    """``conditions`` and ``overall``, the shape of :func:`mardpg_sim.evaluation.run_sweep`'s."""
    from mardpg_sim.evaluation import Condition
    from mardpg_sim.metrics import compute_metrics, condition_result

    cond = Condition(
        scene=cfg.scene if cfg.obstacles is None else "custom",
        density=cfg.density,
        uavs=cfg.uavs,
        range_sigma=cfg.range_sigma,
        max_steps=cfg.max_steps,
        density_scale=cfg.density_scale,
    )
    name = policy_label(cfg)
    return {
        "conditions": [condition_result(cond.as_dict(name), records)],
        "overall": {name: {"policy": name, **compute_metrics(records)}},
    }


def _meta(cfg: HilConfig, seeds, spec, bridge) -> dict:
    from mardpg_sim.evaluation import sweep_meta

    return sweep_meta(
        command="hil",
        model=str(cfg.model),
        seeds=[int(s) for s in seeds],
        mode="realtime" if cfg.realtime else "lockstep",
        autopilot=cfg.autopilot,
        response=cfg.response,
        faults=cfg.faults.as_dict(),
        fault_seed=cfg.fault_seed,
        sensor_hz=cfg.sensor_hz if cfg.realtime else 1 / spec.step_dt_s,
        offboard_timeout_s=bridge.offboard_timeout_s,
        reengage=cfg.reengage,
        base_port=cfg.base_port,
    )


def _hil_block(usage: _Usage, episodes: list[dict]) -> dict:
    """Wall and CPU time, the runtimes' missed periods and lateness, and the episodes."""
    runtimes = [f for ep in episodes for f in ep["runtimes"]]
    missed = [f["counts"]["missed_periods"] for f in runtimes if f.get("counts")]
    ticks = [f["counts"]["ticks"] for f in runtimes if f.get("counts")]
    late_p99 = [
        f["late_us"]["p99"]
        for f in runtimes
        if f.get("late_us") and f["late_us"]["p99"] is not None
    ]
    wall = usage.wall_s
    return {
        "wall_s": wall,
        "flight_wall_s": usage.flight_s,
        "cpu_s": {"bridge": usage.cpu_self, "runtimes": usage.cpu_child},
        "cpu_util_of_machine": (usage.cpu_self + usage.cpu_child)
        / max(wall, 1e-9)
        / (os.cpu_count() or 1),
        "runtime_missed_periods": int(sum(missed)),
        "runtime_ticks": int(sum(ticks)),
        "runtime_late_p99_us_max": max(late_p99) if late_p99 else None,
        "policy_ticks": int(sum(f.get("policy_ticks", 0) for f in runtimes)),
        "policy_late_over_50ms": int(sum(f.get("policy_late_over_50ms", 0) for f in runtimes)),
        "policy_late_p99_us_max": max(
            (f["policy_late_p99_us"] for f in runtimes if f.get("policy_late_p99_us") is not None),
            default=None,
        ),
        "episodes": episodes,
    }


def write_report(report: dict, path: str | os.PathLike) -> None:
    out = {k: v for k, v in report.items() if not k.startswith("_")}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(out, indent=2, default=_json_default))
    os.replace(tmp, p)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def plot_records(records, out_dir: str | os.PathLike) -> list[Path]:
    """Trajectory plot (top and 3-D view) per episode, by the evaluation harness's plotter."""
    from mardpg_sim.plots import plot_trajectories

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for rec in records:
        p = out / f"hil_seed{rec.seed}.png"
        plot_trajectories(rec, p, title=f"HIL seed {rec.seed}")
        paths.append(p)
    return paths
