"""The arguments of ``mardpg fly`` and of the lock-step HIL runtime: parser, checks, FlyConfig.

They live in ``deploy`` because both front ends need them: ``mardpg fly`` (the CLI) and
``python -m hil.lockstep_runtime`` (HIL), and HIL must not import the CLI package.
"""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        default="udpin:0.0.0.0:14540",
        help="pymavlink URL of the autopilot link (PX4 SITL offboard port: udpin:0.0.0.0:14540; "
        "serial port: /dev/ttyAMA0,921600 or serial:/dev/ttyUSB0:921600; baud default 921600)",
    )
    p.add_argument(
        "--model",
        required=True,
        help="exported ONNX actor (.onnx), a folder with actor.onnx / actor_<i>.onnx, or memplan "
        "(the sensed-memory planner: own readings, local position, goal, --geofence)",
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="fly the ONNX model under memplan's safety shield: a proposal that the remembered "
        "ray hits rate unsafe is replaced by memplan's choice",
    )
    p.add_argument(
        "--fence",
        "--geofence",
        dest="geofence",
        default=None,
        metavar="N0,E0,D0,N1,E1,D1",
        help="geofence, any policy: two opposite corners of a box, local NED, m. A setpoint that "
        "would stop the vehicle outside it commands the autopilot's hold mode and stands "
        "by; memplan and --shield also plan inside it",
    )
    p.add_argument(
        "--reengage",
        action="store_true",
        help="after the autopilot's setpoint-loss failsafe (it left OFFBOARD/GUIDED after a pose "
        "or HEARTBEAT gap), stream setpoints and ask for the mode again; default: stand by",
    )
    p.add_argument(
        "--range-sigma",
        type=float,
        default=0.0,
        metavar="M",
        help="the rangefinders' noise sigma, m: the shield takes readings within 3 sigma "
        "of the maximum range as no return (default 0)",
    )
    p.add_argument(
        "--goal", required=True, help="goal N,E,D in the local NED frame, m (D negative = up)"
    )
    p.add_argument(
        "--autopilot",
        choices=("auto", "px4", "ardupilot"),
        default="auto",
        help="vehicle set-up: PX4 OFFBOARD or ArduPilot GUIDED; auto = from the HEARTBEAT",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="control rate, Hz (default: the model's decision rate 1/spec.step_dt_s = 10 Hz)",
    )
    p.add_argument(
        "--signing-key",
        default=None,
        help="MAVLink 2 signing key file (32 raw bytes or 64 hex digits); unsigned "
        "traffic is rejected",
    )
    p.add_argument(
        "--sysid",
        type=int,
        default=1,
        help="system id of the autopilot to fly (others are ignored)",
    )
    p.add_argument(
        "--uav-index",
        type=int,
        default=0,
        help="this UAV's index in the team; picks actor_<index %% k>.onnx from a folder",
    )
    p.add_argument(
        "--start-alt",
        type=float,
        default=None,
        help="start altitude above home, m (default: the goal's altitude -D, at least 1 m)",
    )
    p.add_argument(
        "--arrival-radius", type=float, default=2.0, help="arrival radius around the goal, m"
    )
    p.add_argument("--land", action="store_true", help="land on arrival (default: hold position)")
    p.add_argument(
        "--climb-speed", type=float, default=1.5, help="climb speed to the start altitude, m/s"
    )
    p.add_argument(
        "--log-dir", default="flight_logs", help="folder for the CSV/JSON flight log ('' = none)"
    )
    p.add_argument(
        "--log-name", default=None, help="flight log file stem (default flight_<time>_<pid>)"
    )
    p.add_argument(
        "--duration", type=float, default=0.0, help="stop after this many s (0 = until interrupted)"
    )
    p.add_argument(
        "--setup-timeout",
        type=float,
        default=30.0,
        help="give up when HEARTBEAT, pose and all rangefinders are not seen within this many s",
    )
    g = p.add_argument_group("range source (docs/DEPLOY.md, Sensor sources)")
    g.add_argument(
        "--sensors",
        choices=("mavlink", "pointcloud"),
        default="mavlink",
        help="where the rays' readings come from: DISTANCE_SENSOR mapped onto the rays by "
        "direction, or a ROS 2 PointCloud2 topic over DDS (needs the ros2 extra)",
    )
    g.add_argument(
        "--sensor-connect",
        default=None,
        metavar="URL",
        help="mavlink: a second pymavlink link that carries DISTANCE_SENSOR (a rangefinder "
        "array on its own port), besides the autopilot link",
    )
    g.add_argument(
        "--cloud-topic",
        default="points",
        help="pointcloud: the ROS 2 topic (DDS topic rt/<name>), points in body FLU (base_link)",
    )
    g.add_argument(
        "--cloud-min-points",
        type=int,
        default=1,
        help="pointcloud: a cloud with fewer points is a hold",
    )
    g.add_argument(
        "--cloud-frame",
        choices=("flu", "optical"),
        default="flu",
        help="pointcloud: the points' frame: body FLU (base_link), or a forward-facing "
        "camera's optical frame (z forward, x right, y down)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the control loop under SCHED_FIFO at priority N (1-99; needs root or "
        "CAP_SYS_NICE, as `chrt -f N` does), so that other processes on the companion "
        "computer cannot delay a control period (0 = the default scheduler)",
    )
    p.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING)")


def parse_goal(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(v == v and abs(v) != float("inf") for v in vals):
        raise ValueError(f"--goal must be three finite numbers N,E,D in m, got {text!r}")
    return vals  # type: ignore[return-value]


def check_rt_priority(prio: int) -> None:
    """A one-line error for a ``--rt-priority`` outside SCHED_FIFO's range (0 = off)."""
    import os

    if prio == 0:
        return
    if not hasattr(os, "SCHED_FIFO"):
        raise ValueError("--rt-priority needs SCHED_FIFO, which this OS does not offer")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= prio <= hi:
        raise ValueError(
            f"--rt-priority must be 0 (off) or a SCHED_FIFO priority {lo}..{hi}, got {prio}"
        )


def apply_rt_priority(prio: int) -> None:
    """Put this process under SCHED_FIFO at ``prio`` (0: leave it); a one-line error when the
    system does not permit it."""
    import os

    check_rt_priority(prio)
    if prio == 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError:
        raise ValueError(
            f"--rt-priority {prio}: SCHED_FIFO is not permitted here (needs root or "
            "CAP_SYS_NICE, and an RLIMIT_RTPRIO of at least that priority: `ulimit -r`)"
        ) from None


def probe_rt_priority(prio: int) -> None:
    """The one-line error of :func:`apply_rt_priority` without keeping the priority: this process
    tries SCHED_FIFO at ``prio`` and steps back to the default scheduler."""
    import os

    apply_rt_priority(prio)
    if prio:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def setup_from_args(args: argparse.Namespace):
    """Validate ``mardpg fly`` arguments, set up logging and SIGTERM, return the FlyConfig.

    Shared by ``mardpg fly`` and the lock-step HIL runtime (``hil.lockstep_runtime``).
    """
    import logging
    import math
    import signal
    import sys

    from deploy.mavlink_io import load_signing_key
    from deploy.runtime import FlyConfig

    if args.rate is not None and not 0.5 <= args.rate <= 200:
        raise ValueError(f"--rate must be in [0.5, 200] Hz, got {args.rate}")
    if not 1 <= args.sysid <= 254:
        raise ValueError(f"--sysid must be in 1..254, got {args.sysid}")
    check_rt_priority(getattr(args, "rt_priority", 0))
    if args.uav_index < 0:
        raise ValueError(f"--uav-index must be >= 0, got {args.uav_index}")
    if args.start_alt is not None and args.start_alt <= 0:
        raise ValueError(
            f"--start-alt must be a positive height above home in m, got {args.start_alt}"
        )
    from deploy.planner import check_model_args, parse_geofence

    parse_geofence(getattr(args, "geofence", None))  # a clear error before anything connects
    sigma = float(getattr(args, "range_sigma", 0.0))
    if not (math.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"--range-sigma must be a noise sigma >= 0 in m, got {sigma}")
    if sigma > 0.0 and not getattr(args, "shield", False):
        raise ValueError("--range-sigma tells the shield the sensor noise: it needs --shield")
    check_model_args(args.model, getattr(args, "shield", False))
    sensors = getattr(args, "sensors", "mavlink")
    if sensors != "mavlink" and getattr(args, "sensor_connect", None):
        raise ValueError(
            "--sensor-connect is a second DISTANCE_SENSOR link: it needs --sensors mavlink"
        )
    if getattr(args, "cloud_min_points", 1) < 1:
        raise ValueError(f"--cloud-min-points must be >= 1, got {args.cloud_min_points}")
    if sensors == "pointcloud":
        import importlib.util

        if importlib.util.find_spec("cyclonedds") is None:
            raise ValueError(
                "--sensors pointcloud reads ROS 2 topics over DDS: pip install 'mardpg-nav[ros2]'"
            )
        from deploy.dds import ros2_topic

        ros2_topic(args.cloud_topic)  # a clear error for a bad topic name
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    signal.signal(
        signal.SIGTERM, lambda *_: sys.exit(0)
    )  # run the finally: the flight log is written
    # before the link opens, nothing in flight yet; `mardpg fly` and the lock-step runtime alike
    apply_rt_priority(getattr(args, "rt_priority", 0))
    return FlyConfig(
        connect=args.connect,
        model=args.model,
        goal_ned_m=parse_goal(args.goal),
        autopilot=args.autopilot,
        rate_hz=args.rate,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
        target_sysid=args.sysid,
        uav_index=args.uav_index,
        start_alt_m=args.start_alt,
        arrival_radius_m=args.arrival_radius,
        land=args.land,
        climb_speed_m_s=args.climb_speed,
        log_dir=args.log_dir or None,
        log_stem=args.log_name,
        duration_s=args.duration,
        setup_timeout_s=args.setup_timeout,
        shield=bool(getattr(args, "shield", False)),
        geofence=getattr(args, "geofence", None),
        reengage=bool(getattr(args, "reengage", False)),
        range_sigma_m=sigma,
        sensors=sensors,
        sensor_connect=getattr(args, "sensor_connect", None),
        cloud_topic=getattr(args, "cloud_topic", "points"),
        cloud_min_points=getattr(args, "cloud_min_points", 1),
        cloud_frame=getattr(args, "cloud_frame", "flu"),
    )
