"""``mardpg bench deploy``: sensor frame in -> setpoint out with N runtimes and N mock autopilots on
loopback.

Each runtime (a ``mardpg fly`` process) times, every control period, from its
deadline wake-up through draining the link (the latest sensor frame in), the
checks, the observation, the ONNX step and the SET_POSITION_TARGET_LOCAL_NED
send (setpoint out). The N mocks run in this process and also record the gaps
between setpoints they receive. Only periods in the POLICY state count.
"""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n", type=int, default=10, help="number of runtime + mock autopilot pairs")
    p.add_argument(
        "--rate", type=float, default=20.0, help="control rate and sensor stream rate, Hz"
    )
    p.add_argument("--seconds", type=float, default=10.0, help="measured flight time in POLICY, s")
    p.add_argument(
        "--model",
        default=None,
        help="ONNX actor; default: export an untrained MARDPG actor (needs torch)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="each runtime's `mardpg fly --rt-priority N` (SCHED_FIFO; the mocks stay on the "
        "default scheduler, as an autopilot on its own board would not compete); 0 = off",
    )
    p.add_argument("--json", default=None, help="write the figures to this JSON file")


def run(args: argparse.Namespace) -> int:
    import csv
    import json
    import os
    import socket
    import subprocess
    import sys
    import tempfile
    import time
    from pathlib import Path

    import numpy as np

    from deploy import mavlink_io as mio
    from hil.mock_autopilot import MockThread
    from mardpg_core.spec import DEFAULT_SPEC

    if args.n < 1 or args.rate <= 0 or args.seconds <= 0:
        raise ValueError("--n, --rate and --seconds must be positive")
    if args.rt_priority:
        from deploy.flyargs import probe_rt_priority

        probe_rt_priority(args.rt_priority)  # the runtimes' one-line error before any starts
    tmp = Path(tempfile.mkdtemp(prefix="mardpg_bench_deploy_"))
    if args.model is None:
        from mardpg_train.export import export_actor
        from mardpg_train.networks import Actor

        a = Actor()
        model = export_actor(
            a,
            tmp / "actor.onnx",
            algo="mardpg",
            agent_index=0,
            sharing="all",
            train_config={"untrained": True},
            metrics=None,
            spec=a.spec,
        )
    else:
        model = Path(args.model)

    def free_port() -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    mocks, procs = [], []
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        for i in range(args.n):
            port = free_port()
            m = MockThread(f"udpout:127.0.0.1:{port}", sysid=1, stream_hz=args.rate).start()
            mocks.append(m)
            # an untrained policy may fly anywhere; the mock's free space keeps it valid
            procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "mardpg_nav.cli",
                        "fly",
                        "--connect",
                        f"udpin:127.0.0.1:{port}",
                        "--model",
                        str(model),
                        "--goal",
                        "5000,0,-3",
                        "--start-alt",
                        "3",
                        "--climb-speed",
                        "3",
                        "--rate",
                        str(args.rate),
                        "--log-dir",
                        str(tmp),
                        "--log-name",
                        f"uav_{i}",
                        "--duration",
                        str(args.seconds + 25),
                        "--log-level",
                        "WARNING",
                        "--rt-priority",
                        str(args.rt_priority),
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                )
            )
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and not all(
            len(m.setpoints) > 3 and np.linalg.norm(m.setpoints[-1][2]) > 4.9 for m in mocks
        ):
            time.sleep(0.1)
        t_start = time.monotonic()
        time.sleep(args.seconds)
        t_stop = time.monotonic()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for m in mocks:
            m.stop()
    lat, missed, gaps, flying = [], 0, [], 0
    for i in range(args.n):
        js = tmp / f"uav_{i}.json"
        if not js.exists():
            continue
        missed += json.loads(js.read_text())["counts"]["missed_periods"]
        with open(tmp / f"uav_{i}.csv") as f:
            rows = [r for r in csv.DictReader(f) if r["state"] == "POLICY"]
        flying += bool(rows)
        lat += [float(r["latency_us"]) for r in rows]
        ts = np.array([sp[0] for sp in mocks[i].setpoints if t_start <= sp[0] <= t_stop])
        if ts.size > 1:
            gaps.append(float(np.diff(ts).max()))
    if not lat:
        raise ValueError(f"no runtime reached the POLICY state; logs are in {tmp}")
    a = np.asarray(lat)
    period_ms = 1000.0 / args.rate
    res = {
        "n_pairs": args.n,
        "rate_hz": args.rate,
        "seconds": args.seconds,
        "flying": flying,
        "decisions": int(a.size),
        "latency_us": {
            "p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1),
        },
        "missed_control_periods": int(missed),
        "max_setpoint_gap_ms": round(max(gaps) * 1000, 1) if gaps else None,
        "period_ms": period_ms,
        "cpu_count": os.cpu_count(),
        "rt_priority": args.rt_priority,
        "logs": str(tmp),
        # what one runtime needs from its autopilot on a serial link (8N1: baud / 10 bytes/s)
        "serial_need_B_s": round(mio.serial_budget(DEFAULT_SPEC.n_rays, args.rate)),
        "serial_need_signed_B_s": round(
            mio.serial_budget(DEFAULT_SPEC.n_rays, args.rate, signed=True)
        ),
    }
    print(
        f"{args.n} runtimes + {args.n} mock autopilots at {args.rate:.0f} Hz on loopback, "
        f"{flying} flying, {a.size} decisions"
        + (f", runtimes SCHED_FIFO {args.rt_priority}" if args.rt_priority else "")
    )
    print(
        f"  sensor frame in -> setpoint out: p50 {res['latency_us']['p50'] / 1000:.3f} ms, "
        f"p99 {res['latency_us']['p99'] / 1000:.3f} ms, max "
        f"{res['latency_us']['max'] / 1000:.3f} ms"
    )
    print(
        f"  missed control periods: {missed}; largest setpoint gap at a mock: "
        f"{res['max_setpoint_gap_ms']} ms "
        f"(period {period_ms:.0f} ms)"
    )
    print(
        f"  serial link per UAV: {res['serial_need_B_s']} B/s from the autopilot "
        f"({res['serial_need_signed_B_s']} signed), i.e. at least "
        f"{10 * res['serial_need_B_s']} baud"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
        print(f"wrote {args.json}")
    return 0
