"""``mardpg bench sim``: simulator agent-steps/s and env step time over a bare rayTestBatch.

``cast µs`` / ``rays/s`` time ``World.cast_rays`` on the same rays: the bare Bullet test plus
the exact torus pass (rings) and the range read-back, i.e. what a step's rays cost."""

from __future__ import annotations

import argparse
import json
import os
import time


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene", default="pillars", help="scene family (or 'all' for each of the four)"
    )
    p.add_argument("--uavs", default="1,5,10,20,50", help="comma-separated UAV counts")
    p.add_argument("--densities", default="0.1,0.3,0.5", help="comma-separated obstacle densities")
    p.add_argument(
        "--density-scale",
        choices=("paper", "volume"),
        default="paper",
        help="paper: the paper's density axis (docs/SIMULATOR.md); volume: occupied "
        "volume fraction",
    )
    p.add_argument("--steps", type=int, default=300, help="timed steps per condition")
    p.add_argument("--seed", type=int, default=0, help="world seed")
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

    from mardpg_core.spec import ray_directions_world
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
    for t in range(steps):
        if sim.all_done or sim.active.sum() < max(1, n // 2):
            sim.reset(seed + 1 + t)
        k = int(sim.active.sum())
        t0 = clock()
        sim.step(actions[t])
        env_t += clock() - t0
        agent_steps += k
        done_steps += 1
    # bare ray test: the same number of rays from the same kind of poses, same world
    w = sim.world
    pos = sim.pos
    dirs = ray_directions_world(sim.heading, sim.spec).reshape(-1, 3)
    org = np.repeat(pos, sim.spec.n_rays, axis=0)
    s, e = org + dirs * sim.spec.uav_radius_m * 1.02, org + dirs * sim.spec.range_max_m
    reps = 100
    t0 = clock()
    for _ in range(reps):
        w.client.rayTestBatch(s, e, numThreads=1)
    bare = (clock() - t0) / reps
    # World.cast_rays: everything the step's rays cost (Bullet + the exact torus pass + masks)
    owner = np.repeat(np.arange(n), sim.spec.n_rays)
    t0 = clock()
    for _ in range(reps):
        w.cast_rays(org, dirs, owner)
    cast = (clock() - t0) / reps
    mean_agents = agent_steps / done_steps
    step_time = env_t / done_steps
    bare_scaled = bare * mean_agents / n  # bare time for the mean number of flying UAVs
    sim.close()
    return {
        "scene": scene,
        "uavs": n,
        "density": density,
        "density_scale": scale,
        "volume_fraction": float(w.density_measured),
        "agent_steps_per_s": agent_steps / env_t,
        "env_step_us": step_time * 1e6,
        "bare_ray_us": bare_scaled * 1e6,
        "env_over_bare_ray_ratio": step_time / bare_scaled,
        "cast_rays_us": cast * mean_agents / n * 1e6,
        "rays_per_s": n * sim.spec.n_rays / cast,
        "rays_per_step": mean_agents * sim.spec.n_rays,
    }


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
    results = []
    print(
        f"{'scene':10s} {'uavs':>4s} {'dens':>5s} {'agent-steps/s':>14s} {'step µs':>9s} "
        f"{'bare ray µs':>11s} {'env/bare':>8s} {'cast µs':>8s} {'rays/s':>9s}"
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
                    f"{r['rays_per_s']:9.0f}",
                    flush=True,
                )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(
                {
                    "results": results,
                    "threads": 1,
                    "clock": args.clock,
                    "note": "one core, numThreads=1",
                },
                f,
                indent=2,
            )
        print(f"wrote {args.json}")
    return 0
