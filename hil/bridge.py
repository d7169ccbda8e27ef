"""PyBullet <-> MAVLink bridge: one world, N mock autopilots on N UDP links, fault injection.

One bridge process owns the world (a :class:`HilSim`, i.e. :class:`MultiUAVSim` whose
state is driven by the vehicles' motion) and one :class:`hil.mock_autopilot.MockVehicle`
per UAV on its own link ``udpout:127.0.0.1:{base_port + i}`` (sysid ``i + 1``), as PX4
SITL does. Per bridge tick: deliver what the (faulty) links let through, move every
vehicle by its autopilot's response to the runtime's setpoints, evaluate collisions,
arrivals and the time limit exactly as ``MultiUAVSim.step`` does, cast every flying
UAV's 25 rays in one ``rayTestBatch``, and publish HEARTBEAT, ATTITUDE,
LOCAL_POSITION_NED and 25 DISTANCE_SENSOR (orientation 100 + ray quaternion, cm).

Two clocks:

* lock-step (:meth:`Bridge.run_lockstep`): virtual time ``k · spec.step_dt_s``; after the
  sensor frame of tick ``k`` the bridge sends the clock beacon SYSTEM_TIME and waits for
  every runtime's answer (see :mod:`hil.lockstep_runtime`) before it advances the world.
  The mock vehicles follow velocity setpoints with no lag (``tau_s = 0``), so one tick
  moves a UAV by ``v · dt`` along the commanded heading/climb: equation (1) exactly.
* real time (:meth:`Bridge.run_realtime`): ``time.monotonic()``, sensors at ``sensor_hz``,
  first-order velocity lag; the runtimes are plain ``mardpg fly`` processes on their own
  10 Hz deadlines.

Local frame: the mock's local origin is the world origin, so LOCAL_POSITION_NED =
``sim_to_ned(pos)`` and home (the ground, D = 0) lies under the start.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from deploy import mavlink_io as mio
from hil.faults import DOWNLINK, UPLINK, FaultConfig, LinkFaults
from hil.mock_autopilot import OFFBOARD_TIMEOUT_S, MockVehicle
from mardpg_core.frames import heading_to_yaw_ned, ned_to_sim, sim_to_ned, yaw_ned_to_heading
from mardpg_sim.core import (
    EVENT_COLLIDED,
    EVENT_NONE,
    EVENT_TRAPPED,
    MultiUAVSim,
    SimConfig,
)
from mardpg_sim.metrics import EpisodeRecord


def cloud_grid(spec, step_deg: float) -> np.ndarray:
    """(g, 3) body-FLU unit directions of a yaw x pitch grid, ``step_deg`` apart, that spans the
    spec's ray fan plus its cone (at least the point-cloud tolerance) and one step."""
    from deploy.pointcloud import MIN_CONE_DEG

    if not 0.1 <= step_deg <= 10.0:
        raise ValueError(f"cloud grid spacing must be in [0.1, 10] deg, got {step_deg}")
    margin = max(spec.ray_cone_half_angle_deg, MIN_CONE_DEG) + step_deg
    ymax = max(abs(y) for y in spec.ray_yaw_deg) + margin
    pmax = min(max(abs(p) for p in spec.ray_pitch_deg) + margin, 89.0)
    yaw = np.arange(-math.floor(ymax / step_deg), math.floor(ymax / step_deg) + 1) * step_deg
    pitch = np.arange(-math.floor(pmax / step_deg), math.floor(pmax / step_deg) + 1) * step_deg
    p, y = np.deg2rad(pitch)[:, None], np.deg2rad(yaw)[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)), -1)
    return d.reshape(-1, 3)


class HilSim(MultiUAVSim):
    """MultiUAVSim whose UAVs are moved from outside (by the vehicles) through
    :meth:`MultiUAVSim.advance`, not by actions."""


@dataclass
class BridgeConfig:
    sim: SimConfig
    lockstep: bool = True
    base_port: int = 14540
    sensor_hz: float = 20.0
    """Real-time mode: ATTITUDE/LOCAL_POSITION_NED/DISTANCE_SENSOR rate, Hz (lock-step:
    1/step_dt)."""
    autopilot: str = "px4"
    offboard_timeout_s: float | None = (
        None  # None: PX4 COM_OF_LOSS_T 1 s / ArduCopter GUID_TIMEOUT 3 s
    )
    """Setpoint-loss timeout of the mock autopilots (PX4 COM_OF_LOSS_T / ArduPilot GUID_TIMEOUT)."""
    faults: FaultConfig = field(default_factory=FaultConfig)
    fault_seed: int = 0
    tick_timeout_s: float = 5.0
    """Lock-step: wall-clock s to wait for one runtime's answer before counting it as missed."""
    startup_timeout_s: float = 90.0
    """Wall-clock s to wait for every runtime to answer the first frame (lock-step)."""
    setup_timeout_s: float = 30.0
    """Episode-clock s allowed for take-off/mode/arming before the episode starts anyway."""
    tau_s: float = 0.05
    """Real-time mode: velocity lag of the mock vehicles, s (``response`` ideal)."""
    response: str = "ideal"
    """Vehicle response of the mock vehicles (:data:`mardpg_sim.vehicle.PRESETS`): ideal = the
    lag-free eq. (1) vehicle in lock-step, ``tau_s`` lag in real time."""
    physics_substeps: int = 10
    """Lock-step with a non-ideal response: physics steps per tick (ideal: one, eq. (1) exactly)."""
    sensors: str = "mavlink"
    """Range source the runtimes fly: ``mavlink`` (DISTANCE_SENSOR) or ``pointcloud`` (the bridge
    also publishes each UAV's ray grid as a ROS 2 PointCloud2 over DDS,
    :meth:`Bridge.cloud_topic`)."""
    cloud_grid_deg: float = 2.5
    """Point-cloud mode: angular spacing of the ray grid, deg (yaw and pitch). 2.5° puts a grid
    point on every ray of the default spec (yaw 30° and pitch 22.5° apart)."""


class Endpoint:
    """One UAV's link: pymavlink connection, mock vehicle, faulty link, counters."""

    def __init__(self, bridge: Bridge, i: int):
        cfg = bridge.cfg
        self.i = i
        self.sysid = i + 1
        self.port = cfg.base_port + i
        self.conn = mio.connect(
            f"udpout:127.0.0.1:{self.port}",
            source_system=self.sysid,
            source_component=mio.MAV_COMP_ID_AUTOPILOT1,
        )
        sim = bridge.sim
        start_ned = sim_to_ned(sim.start[i])
        self.veh = MockVehicle(
            self.conn.mav,
            sysid=self.sysid,
            personality=cfg.autopilot,
            spec=sim.spec,
            stream_hz=1e-3
            if cfg.lockstep
            else cfg.sensor_hz,  # lock-step: frames sent per tick by the bridge
            ranges_provider=lambda _v, i=i: bridge.sim.ranges_m[i],
            start_ned=start_ned,
            yaw_rad=float(heading_to_yaw_ned(sim.heading[i])),
            tau_s=0.0 if cfg.lockstep else cfg.tau_s,
            offboard_timeout_s=cfg.offboard_timeout_s,
            clock=bridge.clock,
            response=cfg.response,
        )
        self.veh.home_ned = np.array(
            [start_ned[0], start_ned[1], 0.0]
        )  # the ground under the start
        self.faults = (
            LinkFaults(cfg.faults, np.random.default_rng([cfg.fault_seed, i]))
            if cfg.faults.any
            else None
        )
        self.now = 0.0
        self.veh.outgoing_hook = self._outgoing
        self.acked_ms = -1
        self.alive = True
        self.missed_ticks = 0
        self.climb = 0.0

    def _outgoing(self, msg):
        if self.faults is None:
            return msg
        self.faults.submit(DOWNLINK, msg, self.now)
        return None

    def receive(self, msg, bridge: Bridge) -> None:
        if msg.get_srcSystem() != self.sysid:
            return
        if msg.get_type() == "SYSTEM_TIME":
            self.acked_ms = max(self.acked_ms, int(msg.time_boot_ms))
            return
        if self.faults is None:
            self.veh.handle(msg)
        else:
            self.faults.submit(UPLINK, msg, self.now)

    def flush(self, now: float) -> None:
        """Deliver the faulty link's due messages in both directions."""
        if self.faults is None:
            return
        for d, m in self.faults.due(now):
            if d == DOWNLINK:
                self.veh.mav.send(m)
            else:
                self.veh.handle(m)

    def beacon(self, t_ms: int) -> None:
        self.conn.mav.system_time_send(0, t_ms)

    def counts(self) -> dict:
        mav = self.conn.mav
        out = {
            "packets_sent": int(mav.total_packets_sent),
            "bytes_sent": int(mav.total_bytes_sent),
            "packets_received": int(mav.total_packets_received),
            "bytes_received": int(mav.total_bytes_received),
            "setpoints_received": int(self.veh.setpoints_received),
            "missed_ticks": self.missed_ticks,
        }
        if self.faults is not None:
            out["faults"] = dict(self.faults.counts)
        return out

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


class Bridge:
    """See the module docstring. ``open(seed)`` builds the world and the links, then a ``run_*``."""

    def __init__(self, cfg: BridgeConfig):
        self.offboard_timeout_s = cfg.offboard_timeout_s or OFFBOARD_TIMEOUT_S[cfg.autopilot]
        self.cfg = cfg
        self.spec = cfg.sim.spec
        self.sim = HilSim(cfg.sim)
        self.vclock = 0.0
        self.endpoints: list[Endpoint] = []
        self.alive_check = None  # callable(i) -> bool: is runtime i's process still running
        self.cloud_pubs: list = []
        self.cloud_grid_body = (
            cloud_grid(self.spec, cfg.cloud_grid_deg) if cfg.sensors == "pointcloud" else None
        )

    def cloud_topic(self, i: int) -> str:
        """ROS 2 topic of UAV ``i``'s point cloud (the base port keeps concurrent bridges apart)."""
        return f"hil{self.cfg.base_port}/uav{i}/points"

    @property
    def cloud_points_per_uav(self) -> int:
        return 0 if self.cloud_grid_body is None else len(self.cloud_grid_body)

    def _publish_clouds(self, stamp_s: float) -> None:
        """Every UAV's ray grid in one batched cast; hits at their range, no hit at range_max_m
        (body FLU)."""
        if self.cloud_grid_body is None:
            return
        from deploy.dds import PointCloud2Publisher, make_pointcloud2

        sim, grid = self.sim, self.cloud_grid_body
        n, g = sim.n_uavs, len(grid)
        while len(self.cloud_pubs) < n:
            self.cloud_pubs.append(PointCloud2Publisher(self.cloud_topic(len(self.cloud_pubs))))
        h = sim.heading
        c, s_ = np.cos(h)[:, None], np.sin(h)[:, None]
        dirs = np.empty((n, g, 3))
        dirs[..., 0] = c * grid[:, 0] - s_ * grid[:, 1]
        dirs[..., 1] = s_ * grid[:, 0] + c * grid[:, 1]
        dirs[..., 2] = grid[:, 2]
        origins = np.broadcast_to(sim.pos[:, None, :], dirs.shape).reshape(-1, 3)
        owner = np.repeat(np.arange(n), g)
        ranges = sim.world.cast_rays(origins, dirs.reshape(-1, 3), owner).reshape(n, g)
        for i in range(n):
            self.cloud_pubs[i].publish(make_pointcloud2(grid * ranges[i][:, None], stamp_s))

    def _clouds_matched(self) -> bool:
        return self.cloud_grid_body is None or (
            len(self.cloud_pubs) == self.sim.n_uavs
            and all(p.matched() > 0 for p in self.cloud_pubs)
        )

    def clock(self) -> float:
        return self.vclock if self.cfg.lockstep else time.monotonic()

    def open(self, seed: int) -> None:
        self.close_links()
        self.seed = int(seed)
        self.sim.reset(self.seed)
        self.vclock = 0.0
        self.endpoints = [Endpoint(self, i) for i in range(self.sim.n_uavs)]

    def goals_ned(self) -> np.ndarray:
        return sim_to_ned(self.sim.goal)

    # ------------------------------------------------------------------ shared steps
    def _set_now(self, now: float) -> None:
        for ep in self.endpoints:
            ep.now = now

    def _drain(self) -> None:
        for ep in self.endpoints:
            for msg in mio.drain(ep.conn):
                ep.receive(msg, self)

    def _flush(self, now: float) -> None:
        for ep in self.endpoints:
            ep.flush(now)

    def _vehicle_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = np.stack([ned_to_sim(ep.veh.pos_ned) for ep in self.endpoints])
        heading = np.array([float(yaw_ned_to_heading(ep.veh.yaw_rad)) for ep in self.endpoints])
        climb = np.empty(len(self.endpoints))
        for k, ep in enumerate(self.endpoints):
            v = ep.veh.vel_ned
            sp = float(np.linalg.norm(v))
            if sp > 1e-6:
                ep.climb = math.asin(float(np.clip(-v[2] / sp, -1.0, 1.0)))
            climb[k] = ep.climb
            ep.veh.pitch_rad = ep.climb  # ATTITUDE pitch: where the ray fan it casts points
        return pos, heading, climb

    def _ready(self, every: bool = True) -> bool:
        """Every (``every``) or any runtime flies a policy setpoint: armed, offboard, non-zero
        velocity."""
        flying = [
            v.armed
            and v.in_offboard
            and v.sp_vel_ned is not None
            and float(np.linalg.norm(v.sp_vel_ned)) > 0.1
            for v in (ep.veh for ep in self.endpoints)
        ]
        return all(flying) if every else any(flying)

    def _on_events(self, event: np.ndarray) -> None:
        for i in np.flatnonzero(event == EVENT_COLLIDED):
            v = self.endpoints[i].veh  # the airframe is down: motors off
            v.armed = False
            v.vel_ned[:] = 0.0

    # ------------------------------------------------------------------ lock-step
    def run_lockstep(self) -> EpisodeRecord:
        cfg, sim, spec = self.cfg, self.sim, self.spec
        dt_ms = int(round(spec.step_dt_s * 1000))
        dt = dt_ms / 1000.0
        wall0 = time.monotonic()
        self._handshake()
        k = 0
        started, t_start = False, math.nan
        ticks_active = np.zeros(sim.n_uavs, dtype=np.int64)
        ret = np.zeros(sim.n_uavs)
        traj = [sim.pos.copy()]
        times, vpos = [], []
        tail = -1  # ticks left after the last UAV finished: runtimes see the end (logs say ARRIVED)
        while tail != 0:
            t_ms = k * dt_ms
            now = t_ms / 1000.0
            self.vclock = now
            self._set_now(now)
            self._flush(now)
            self._publish_clouds(now)  # point-cloud mode: the tick's clouds before its beacon
            for ep in self.endpoints:
                if k == 0:
                    # frame 0 again, whole: a runtime that bound its port while the handshake
                    # was sending saw its beacon but not all of it (the 1 Hz HEARTBEAT above
                    # all), and would wait a virtual second for the next one
                    ep.veh.publish(now, force=True)
                else:
                    ep.veh.publish(now + 1e-6)  # HEARTBEAT, SYS_STATUS when due (1 Hz)
                    ep.veh.send_state()  # one sensor frame per tick
            self._flush(now)
            for ep in self.endpoints:
                ep.beacon(t_ms)
            self._await_acks(t_ms)
            self._flush(now)
            times.append(now)
            vpos.append(np.stack([ep.veh.pos_ned.copy() for ep in self.endpoints]))
            # first vehicle flying starts the clock; fault-free, all runtimes start on the same tick
            if not started and (self._ready(every=False) or now >= cfg.setup_timeout_s):
                started, t_start = True, now
                for ep in self.endpoints:
                    if ep.faults is not None:
                        ep.faults.episode_t0 = now
            n_sub = 1 if cfg.response == "ideal" else max(1, int(cfg.physics_substeps))
            for ep in self.endpoints:
                for _ in range(n_sub):
                    ep.veh.step_physics(dt / n_sub)  # x / 1 == x: ideal stays eq. (1) exactly
            if tail > 0:
                tail -= 1
            elif started:
                was = sim.active.copy()
                pos, heading, climb = self._vehicle_state()
                reward, event = sim.advance(pos, heading, climb)
                ret += reward
                ticks_active += was
                traj.append(sim.pos.copy())
                self._on_events(event)
                if sim.all_done:
                    tail = 3
            k += 1
        return self._result(ticks_active, dt, ret, t_start, wall0, traj, times, vpos)

    def _handshake(self) -> None:
        """Frame 0 + beacon, resent until every runtime answered (its process is up and bound)."""
        t_end = time.monotonic() + self.cfg.startup_timeout_s
        resend = False
        while True:
            self._publish_clouds(0.0)
            for ep in self.endpoints:
                if ep.acked_ms < 0:
                    ep.veh.publish(0.0, force=resend)
                    ep.flush(0.0)
                    ep.beacon(0)
            resend = True
            t_next = time.monotonic() + 0.3
            while time.monotonic() < t_next:
                mio.wait_readable([ep.conn for ep in self.endpoints], 0.05)
                self._drain()
                if all(ep.acked_ms >= 0 for ep in self.endpoints) and self._clouds_matched():
                    return
            for ep in self.endpoints:
                if ep.acked_ms < 0 and self.alive_check is not None and not self.alive_check(ep.i):
                    raise RuntimeError(
                        f"runtime of UAV {ep.i} (port {ep.port}) exited before it answered"
                    )
            if time.monotonic() > t_end:
                missing = [ep.i for ep in self.endpoints if ep.acked_ms < 0]
                raise RuntimeError(
                    f"runtimes of UAVs {missing} did not answer within "
                    f"{self.cfg.startup_timeout_s:.0f} s"
                )

    def _await_acks(self, t_ms: int) -> None:
        t_end = time.monotonic() + self.cfg.tick_timeout_s
        conns = [ep.conn for ep in self.endpoints]
        while True:
            self._drain()
            waiting = [ep for ep in self.endpoints if ep.alive and ep.acked_ms < t_ms]
            if not waiting:
                return
            now = time.monotonic()
            if now > t_end:
                for ep in waiting:
                    ep.missed_ticks += 1
                    if self.alive_check is not None and not self.alive_check(ep.i):
                        ep.alive = False
                return
            mio.wait_readable(conns, min(0.05, t_end - now))

    # ------------------------------------------------------------------ real time
    def run_realtime(self, stop_after_s: float | None = None) -> EpisodeRecord:
        cfg, sim, spec = self.cfg, self.sim, self.spec
        period = 1.0 / cfg.sensor_hz
        limit_s = sim.config.max_steps * spec.step_dt_s
        wall0 = time.monotonic()
        conns = [ep.conn for ep in self.endpoints]
        started, t_start = False, math.nan
        t_active = np.zeros(sim.n_uavs)
        ret = np.zeros(sim.n_uavs)
        traj = [sim.pos.copy()]
        times, vpos = [], []
        last = time.monotonic()
        deadline = last
        self.missed_bridge_ticks = 0
        t_done = math.inf  # runtimes get 0.5 s after the last UAV finished to see the end
        while time.monotonic() - t_done < 0.5:
            now = time.monotonic()
            self._set_now(now)
            self._drain()
            self._flush(now)
            dt = now - last
            last = now
            for ep in self.endpoints:
                ep.veh.step_physics(dt)
            times.append(now - wall0)
            vpos.append(np.stack([ep.veh.pos_ned.copy() for ep in self.endpoints]))
            if not started and (self._ready(every=False) or now - wall0 >= cfg.setup_timeout_s):
                started, t_start = True, now
                for ep in self.endpoints:
                    if ep.faults is not None:
                        ep.faults.episode_t0 = now
            if started and not sim.all_done:
                was = sim.active.copy()
                pos, heading, climb = self._vehicle_state()
                reward, event = sim.advance(pos, heading, climb, time_up=(now - t_start) >= limit_s)
                ret += reward
                t_active += was * dt
                traj.append(sim.pos.copy())
                self._on_events(event)
                if sim.all_done:
                    t_done = now
            if stop_after_s is not None and now - wall0 >= stop_after_s:
                break
            for ep in self.endpoints:
                ep.veh.publish(now)
            self._publish_clouds(time.time())  # ROS time: the system clock
            self._flush(now)
            deadline += period
            if time.monotonic() > deadline:
                self.missed_bridge_ticks += 1
                deadline = time.monotonic()
            while True:  # wait for the next tick, delivering uplink traffic as it comes
                rem = deadline - time.monotonic()
                if rem <= 0:
                    break
                mio.wait_readable(conns, min(rem, 0.01))
                self._drain()
                self._flush(time.monotonic())
        steps = np.rint(t_active / spec.step_dt_s).astype(np.int64)
        return self._result(steps, spec.step_dt_s, ret, t_start - wall0, wall0, traj, times, vpos)

    # ------------------------------------------------------------------ results
    def _result(self, ticks, dt, ret, t_start, wall0, traj, times, vpos) -> EpisodeRecord:
        sim = self.sim
        outcome = sim.outcome.copy()
        outcome[outcome == EVENT_NONE] = EVENT_TRAPPED  # stopped early: still flying = trapped
        steps = np.rint(np.asarray(ticks) * dt / sim.spec.step_dt_s).astype(np.int64)
        return EpisodeRecord(
            seed=self.seed,
            scene=str(sim.scene),
            outcome=outcome,
            start_m=sim.start.copy(),
            goal_m=sim.goal.copy(),
            path_length_m=sim.path_length_m.copy(),
            steps=steps,
            episode_return=ret,
            calc_ms=np.zeros(0),
            step_dt_s=float(sim.spec.step_dt_s),
            trajectory_m=np.stack(traj).astype(np.float32),
            obstacles=list(sim.world.obstacles),
            bounds_m=sim.world.bounds_m,
            volume_fraction=None if sim.scene == "custom" else float(sim.world.density_measured),
            hit=sim.hit.copy(),
            extra={
                "setup_s": float(t_start),
                "wall_s": time.monotonic() - wall0,
                "links": [ep.counts() for ep in self.endpoints],
                "vehicle_t_s": np.asarray(times),
                "vehicle_ned_m": np.stack(vpos),
                "episode_t0_s": float(t_start),
            },
        )

    def close_links(self) -> None:
        for ep in self.endpoints:
            ep.close()
        self.endpoints = []

    def close(self) -> None:
        self.close_links()
        for pub in self.cloud_pubs:
            pub.close()
        self.cloud_pubs = []
        self.sim.close()
