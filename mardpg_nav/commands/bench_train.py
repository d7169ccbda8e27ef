"""``mardpg bench train``: learner updates/s per algorithm and collector agent-steps/s, alone
and while learning, against the bare simulator's.

Learner figures use synthetic episodes (the update cost does not depend on the data) at
two sizes: the paper's (batch 128 x 80 steps + 20 burn-in) and this build's defaults.
The collection figures run the real collector (worker processes, numpy actors) alone, then
concurrently with learner updates at the training ratio (``--update-every`` env steps per
``--updates-per-round`` updates), as in training. Agent-steps count flying UAVs, as
``mardpg bench sim`` does; its figure for the same scene, density and team is measured in
this process (``bench_sim._bench_one``) and each collector figure is printed as a ratio of
it. Per round, the collector's CPU seconds (in the worker, split into actor / sim.step /
sim.reset / the rest) and the learner's (this process) say which side bounds collection
while learning. Prints figures; ``--json FILE`` writes them too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from mardpg_nav.commands import add_density_scale


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", default=None, help="also write the figures here")
    parser.add_argument("--algos", default="mardpg,maddpg,rdpg", help="comma-separated algorithms")
    parser.add_argument("--uavs", type=int, default=5, help="agents per world")
    parser.add_argument("--seconds", type=float, default=8.0, help="measuring time per figure, s")
    parser.add_argument("--scene", default="pillars", help="scene of the collection figure")
    parser.add_argument(
        "--density", type=float, default=0.2, help="obstacle density of the collection figure"
    )
    add_density_scale(parser)
    parser.add_argument("--skip-paper-size", action="store_true", help="only the default sizes")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also print where an update's time goes, phase by phase (torch.profiler), for the "
        "first algorithm at each size",
    )
    parser.add_argument(
        "--update-every",
        type=int,
        default=None,
        help="env steps per round of the collection figures (default: the training default)",
    )
    parser.add_argument(
        "--updates-per-round",
        type=int,
        default=None,
        help="learner updates per round while learning (default: the training default)",
    )
    parser.add_argument(
        "--sim-steps", type=int, default=300, help="timed steps of the bare-simulator figure"
    )
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=None,
        help="torch intra-op threads of this process: the learner figures and the torch actor "
        "step (collector workers keep one; default: the training default, 1)",
    )
    parser.add_argument(
        "--malloc",
        choices=("retain", "glibc"),
        default="retain",
        help="the allocator of this process, where the learner figures are made: retain keeps "
        "freed heap memory, as training does (mardpg_train.malloc); glibc, the C library's "
        "defaults, measures what that saves (collector workers always retain)",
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


def _updates_per_s(learner, replay, cfg, seconds: float) -> dict:
    """Updates/s, with the minor page faults and the kernel CPU ms of each (this process)."""
    import resource

    learner.update(replay.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng))  # warm-up
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 2:
        learner.update(replay.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng))
        n += 1
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "updates_per_s": round(n / dt, 3),
        "page_faults_per_update": round((r1.ru_minflt - r0.ru_minflt) / n),
        "kernel_ms_per_update": round((r1.ru_stime - r0.ru_stime) / n * 1e3, 1),
    }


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
    from mardpg_train.config import ALGOS, TrainConfig
    from mardpg_train.learner import Learner

    warnings.filterwarnings("ignore", category=UserWarning)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    for a in algos:
        if a not in ALGOS:
            raise ValueError(f"--algos: unknown algorithm {a!r}; expected {sorted(ALGOS)}")
    if args.uavs < 1 or args.seconds <= 0:
        raise ValueError("--uavs must be >= 1 and --seconds > 0")
    for name in ("update_every", "updates_per_round", "sim_steps", "torch_threads"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    base = TrainConfig()
    threads = args.torch_threads or base.torch_threads
    torch.set_num_threads(threads)
    if args.malloc == "retain":
        from mardpg_train.malloc import retain_freed_memory

        retain_freed_memory()
    sizes = {"default": {}}
    if not args.skip_paper_size:
        sizes = {"paper": {"batch_size": 128, "window": 80, "burn_in": 20}, **sizes}
    out: dict = {
        "torch_threads": threads,
        "malloc": args.malloc,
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
            fig = _updates_per_s(learner, rp, cfg, args.seconds)
            ups = fig["updates_per_s"]
            key = f"{algo}/{size}"
            out["learner"][key] = {
                **fig,
                "batch": cfg.batch_size,
                "window": cfg.window,
                "burn_in": cfg.burn_in,
                "agent_steps_per_update": cfg.batch_size * (cfg.window + cfg.burn_in) * args.uavs,
            }
            print(
                f"learner {key:16s} batch {cfg.batch_size:3d} x {cfg.window}+{cfg.burn_in} steps, "
                f"{args.uavs} UAVs, {threads} torch thread(s): {ups:7.2f} updates/s, "
                f"{fig['page_faults_per_update']} page faults and "
                f"{fig['kernel_ms_per_update']:.0f} ms kernel CPU per update",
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

    # the collector's actor step, numpy (the default) against torch inference_mode
    out["actor_step"] = _actor_step(args, algos[0])
    # collection alone and concurrent with learning, as in training (default sizes, first algo)
    out["collector"] = _collection(args, algos[0], rng)
    out["sim"] = out["collector"].pop("sim")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


def _actor_step(args: argparse.Namespace, algo: str, steps: int = 300) -> dict:
    """CPU µs of one collector actor step (every world's UAVs), numpy against torch."""
    import numpy as np
    import torch
    from threadpoolctl import threadpool_limits

    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_train.config import TrainConfig
    from mardpg_train.networks import ActorGroup
    from mardpg_train.np_actor import NumpyActorGroup

    cfg = TrainConfig(algo=algo, uavs=args.uavs, sharing="full" if algo == "rdpg" else "lower")
    net = (DEFAULT_SPEC, cfg.uavs, cfg.sharing, cfg.actor_hidden, cfg.recurrent)
    net += (cfg.conv_channels, cfg.enc_dim)
    group = ActorGroup(*net).requires_grad_(False)
    fast = NumpyActorGroup(*net)
    fast.load_state_dict(group.state_dict())
    rng = np.random.default_rng(0)
    obs = rng.random((cfg.n_envs, cfg.uavs, DEFAULT_SPEC.obs_dim), dtype=np.float32)
    h = np.zeros((cfg.n_envs, cfg.uavs, cfg.actor_hidden), np.float32)

    def torch_step():
        with torch.inference_mode():
            st = (torch.from_numpy(h), torch.from_numpy(h)) if cfg.recurrent else None
            group.step(torch.from_numpy(obs), st)

    res = {}
    with threadpool_limits(1, user_api="blas"):  # as in the collector
        for name, fn in (("numpy", lambda: fast.step(obs, h, h)), ("torch", torch_step)):
            fn()
            t0 = time.process_time()
            for _ in range(steps):
                fn()
            res[f"{name}_us"] = round((time.process_time() - t0) / steps * 1e6, 1)
    print(
        f"collector actor step ({algo}, {cfg.n_envs} worlds x {cfg.uavs} UAVs), CPU: numpy "
        f"{res['numpy_us']:.0f} µs, torch inference_mode {res['torch_us']:.0f} µs",
        flush=True,
    )
    return res


def _collector_backends(cfg, actors, vec: int, rounds: int = 4, per: int = 5) -> dict:
    """The whole collector's CPU per flying agent-step with each actor backend, in this
    process, rounds interleaved so that both see the same load."""
    from mardpg_train.collect import ACTOR_BACKENDS, CollectorCore

    state = {k: v.detach().cpu().numpy().copy() for k, v in actors.state_dict().items()}
    envs = list(range(cfg.n_envs))
    cores = {
        b: CollectorCore(cfg.to_dict(), cfg.sim_config(), envs, cfg.n_envs, 0, b)
        for b in ACTOR_BACKENDS
    }
    try:
        for c in cores.values():
            c.collect(vec, cfg.noise_start, state)  # warm-up
        c0 = {b: c.counters() for b, c in cores.items()}
        for _ in range(rounds):
            for c in cores.values():
                for _ in range(per):
                    c.collect(vec, cfg.noise_start, state)
        res = {}
        for b, c in cores.items():
            c1 = c.counters()
            res[b] = round(
                (c1["agent_steps"] - c0[b]["agent_steps"]) / (c1["collect_s"] - c0[b]["collect_s"]),
                1,
            )
    finally:
        for c in cores.values():
            c.close()
    print(
        f"collector agent-steps per CPU-s, in this process: numpy actor {res['numpy']:.0f}, "
        f"torch actor {res['torch']:.0f}",
        flush=True,
    )
    return {f"{b}_agent_steps_per_cpu_s": v for b, v in res.items()}


def _collection(args: argparse.Namespace, algo: str, rng) -> dict:
    """The collector's figures, alone and while learning, with the bare simulator's beside them."""
    from mardpg_core.spec import DEFAULT_SPEC
    from mardpg_train.collect import Collector
    from mardpg_train.config import TrainConfig
    from mardpg_train.learner import Learner

    from .bench_sim import _bench_one

    kw = {}
    if args.update_every is not None:
        kw["update_every"] = args.update_every
    if args.updates_per_round is not None:
        kw["updates_per_round"] = args.updates_per_round
    cfg = TrainConfig(
        algo=algo,
        uavs=args.uavs,
        scene=args.scene,
        density=args.density,
        density_scale=args.density_scale,
        sharing="full" if algo == "rdpg" else "lower",
        **kw,
    ).validate()
    # the bare simulator, same scene / density / team, in this process (`mardpg bench sim`)
    sim = {
        clk: _bench_one(
            args.scene, args.uavs, args.density, args.sim_steps, 0, fn, args.density_scale
        )["agent_steps_per_s"]
        for clk, fn in (("wall", time.perf_counter), ("cpu", time.process_time))
    }
    print(
        f"bare simulator  {args.scene} {args.density} ({args.density_scale}), {args.uavs} UAVs: "
        f"{sim['wall']:8.1f} agent-steps/s, {sim['cpu']:8.1f} per CPU-s (mardpg bench sim)",
        flush=True,
    )
    res: dict = {"sim": {"agent_steps_per_s": round(sim["wall"], 1)}}
    res["sim"]["agent_steps_per_cpu_s"] = round(sim["cpu"], 1)
    learner = Learner(cfg, DEFAULT_SPEC)
    vec = max(1, -(-cfg.update_every // cfg.n_envs))
    res["backends"] = _collector_backends(cfg, learner.actors, vec)
    rp = _synthetic_replay(cfg, DEFAULT_SPEC, rng)
    col = Collector(cfg, cfg.sim_config())
    try:
        col.start(vec, cfg.noise_start, learner.actors)  # warm-up: worker start, first worlds
        col.wait()
        for learn in (False, True):
            c0, upd, rounds = col.counters(), 0, 0
            learn_cpu = wait_s = 0.0
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < args.seconds:
                col.start(vec, cfg.noise_start, learner.actors)
                if learn:
                    p0 = time.process_time()
                    for _ in range(cfg.updates_per_round):
                        learner.update(
                            rp.sample(cfg.batch_size, cfg.window, cfg.burn_in, learner.rng)
                        )
                        upd += 1
                    learn_cpu += time.process_time() - p0
                w0 = time.perf_counter()
                col.wait()
                wait_s += time.perf_counter() - w0
                rounds += 1
            dt = time.perf_counter() - t0
            c1 = col.counters()
            d = {k: c1[k] - c0[k] for k in c1}
            steps = d["agent_steps"]
            key = "while_learning" if learn else "alone"
            other = d["collect_s"] - d["actor_s"] - d["step_s"] - d["reset_s"]
            r = {
                "agent_steps_per_s": round(steps / dt, 1),
                "ratio_to_sim": round(steps / dt / sim["wall"], 3),
                "agent_steps_per_collector_cpu_s": round(steps / d["collect_s"], 1),
                "ratio_to_sim_cpu": round(steps / d["collect_s"] / sim["cpu"], 3),
                "env_steps_per_s": round(d["env_steps"] / dt, 1),
                "episodes": d["episodes"],
                "mean_episode_env_steps": round(d["env_steps"] / max(1, d["episodes"]), 1),
                "updates_per_s": round(upd / dt, 3),
                "rounds": rounds,
                "collector_cpu_s_per_round": round(d["collect_s"] / rounds, 4),
                "collector_cpu_split": {
                    "actor": round(d["actor_s"] / d["collect_s"], 3),
                    "sim_step": round(d["step_s"] / d["collect_s"], 3),
                    "sim_reset": round(d["reset_s"] / d["collect_s"], 3),
                    "rest": round(other / d["collect_s"], 3),
                },
                "learner_cpu_s_per_round": round(learn_cpu / rounds, 4),
                "learner_wait_s_per_round": round(wait_s / rounds, 4),
                "update_every": cfg.update_every,
                "updates_per_round": cfg.updates_per_round if learn else 0,
                "n_envs": cfg.n_envs,
                "n_workers": cfg.n_workers,
                "algo": algo,
                "scene": args.scene,
                "density": args.density,
                "density_scale": args.density_scale,
            }
            res[key] = r
            sp = r["collector_cpu_split"]
            print(
                f"collector {key:15s} {cfg.n_envs} worlds / {cfg.n_workers} worker(s): "
                f"{r['agent_steps_per_s']:8.1f} agent-steps/s = {r['ratio_to_sim']:.0%} of the "
                f"bare simulator; per collector CPU-s {r['agent_steps_per_collector_cpu_s']:.0f} "
                f"= {r['ratio_to_sim_cpu']:.0%} (actor {sp['actor']:.0%}, sim.step "
                f"{sp['sim_step']:.0%}, sim.reset {sp['sim_reset']:.0%}, rest {sp['rest']:.0%}); "
                f"{r['episodes']} episodes of {r['mean_episode_env_steps']:.0f} steps",
                flush=True,
            )
            if learn:
                bound = (
                    "the learner (the collector waits for the round's updates)"
                    if r["learner_cpu_s_per_round"] > r["collector_cpu_s_per_round"]
                    else "the collector"
                )
                print(
                    f"  round of {vec * cfg.n_envs} env steps + {cfg.updates_per_round} "
                    f"update(s): collector {r['collector_cpu_s_per_round']:.3f} CPU-s, learner "
                    f"{r['learner_cpu_s_per_round']:.3f} CPU-s, learner waited "
                    f"{r['learner_wait_s_per_round']:.3f} s; {r['updates_per_s']:.2f} updates/s; "
                    f"bounded by {bound}",
                    flush=True,
                )
    finally:
        col.close()
    return res
