"""``mardpg mock-autopilot``: a PX4-like (or ArduPilot-like) mock autopilot on one MAVLink link."""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--link",
        default="udpout:127.0.0.1:14540",
        help="pymavlink URL; like PX4 SITL it sends to the offboard API port where the runtime "
        "or a ground station listens with udpin:0.0.0.0:14540",
    )
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1-254)")
    p.add_argument(
        "--ardupilot",
        action="store_true",
        help="ArduCopter personality: autopilot 3, GUIDED = 4, 3 s setpoint timeout",
    )
    p.add_argument(
        "--stream-hz",
        type=float,
        default=20.0,
        help="rate of ATTITUDE, LOCAL_POSITION_NED and the 25 DISTANCE_SENSOR messages, Hz",
    )
    p.add_argument("--start", default="0,0,0", help="start position N,E,D in the local frame, m")
    p.add_argument("--yaw-deg", type=float, default=0.0, help="initial yaw, deg from north (NED)")
    p.add_argument(
        "--response",
        default="ideal",
        choices=("ideal", "px4", "arducopter", "lag03"),
        help="vehicle response: ideal (50 ms lag, no limits), px4 / arducopter (lags and limits "
        "from the autopilots' parameter defaults, docs/HIL.md), lag03 (0.3 s lag, 200 deg/s yaw)",
    )
    p.add_argument(
        "--signing-key",
        default=None,
        help="file with the MAVLink 2 signing key (32 raw bytes or 64 hex digits); "
        "unsigned traffic is then rejected",
    )
    p.add_argument(
        "--duration", type=float, default=0.0, help="stop after this many s (0 = run until killed)"
    )
    p.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING)")


def _triple(text: str, name: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise ValueError(f"{name} must be three comma-separated numbers N,E,D in m, got {text!r}")
    return vals  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    import logging
    import math
    import signal
    import sys

    from deploy.mavlink_io import load_signing_key
    from hil.mock_autopilot import main

    if not 1 <= args.sysid <= 254:
        raise ValueError(f"--sysid must be in 1..254, got {args.sysid}")
    if args.stream_hz <= 0:
        raise ValueError(f"--stream-hz must be positive, got {args.stream_hz}")
    logging.basicConfig(
        level=args.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    key = load_signing_key(args.signing_key) if args.signing_key else None
    return main(
        args.link,
        sysid=args.sysid,
        ardupilot=args.ardupilot,
        signing_key=key,
        stream_hz=args.stream_hz,
        duration_s=args.duration or None,
        start_ned=_triple(args.start, "--start"),
        yaw_rad=math.radians(args.yaw_deg),
        response=args.response,
    )
