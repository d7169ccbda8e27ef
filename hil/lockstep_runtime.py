"""``mardpg fly`` on the simulator's clock: the lock-step variant of the onboard runtime.

:class:`deploy.runtime.Runtime` ticks on ``time.monotonic()`` deadlines. For lock-step
HIL the clock must be the simulator's instead (as PX4 SITL runs on Gazebo's clock),
so that every control period sees exactly one sensor frame and the world advances
only when every runtime has answered. This subclass changes nothing but the clock:

* the bridge ends every sensor frame of tick ``k`` with SYSTEM_TIME
  (``time_boot_ms`` = virtual time of tick ``k``) — the clock beacon;
* on the beacon the runtime runs one :meth:`Runtime.tick` with ``now`` = that time
  (all its timeouts, staleness checks and state-machine delays run in virtual time;
  its setpoints' ``time_boot_ms`` echo the tick), then answers with SYSTEM_TIME of
  the same ``time_boot_ms``: "tick done". MAVLink over UDP on one host keeps order,
  so the setpoints of the tick reach the bridge before the answer.

Sensor messages are stamped with their own ``time_boot_ms``. The flight log's
``latency_us`` is the wall time of the tick. Same arguments as ``mardpg fly``.
Run as ``python -m hil.lockstep_runtime --connect … --model … --goal …``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from deploy import mavlink_io as mio
from deploy.runtime import FlyConfig, Runtime

_STAMPED = ("ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR")


class LockstepRuntime(Runtime):
    def __init__(self, cfg: FlyConfig, idle_timeout_s: float = 30.0):
        super().__init__(cfg)
        self.vnow = 0.0
        self.t0 = 0.0
        self.state_t = 0.0
        self.next_hb_t = 0.0
        self.idle_timeout_s = idle_timeout_s
        self.cloud_wait_s = 1.0  # wall s to wait for a tick's point cloud (DDS) after its beacon
        self._tick_wall = time.monotonic()
        row = self.flog.row

        def _row(values: dict) -> None:
            values["latency_us"] = (time.monotonic() - self._tick_wall) * 1e6
            row(values)

        self.flog.row = _row
        src = getattr(self.sensors, "source", None)
        # a point cloud stamped on the simulator's clock: wait for the tick's cloud, age it in virtual time
        self.cloud_source = src if hasattr(src, "wait_for") else None
        if self.cloud_source is not None:
            self.cloud_source.clock = lambda: self.vnow

    def _msg_now(self, msg) -> float:
        if msg.get_type() in _STAMPED:
            return max(self.vnow, msg.time_boot_ms / 1000.0)
        return self.vnow

    def run(self) -> int:
        last_rx = time.monotonic()
        try:
            while self.exit_code is None:
                mio.wait_readable([self.conn], 0.5)
                got = False
                for msg in mio.drain(self.conn):
                    got = True
                    if (
                        msg.get_type() == "SYSTEM_TIME"
                        and msg.get_srcSystem() == self.cfg.target_sysid
                    ):
                        t_ms = int(msg.time_boot_ms)
                        self.vnow = t_ms / 1000.0
                        self._tick_wall = time.monotonic()
                        if self.cloud_source is not None:
                            self.cloud_source.wait_for(self.vnow, self.cloud_wait_s)
                        self.tick(self.vnow, 0.0)
                        self.mav.system_time_send(0, t_ms)
                    else:
                        self.handle(msg, self._msg_now(msg))
                now = time.monotonic()
                if got:
                    last_rx = now
                elif now - last_rx > self.idle_timeout_s:
                    self.reason = f"no traffic from the bridge for {self.idle_timeout_s:.0f} s"
                    break
        finally:
            self.close()
        return self.exit_code or 0


def main(argv: list[str] | None = None) -> int:
    from mardpg_nav.commands import fly

    p = argparse.ArgumentParser(
        prog="python -m hil.lockstep_runtime", description=__doc__.splitlines()[0]
    )
    fly.configure(p)
    p.add_argument("--idle-timeout", type=float, default=30.0,
                   help="exit when the bridge sends nothing for this many wall-clock s")  # fmt: skip
    args = p.parse_args(argv)
    cfg = fly.setup_from_args(args)
    rt = LockstepRuntime(cfg, idle_timeout_s=args.idle_timeout)
    try:
        code = rt.run()
    except KeyboardInterrupt:
        return 130
    if rt.state == "FAILED":
        print(f"lockstep runtime: error: {rt.reason}", file=sys.stderr)
    return code if math.isfinite(code) else 1


if __name__ == "__main__":
    sys.exit(main())
