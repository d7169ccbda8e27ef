"""``mardpg hil``: PyBullet bridge + N mock autopilots + N runtime processes over UDP MAVLink."""

from __future__ import annotations

import argparse

from mardpg_nav.commands import add_density_scale


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        required=True,
        help="exported ONNX actor (.onnx) or folder (actor.onnx / actor_<i>.onnx), or memplan "
        "(the sensed-memory planner flies each UAV; the world box is its geofence)",
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="fly the model under memplan's safety shield in every runtime (`mardpg fly --shield`)",
    )
    p.add_argument(
        "--uavs",
        type=int,
        default=5,
        help="number of UAVs (one runtime process and one UDP link each)",
    )
    p.add_argument("--scene", default="pillars", help="pillars | cylinders | forest | rings | all")
    p.add_argument(
        "--density", type=float, default=0.2, help="obstacle density in [0, 0.5] on --density-scale"
    )
    add_density_scale(p)
    p.add_argument("--episodes", type=int, default=1, help="episodes (worlds) to fly")
    p.add_argument(
        "--range-sigma",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="Gaussian rangefinder noise sigma, m, on the bridge's readings (with --shield "
        "the runtimes are told it: `mardpg fly --range-sigma`)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="base seed: world seeds as `mardpg eval` (10**6 + seed*10**4 + k)",
    )
    p.add_argument(
        "--json", default=None, help="write the metrics JSON (same shape as `mardpg eval`) here"
    )
    p.add_argument(
        "--plot",
        default=None,
        help="folder for trajectory plots (top and 3-D view, one PNG per episode)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="sensors and control at real rates with plain `mardpg fly` runtimes "
        "(default: lock-step)",
    )
    p.add_argument(
        "--sensor-hz", type=float, default=20.0, help="--realtime: sensor stream rate, Hz"
    )
    p.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        default="px4",
        help="mock autopilot personality",
    )
    p.add_argument(
        "--response",
        default="ideal",
        choices=("ideal", "px4", "arducopter", "lag03"),
        help="mock vehicle response: ideal (eq. (1) in lock-step), px4 / arducopter (lags and "
        "limits from the autopilots' parameter defaults, docs/HIL.md), lag03 (0.3 s lag, "
        "200 deg/s yaw)",
    )
    p.add_argument(
        "--offboard-timeout",
        type=float,
        default=None,
        help="mock autopilot setpoint-loss timeout, s (default: PX4 COM_OF_LOSS_T 1 s, "
        "ArduCopter GUID_TIMEOUT 3 s)",
    )
    p.add_argument(
        "--reengage",
        action="store_true",
        help="runtimes ask for OFFBOARD again after the setpoint-loss failsafe (`mardpg "
        "fly --reengage`)",
    )
    p.add_argument(
        "--base-port", type=int, default=14540, help="UDP port of UAV 0; UAV i uses base + i"
    )
    p.add_argument("--max-steps", type=int, default=400, help="time limit, decision steps")
    p.add_argument(
        "--sensors",
        choices=("mavlink", "pointcloud"),
        default="mavlink",
        help="range source the runtimes fly (`mardpg fly --sensors`): the mock's DISTANCE_SENSOR, "
        "or a ray grid cast in PyBullet, published as ROS 2 PointCloud2 over DDS (ros2 extra)",
    )
    p.add_argument(
        "--cloud-grid",
        type=float,
        default=2.5,
        metavar="DEG",
        help="--sensors pointcloud: angular spacing of the bridge's ray grid, deg",
    )
    p.add_argument(
        "--log-dir", default="hil_logs", help="folder for flight logs and runtime stderr"
    )
    g = p.add_argument_group("faults (on every runtime <-> autopilot link)")
    g.add_argument(
        "--drop", type=float, default=0.0, help="packet loss probability, each direction"
    )
    g.add_argument(
        "--delay-ms", type=float, default=0.0, help="one-way latency, ms, each direction"
    )
    g.add_argument("--jitter-ms", type=float, default=0.0, help="extra one-way latency U(0, J), ms")
    g.add_argument("--outage-s", type=float, default=0.0, help="total link outage of this many s")
    g.add_argument(
        "--outage-at", type=float, default=3.0, help="episode time at which the outage starts, s"
    )
    g.add_argument(
        "--sensor-dropout",
        type=float,
        default=0.0,
        help="probability a DISTANCE_SENSOR message is lost",
    )
    g.add_argument("--fault-seed", type=int, default=0, help="seed of the fault RNG")


def run(args: argparse.Namespace) -> int:
    import sys

    from hil.faults import FaultConfig
    from hil.launcher import HilConfig, plot_records, run_hil, write_report

    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    faults = FaultConfig(
        drop=args.drop,
        delay_ms=args.delay_ms,
        jitter_ms=args.jitter_ms,
        outage_s=args.outage_s,
        outage_at_s=args.outage_at,
        sensor_dropout=args.sensor_dropout,
    )
    cfg = HilConfig(
        model=args.model,
        uavs=args.uavs,
        scene=args.scene,
        density=args.density,
        density_scale=args.density_scale,
        episodes=args.episodes,
        seed=args.seed,
        realtime=args.realtime,
        sensor_hz=args.sensor_hz,
        autopilot=args.autopilot,
        faults=faults,
        fault_seed=args.fault_seed,
        base_port=args.base_port,
        max_steps=args.max_steps,
        offboard_timeout_s=args.offboard_timeout,
        log_dir=args.log_dir,
        shield=args.shield,
        range_sigma=args.range_sigma,
        response=args.response,
        reengage=args.reengage,
        sensors=args.sensors,
        cloud_grid_deg=args.cloud_grid,
    )
    rep = run_hil(cfg, progress=lambda s: print(s, file=sys.stderr, flush=True))
    (o,) = rep["overall"].values()
    h = rep["hil"]
    print(
        "hil "
        f"{rep['meta']['mode']}{'' if args.response == 'ideal' else ' ' + args.response}: "
        f"{args.uavs} UAVs x {o['episodes']} episodes: success {o['success_rate']:.3f} "
        f"collision {o['collision_rate']:.3f} trapped {o['trapped_rate']:.3f} | runtime "
        "missed periods "
        f"{h['runtime_missed_periods']}/{h['runtime_ticks']} | CPU "
        f"{100 * h['cpu_util_of_machine']:.0f}% of "
        f"machine | wall {h['wall_s']:.1f} s"
    )
    if args.json:
        write_report(rep, args.json)
        print(f"wrote {args.json}")
    if args.plot:
        for p in plot_records(rep["_records"], args.plot):
            print(f"wrote {p}")
    return 0
