"""``mardpg bench train``: learner updates/s per algorithm and collector agent-steps/s while
learning.

Learner figures use synthetic episodes (the update cost does not depend on the data) at
two sizes: the paper's (batch 128 x 80 steps + 20 burn-in) and this build's defaults.
The collection figure runs the real collector (worker processes, pillars) concurrently
with learner updates, as in training. Prints figures; ``--json FILE`` writes them too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", default=None, help="also write the figures here")
    parser.add_argument("--algos", default="mardpg,maddpg,rdpg", help="comma-separated algorithms")
    parser.add_argument("--uavs", type=int, default=5, help="agents per world")
    parser.add_argument("--seconds", type=float, default=8.0, help="measuring time per figure, s")
    parser.add_argument("--scene", default="pillars", help="scene of the collection figure")
    parser.add_argument(
        "--density", type=float, default=0.2, help="obstacle density of the collection figure"
    )
    parser.add_argument(
        "--density-scale",
        choices=("paper", "volume"),
        default="paper",
        help="paper: the paper's density axis (docs/SIMULATOR.md); volume: occupied "
        "volume fraction",
    )
    parser.add_argument("--skip-paper-size", action="store_true", help="only the default sizes")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also print where an update's time goes, phase by phase (torch.profiler), for the "
        "first algorithm at each size",
    )


def _synthetic_replay(cfg, spec, rng):
    import numpy as np

    from mardpg_train.replay import Episode, EpisodeReplay

    hs = cfg.actor_hidden if cfg.recurrent else 0
    rp = EpisodeReplay(
        min(cfg.buffer_capacity, 40 * cfg.max_steps),
        cfg.max_steps,
        cfg.uavs,
        spec.obs_dim,
        spec.act_dim,
        hs,
    )
    n = cfg.uavs
    for _ in range(rp.n_slots):
        ln = int(rng.integers(cfg.max_steps // 4, cfg.max_steps + 1))
        hh = np.zeros((ln, n, hs), np.float32) if hs else None
        rp.add(
            Episode(
                rng.random((ln + 1, n, spec.obs_dim), dtype=np.float32),
                rng.uniform(-1, 1, (ln, n, 2)).astype(np.float32),
                rng.normal(size=(ln, n)).astype(np.float32),
                np.zeros((ln, n), bool),
                np.ones((ln, n), bool),
                hh,
                hh,
            )
        )
    return rp


def _updates_per_s(learner, replay, cfg, seconds: float) -> float:
    learner.update(replay.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng))  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 2:
        learner.update(replay.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng))
        n += 1
    return n / (time.perf_counter() - t0)


PHASES = (
    "sample",
    "update/target",
    "update/critic_forward",
    "update/critic_backward",
    "update/critic_step",
    "update/actor_forward",
    "update/actor_backward",
    "update/actor_step",
    "update/soft_update",
)


def profile_update(learner, replay, cfg, n: int = 4) -> dict:
    """Milliseconds per update inside each phase of ``Learner.update`` (its ``record_function``
    ranges, elapsed time) and of drawing the batch, over ``n`` updates after a warm-up, with
    the process's CPU milliseconds per update. On a loaded machine the elapsed times stretch;
    the shares of their sum still say where the time goes."""
    from torch.profiler import ProfilerActivity, profile, record_function

    def sample():
        with record_function("sample"):
            return replay.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng)

    learner.update(sample())
    t0 = time.process_time()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(n):
            learner.update(sample())
    total = (time.process_time() - t0) / n * 1e3
    ms = {e.key: e.cpu_time_total / 1e3 / n for e in prof.key_averages() if e.key in PHASES}
    return {"ms_per_update": total, **{k: ms.get(k, 0.0) for k in PHASES}}


def run(args: argparse.Namespace) -> int:
    import warnings

    import numpy as np
    import torch

    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_train.collect import Collector
    from mardpg_train.config import ALGOS, TrainConfig
    from mardpg_train.learner import Learner

    warnings.filterwarnings("ignore", category=UserWarning)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    for a in algos:
        if a not in ALGOS:
            raise ValueError(f"--algos: unknown algorithm {a!r}; expected {sorted(ALGOS)}")
    if args.uavs < 1 or args.seconds <= 0:
        raise ValueError("--uavs must be >= 1 and --seconds > 0")
    base = TrainConfig()
    torch.set_num_threads(base.torch_threads)
    sizes = {"default": {}}
    if not args.skip_paper_size:
        sizes = {"paper": {"batch_size": 128, "window": 80, "burn_in": 20}, **sizes}
    out: dict = {
        "torch_threads": base.torch_threads,
        "uavs": args.uavs,
        "learner": {},
        "collector": {},
    }
    rng = np.random.default_rng(0)
    for algo in algos:
        for size, kw in sizes.items():
            cfg = TrainConfig(
                algo=algo, uavs=args.uavs, sharing="full" if algo == "rdpg" else "lower", **kw
            )
            learner = Learner(cfg, DEFAULT_SPEC)
            rp = _synthetic_replay(cfg, DEFAULT_SPEC, rng)
            ups = _updates_per_s(learner, rp, cfg, args.seconds)
            key = f"{algo}/{size}"
            out["learner"][key] = {
                "updates_per_s": round(ups, 3),
                "batch": cfg.batch_size,
                "window": cfg.window,
                "burn_in": cfg.burn_in,
                "agent_steps_per_update": cfg.batch_size * (cfg.window + cfg.burn_in) * args.uavs,
            }
            print(
                f"learner {key:16s} batch {cfg.batch_size:3d} x {cfg.window}+{cfg.burn_in} steps, "
                f"{args.uavs} UAVs: {ups:7.2f} updates/s",
                flush=True,
            )
            if args.profile and algo == algos[0]:
                prof = profile_update(learner, rp, cfg)
                out["learner"][key]["profile_ms"] = prof
                tot = sum(prof[k] for k in PHASES)
                print(
                    f"  profile {key}: {prof['ms_per_update']:.0f} ms CPU per update (profiled); "
                    f"phases, elapsed ms per update and share of their sum {tot:.0f} ms:",
                    flush=True,
                )
                for k in PHASES:
                    print(f"    {k:24s} {prof[k]:8.1f} ms {100 * prof[k] / tot:5.1f} %", flush=True)

    # collection concurrent with learning, as in training (default sizes, first algo)
    algo = algos[0]
    cfg = TrainConfig(
        algo=algo,
        uavs=args.uavs,
        scene=args.scene,
        density=args.density,
        density_scale=args.density_scale,
        sharing="full" if algo == "rdpg" else "lower",
    ).validate()
    learner = Learner(cfg, DEFAULT_SPEC)
    rp = _synthetic_replay(cfg, DEFAULT_SPEC, rng)
    col = Collector(cfg, cfg.sim_config())
    try:
        for learn in (False, True):
            vec = max(1, -(-cfg.update_every // cfg.n_envs))
            steps0, upd, t0 = col.env_steps, 0, time.perf_counter()
            while time.perf_counter() - t0 < args.seconds:
                col.start(vec, cfg.noise_start, learner.actors)
                if learn:
                    for _ in range(cfg.updates_per_round):
                        learner.update(
                            rp.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng)
                        )
                        upd += 1
                col.wait()
            dt = time.perf_counter() - t0
            key = "while_learning" if learn else "alone"
            out["collector"][key] = {
                "agent_steps_per_s": round((col.env_steps - steps0) * args.uavs / dt, 1),
                "env_steps_per_s": round((col.env_steps - steps0) / dt, 1),
                "updates_per_s": round(upd / dt, 3),
                "n_envs": cfg.n_envs,
                "n_workers": cfg.n_workers,
                "algo": algo,
                "scene": args.scene,
                "density": args.density,
                "density_scale": args.density_scale,
            }
            c = out["collector"][key]
            print(
                f"collector {key:15s} {cfg.n_envs} worlds / {cfg.n_workers} worker(s), "
                f"{args.scene} "
                f"{args.density}: {c['agent_steps_per_s']:8.1f} agent-steps/s, "
                f"learner {c['updates_per_s']:.2f} updates/s",
                flush=True,
            )
    finally:
        col.close()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
