"""``mardpg fly`` on the simulator's clock: the onboard runtime driven by the bridge's clock beacon.

:class:`deploy.runtime.Runtime` takes its clock as an argument. In flight
:func:`deploy.runtime.run_realtime` ticks it on ``time.monotonic()`` deadlines; for lock-step
HIL :func:`run_lockstep` ticks the same class on the simulator's clock instead (as PX4 SITL
runs on Gazebo's clock), so that every control period sees exactly one sensor frame and the
world advances only when every runtime has answered:

* the bridge ends every sensor frame of tick ``k`` with SYSTEM_TIME
  (``time_boot_ms`` = virtual time of tick ``k``): the clock beacon;
* on the beacon the :class:`SteppedClock` is set to that time and the runtime runs one
  :meth:`Runtime.tick` at it (all its timeouts, staleness checks and state-machine delays
  run in virtual time; its setpoints' ``time_boot_ms`` echo the tick), then answers with
  SYSTEM_TIME of the same ``time_boot_ms``: "tick done". MAVLink over UDP on one host keeps
  order, so the setpoints of the tick reach the bridge before the answer.

Sensor messages are stamped with their own ``time_boot_ms``. A point-cloud range source
(``--sensors pointcloud``: the bridge publishes each tick's cloud over DDS before its beacon,
stamped in virtual time) ages its clouds on the :class:`SteppedClock` and, on each beacon,
waits up to ``cloud_wait_s`` wall-clock s for the tick's cloud. The flight log's
``latency_us`` is the wall time of the tick. Same arguments as ``mardpg fly``.
Run as ``python -m hil.lockstep_runtime --connect … --model … --goal …``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from deploy import flyargs
from deploy import mavlink_io as mio
from deploy.runtime import Runtime
from deploy.states import State

_STAMPED = ("ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR")


class SteppedClock:
    """A clock that stands still until it is set: the simulator's time, s."""

    def __init__(self, t_s: float = 0.0):
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def run_lockstep(
    rt: Runtime, clock: SteppedClock, idle_timeout_s: float = 30.0, cloud_wait_s: float = 1.0
) -> int:
    """Tick ``rt`` once per clock beacon from its vehicle until it is done or the bridge is silent.

    ``rt`` must have been built with ``clock`` (its start time is the clock's). The runtime
    is closed in every case (after :meth:`Runtime.exit_hold` if it was flying); exits after
    ``idle_timeout_s`` wall-clock s without traffic.
    """
    last_rx = time.monotonic()
    # a point cloud stamped on the simulator's clock: wait for the tick's cloud, age it in virtual
    # time
    cloud = rt.ranges if hasattr(rt.ranges, "wait_for") else None
    if cloud is not None:
        cloud.clock = clock
    try:
        while rt.exit_code is None:
            mio.wait_readable([rt.conn], 0.5)
            got = False
            for msg in mio.drain(rt.conn):
                got = True
                if msg.get_type() == "SYSTEM_TIME" and msg.get_srcSystem() == rt.cfg.target_sysid:
                    t_ms = int(msg.time_boot_ms)
                    clock.t_s = t_ms / 1000.0
                    wall = time.monotonic()
                    if cloud is not None:
                        cloud.wait_for(clock.t_s, cloud_wait_s)
                    rt.ranges.poll(clock.t_s)
                    rt.tick(clock.t_s, 0.0, wall_start=wall)
                    rt.mav.system_time_send(0, t_ms)
                elif msg.get_type() in _STAMPED:
                    rt.handle(msg, max(clock.t_s, msg.time_boot_ms / 1000.0))
                else:
                    rt.handle(msg, clock.t_s)
            now = time.monotonic()
            if got:
                last_rx = now
            elif now - last_rx > idle_timeout_s:
                rt.exit_reason = f"no traffic from the bridge for {idle_timeout_s:.0f} s"
                break
    finally:
        try:
            # the hold mode goes out once: the simulated world does not advance to answer it
            rt.exit_hold(wait_s=0.0)
        finally:
            rt.close()
    return rt.exit_code or 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hil.lockstep_runtime", description=__doc__.splitlines()[0]
    )
    flyargs.configure(p)
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=30.0,
        help="exit when the bridge sends nothing for this many wall-clock s",
    )
    args = p.parse_args(argv)
    cfg = flyargs.setup_from_args(args)
    clock = SteppedClock(0.0)
    rt = Runtime(cfg, clock=clock)
    try:
        code = run_lockstep(rt, clock, idle_timeout_s=args.idle_timeout)
    except KeyboardInterrupt:
        return 130
    if rt.state is State.FAILED:
        print(f"lockstep runtime: error: {rt.reason}", file=sys.stderr)
    return code if math.isfinite(code) else 1


if __name__ == "__main__":
    sys.exit(main())
