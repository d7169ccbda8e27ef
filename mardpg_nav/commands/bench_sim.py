"""``mardpg bench sim``: simulator agent-steps/s and env step time over a bare rayTestBatch."""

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
    p.add_argument("--steps", type=int, default=300, help="timed steps per condition")
    p.add_argument("--seed", type=int, default=0, help="world seed")
    p.add_argument("--json", default=None, help="write the results JSON here")


def _bench_one(scene: str, n: int, density: float, steps: int, seed: int) -> dict:
    import numpy as np

    from mardpg_core.spec import ray_directions_world
    from mardpg_sim.core import MultiUAVSim, SimConfig

    # A long time limit and UAVs that circle in place keep every agent flying: steady-state load.
    sim = MultiUAVSim(SimConfig(scene=scene, density=density, n_uavs=n, max_steps=10**9))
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
        t0 = time.perf_counter()
        sim.step(actions[t])
        env_t += time.perf_counter() - t0
        agent_steps += k
        done_steps += 1
    # bare ray test: the same number of rays from the same kind of poses, same world
    w = sim.world
    pos = sim.pos
    dirs = ray_directions_world(sim.heading, sim.spec).reshape(-1, 3)
    org = np.repeat(pos, sim.spec.n_rays, axis=0)
    s, e = org + dirs * sim.spec.uav_radius_m * 1.02, org + dirs * sim.spec.range_max_m
    reps = 100
    t0 = time.perf_counter()
    for _ in range(reps):
        w.client.rayTestBatch(s, e, numThreads=1)
    bare = (time.perf_counter() - t0) / reps
    mean_agents = agent_steps / done_steps
    step_time = env_t / done_steps
    bare_scaled = bare * mean_agents / n  # bare time for the mean number of flying UAVs
    sim.close()
    return {
        "scene": scene,
        "uavs": n,
        "density": density,
        "agent_steps_per_s": agent_steps / env_t,
        "env_step_us": step_time * 1e6,
        "bare_ray_us": bare_scaled * 1e6,
        "env_over_bare_ray_ratio": step_time / bare_scaled,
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
    results = []
    print(f"{'scene':10s} {'uavs':>4s} {'dens':>5s} {'agent-steps/s':>14s} {'step µs':>9s} "
          f"{'bare ray µs':>11s} {'env/bare':>8s}")  # fmt: skip
    for sc in scenes:
        for d in dens:
            for n in uavs:
                r = _bench_one(sc, n, d, args.steps, args.seed)
                results.append(r)
                print(f"{sc:10s} {n:4d} {d:5.2f} {r['agent_steps_per_s']:14.0f} "
                      f"{r['env_step_us']:9.0f} {r['bare_ray_us']:11.0f} "
                      f"{r['env_over_bare_ray_ratio']:8.2f}", flush=True)  # fmt: skip
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(
                {"results": results, "threads": 1, "note": "one core, numThreads=1"}, f, indent=2
            )
        print(f"wrote {args.json}")
    return 0
