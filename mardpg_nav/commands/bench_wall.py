"""``mardpg bench wall``: a wall across the path, flown through the HIL chain against a slow
vehicle.

One UAV per flight, in a custom world: a floor-to-ceiling wall (``--wall-half-width`` m to
each side of the straight line) halfway between the start and a goal 40 m behind it. Flight
``k`` of ``--flights`` shifts start and goal sideways by an offset spread evenly over
``±--offset`` m, so the wall's end is nearer one side or the other. Every flight is a full
``mardpg hil`` episode (lock-step; the runtime is :mod:`hil.lockstep_runtime`, i.e. the
onboard runtime on the simulator's clock) against mock vehicles with ``--response``
(default lag03: 0.3 s lag on velocity and yaw, 200 °/s yaw-rate cap).

Prints per flight the outcome, the smallest clearance to the wall (m, surface to the UAV's
sphere) and the largest difference between the runtime's heading and the vehicle's reported
yaw (from the flight log), then the number of flights that touched the wall.
"""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="onnx_models/mardpg", help="ONNX actor or model folder")
    p.add_argument(
        "--response",
        default="lag03",
        choices=("ideal", "px4", "arducopter", "lag03"),
        help="mock vehicle response (mardpg_sim.vehicle.PRESETS)",
    )
    p.add_argument("--flights", type=int, default=20, help="flights (start/goal offsets)")
    p.add_argument(
        "--offset", type=float, default=6.0, help="largest sideways offset of start and goal, m"
    )
    p.add_argument(
        "--wall-half-width", type=float, default=8.0, help="wall half-width across the path, m"
    )
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way link latency, ms")
    p.add_argument("--base-port", type=int, default=17640, help="UDP port of the UAV's link")
    p.add_argument("--log-dir", default="hil_logs/bench_wall", help="flight logs")
    p.add_argument("--json", default=None, help="write per-flight figures here")


def wall_world(offset_m: float, half_width_m: float) -> dict:
    """Obstacles, start and goal of one flight (world frame, m): the wall at x = 40 across y."""
    wall = {
        "shape": "box",
        "position": [40.0, 40.0, 30.0],
        "orientation": [0.0, 0.0, 0.0, 1.0],
        "half_extents": [0.5, float(half_width_m), 30.0],
    }
    y = 40.0 + float(offset_m)
    return {"obstacles": (wall,), "starts": ((20.0, y, 30.0),), "goals": ((60.0, y, 30.0),)}


def _wall_clearance_m(traj, half_width_m: float, radius_m: float) -> float:
    import numpy as np

    p = np.asarray(traj, dtype=np.float64).reshape(-1, 3)
    dx = np.maximum(np.abs(p[:, 0] - 40.0) - 0.5, 0.0)
    dy = np.maximum(np.abs(p[:, 1] - 40.0) - half_width_m, 0.0)
    return float((np.hypot(dx, dy) - radius_m).min())


def _max_heading_error_deg(csv_path) -> float | None:
    import csv
    import math

    worst = None
    try:
        with open(csv_path, newline="") as f:
            for row in csv.DictReader(f):
                if (
                    row.get("state") != "POLICY"
                    or not row.get("heading_rad")
                    or not row.get("yaw_rad")
                ):
                    continue
                # the runtime's heading (sim frame, from east) against the vehicle's NED yaw
                yaw_as_heading = math.pi / 2 - float(row["yaw_rad"])
                d = (float(row["heading_rad"]) - yaw_as_heading + math.pi) % (2 * math.pi) - math.pi
                worst = abs(d) if worst is None else max(worst, abs(d))
    except OSError:
        return None
    return None if worst is None else math.degrees(worst)


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    import numpy as np

    from hil.faults import FaultConfig
    from hil.launcher import HilConfig, run_hil
    from mardpg_sim.metrics import COLLIDED

    if args.flights < 1:
        raise ValueError(f"--flights must be >= 1, got {args.flights}")
    if not (args.offset >= 0 and args.wall_half_width > 0):
        raise ValueError("--offset must be >= 0 and --wall-half-width > 0 (m)")
    offsets = (
        np.linspace(-args.offset, args.offset, args.flights) if args.flights > 1 else np.zeros(1)
    )
    rows = []
    for k, off in enumerate(offsets):
        w = wall_world(float(off), args.wall_half_width)
        log_dir = Path(args.log_dir) / f"flight{k:02d}"
        cfg = HilConfig(
            model=args.model,
            uavs=1,
            scene="custom",
            density=0.0,
            episodes=1,
            world_seeds=(k,),
            base_port=args.base_port,
            max_steps=300,
            log_dir=str(log_dir),
            faults=FaultConfig(delay_ms=args.delay_ms),
            response=args.response,
            **w,
        )
        rep = run_hil(cfg)
        rec = rep["_records"][0]
        ep = rep["hil"]["episodes"][0]
        rt = ep["runtimes"][0]
        from mardpg_core.spec import DEFAULT_SPEC

        clearance = _wall_clearance_m(
            rec.trajectory_m[:, 0], args.wall_half_width, DEFAULT_SPEC.uav_radius_m
        )
        csv_path = Path(rt["log"]).with_suffix(".csv")
        row = {
            "flight": k,
            "offset_m": float(off),
            "outcome": ["", "arrived", "collided", "trapped"][int(rec.outcome[0])],
            "touched_wall": bool(rec.outcome[0] == COLLIDED and clearance < 0.05),
            "min_wall_clearance_m": round(clearance, 3),
            "max_heading_minus_yaw_deg": _max_heading_error_deg(csv_path),
            "final_state": rt.get("final_state"),
            "steps": int(rec.steps[0]),
        }
        rows.append(row)
        he = row["max_heading_minus_yaw_deg"]
        print(
            f"flight {k:2d} offset {off:+5.2f} m: {row['outcome']:8s} wall clearance "
            f"{clearance:6.2f} m  "
            f"max |heading - yaw| {'n/a' if he is None else f'{he:5.1f} deg'}",
            file=sys.stderr,
            flush=True,
        )
    touched = sum(r["touched_wall"] for r in rows)
    arrived = sum(r["outcome"] == "arrived" for r in rows)
    worst = max((r["max_heading_minus_yaw_deg"] or 0.0) for r in rows)
    print(
        f"bench wall: {args.model} vs {args.response} vehicle (delay {args.delay_ms:g} "
        "ms): wall touched in "
        f"{touched}/{len(rows)} flights, arrived {arrived}/{len(rows)}, largest |heading "
        f"- yaw| {worst:.0f} deg"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps(
                {
                    "args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
                    "flights": rows,
                    "touched": touched,
                    "arrived": arrived,
                },
                indent=2,
            )
        )
        print(f"wrote {args.json}")
    return 0
