"""``mardpg bench sim``: simulator agent-steps/s and env step time over a bare rayTestBatch.

Every timed step is replayed afterwards in its own world (its UAV bodies put back): ``bare ray
µs`` is one ``rayTestBatch`` of exactly that step's rays, ``cast µs`` / ``rays/s`` one
``World.cast_groups`` of them, the call the step makes (Bullet for the rays that may meet a
Bullet body, the exact torus pass in rings worlds, the read-back). ``Bullet %`` is the share of
the step's rays that went to Bullet."""

from __future__ import annotations

import argparse
import json
import os
import time

from mardpg_nav.commands import add_density_scale


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene", default="pillars", help="scene family (or 'all' for each of the four)"
    )
    p.add_argument("--uavs", default="1,5,10,20,50", help="comma-separated UAV counts")
    p.add_argument("--densities", default="0.1,0.3,0.5", help="comma-separated obstacle densities")
    add_density_scale(p)
    p.add_argument("--steps", type=int, default=300, help="timed steps per condition")
    p.add_argument("--seed", type=int, default=0, help="world seed")
    p.add_argument(
        "--resets",
        type=int,
        default=0,
        help="also time this many MultiUAVSim.reset calls per condition (one sim, seeds "
        "seed+1, seed+2, ...)",
    )
    p.add_argument("--json", default=None, help="write the results JSON here")
    p.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall: time.perf_counter; cpu: this process's CPU time (steadier on a shared machine)",
    )


def _bench_one(
    scene: str,
    n: int,
    density: float,
    steps: int,
    seed: int,
    clock=time.perf_counter,
    scale: str = "paper",
) -> dict:
    import numpy as np

    from mardpg_sim.core import MultiUAVSim, SimConfig

    # A long time limit and UAVs that circle in place keep every agent flying: steady-state load.
    sim = MultiUAVSim(
        SimConfig(scene=scene, density=density, density_scale=scale, uavs=n, max_steps=10**9)
    )
    sim.reset(seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, size=(steps, n, 2))
    env_t = 0.0
    agent_steps = 0
    done_steps = 0
    to_bullet = 0
    bare_t = cast_t = 0.0
    record: list = []  # this world's steps: (UAV positions, flying mask, flying indices)
    for t in range(steps):
        if sim.all_done or sim.active.sum() < max(1, n // 2):
            bare_t, cast_t = _replay(sim, record, clock, bare_t, cast_t)
            sim.reset(seed + 1 + t)
        was = sim.active.copy()
        flying = np.flatnonzero(was)
        t0 = clock()
        sim.step(actions[t])
        env_t += clock() - t0
        agent_steps += flying.size
        done_steps += 1
        record.append((sim.pos.copy(), was, flying, sim.ray_dirs[flying]))
        # the rays this step sent to Bullet (outside the timed call)
        to_bullet += _bullet_rays(sim, flying)
    bare_t, cast_t = _replay(sim, record, clock, bare_t, cast_t)
    w = sim.world
    step_time = env_t / done_steps
    bare = bare_t / done_steps
    cast = cast_t / done_steps
    sim.close()
    return {
        "scene": scene,
        "uavs": n,
        "density": density,
        "density_scale": scale,
        "volume_fraction": float(w.density_measured),
        "agent_steps_per_s": agent_steps / env_t,
        "env_step_us": step_time * 1e6,
        "bare_ray_us": bare * 1e6,
        "env_over_bare_ray_ratio": step_time / bare,
        "cast_rays_us": cast * 1e6,
        "rays_per_s": agent_steps * sim.spec.n_rays / cast_t,
        "rays_per_step": agent_steps / done_steps * sim.spec.n_rays,
        "bullet_ray_share": to_bullet / (agent_steps * sim.spec.n_rays),
        "other_us": (step_time - cast) * 1e6,
    }


def _bullet_rays(sim, flying) -> int:
    """How many of the step's rays (the flying UAVs', from where they are now) went to Bullet."""
    pos = sim.pos[flying]
    start, end = sim.world.ray_segments(pos, sim.ray_dirs[flying])
    return sim.world.bullet_rays(pos, flying, start, end)[1]


REPLAYS = 3
"""Each step's rays are cast this many times in the replay (the mean is kept)."""


def _bench_reset(
    scene: str, n: int, density: float, resets: int, seed: int, clock, scale: str
) -> dict:
    """Mean time of ``resets`` resets of one sim (a world built, its first observation), after
    one untimed reset: a collector's episode boundary."""
    from mardpg_sim.core import MultiUAVSim, SimConfig

    sim = MultiUAVSim(SimConfig(scene=scene, density=density, density_scale=scale, uavs=n))
    sim.reset(seed)
    t = 0.0
    for k in range(1, resets + 1):
        t0 = clock()
        sim.reset(seed + k)
        t += clock() - t0
    sim.close()
    return {
        "scene": scene,
        "uavs": n,
        "density": density,
        "resets": resets,
        "reset_us": 1e6 * t / resets,
    }


def _replay(sim, record: list, clock, bare_t: float, cast_t: float) -> tuple[float, float]:
    """Replay the recorded steps of the current world: each step's bodies put back, then one
    bare rayTestBatch of that step's rays and one World.cast_groups of them (mean of
    REPLAYS), added to the running totals. Empties ``record``."""
    from mardpg_sim.world import RAY_START_RADII

    w = sim.world
    r0 = sim.spec.uav_radius_m * RAY_START_RADII
    rmax = sim.spec.range_max_m
    for pos, was, flying, dirs in record:
        w.set_uav_positions(pos, was)
        p = pos[flying]
        start = (p[:, None, :] + dirs * r0).reshape(-1, 3)
        end = (p[:, None, :] + dirs * rmax).reshape(-1, 3)
        t0 = clock()
        for _ in range(REPLAYS):
            w.client.rayTestBatch(start, end, numThreads=1)
        t1 = clock()
        for _ in range(REPLAYS):
            w.cast_groups(p, dirs, flying)
        t2 = clock()
        bare_t += (t1 - t0) / REPLAYS
        cast_t += (t2 - t1) / REPLAYS
    record.clear()
    return bare_t, cast_t


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from mardpg_sim import SCENES

    scenes = list(SCENES) if args.scene == "all" else [args.scene]
    try:
        uavs = [int(x) for x in args.uavs.split(",")]
        dens = [float(x) for x in args.densities.split(",")]
    except ValueError:
        raise ValueError("--uavs and --densities must be comma-separated numbers") from None
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    from mardpg_sim.density import check_density

    for d in dens:
        check_density(d, args.density_scale, "--densities")
    if args.resets < 0:
        raise ValueError(f"--resets must be >= 0, got {args.resets}")
    results = []
    print(
        f"{args.clock} clock, one thread, {args.steps} steps per row, density on the "
        f"{args.density_scale} scale. step µs: MultiUAVSim.step; bare ray µs: one "
        "rayTestBatch of the step's rays; env/bare: their ratio; cast µs, rays/s: "
        "World.cast_groups (the step's ray cast); both replayed on each step's own rays; "
        "other µs: step - cast; Bullet %: share of the step's rays sent to Bullet"
    )
    print(
        f"{'scene':10s} {'uavs':>4s} {'dens':>5s} {'agent-steps/s':>14s} {'step µs':>9s} "
        f"{'bare ray µs':>11s} {'env/bare':>8s} {'cast µs':>8s} {'rays/s':>9s} "
        f"{'other µs':>8s} {'Bullet %':>8s}"
    )
    for sc in scenes:
        for d in dens:
            for n in uavs:
                r = _bench_one(sc, n, d, args.steps, args.seed, clock, args.density_scale)
                results.append(r)
                print(
                    f"{sc:10s} {n:4d} {d:5.2f} {r['agent_steps_per_s']:14.0f} "
                    f"{r['env_step_us']:9.0f} {r['bare_ray_us']:11.0f} "
                    f"{r['env_over_bare_ray_ratio']:8.2f} {r['cast_rays_us']:8.0f} "
                    f"{r['rays_per_s']:9.0f} {r['other_us']:8.0f} "
                    f"{100 * r['bullet_ray_share']:8.0f}",
                    flush=True,
                )
    resets = []
    for sc in scenes if args.resets else ():
        for d in dens:
            for n in uavs:
                r = _bench_reset(sc, n, d, args.resets, args.seed, clock, args.density_scale)
                resets.append(r)
                print(
                    f"reset {sc:10s} {n:4d} {d:5.2f} {r['reset_us']:9.0f} µs per MultiUAVSim.reset "
                    f"({args.resets} seeds, one sim)",
                    flush=True,
                )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(
                {
                    "results": results,
                    "resets": resets,
                    "threads": 1,
                    "clock": args.clock,
                    "note": "one core, numThreads=1",
                },
                f,
                indent=2,
            )
        print(f"wrote {args.json}")
    return 0
