"""Evaluation harness: every policy on the same seeded worlds, the paper's metrics (VI.C).

A *policy* is anything with the :class:`mardpg_sim.policy.Policy` protocol. Sweeps across
processes (or Ray) take *policy factories* instead: picklable zero-argument callables that
build the policy inside the worker (e.g. ``functools.partial(make_policy, "onnx", path)``),
so no live onnxruntime/torch session ever crosses a process boundary. This module imports
nothing from ``mardpg_train``, ``deploy`` or ``hil``: the CLI wires concrete policies in.

Seed scheme (see docs/EVALUATION.md): episode ``k`` of an evaluation with base seed ``S``
uses world seed ``EVAL_SEED_BASE + S * EVAL_SEED_STRIDE + k`` = ``10**6 + S*10**4 + k``.
Training must draw its world seeds below ``EVAL_SEED_BASE`` (held-out evaluation worlds).
Every condition of a sweep uses the same seed list, and so does every policy.

Timing: ``calc_time_ms`` times only ``policy.act`` (``time.perf_counter``); a call that
decides for ``k`` flying UAVs at once counts ``call_time / k`` for each of the ``k`` decisions.
It is the only metric that is not a function of the seeds.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .metrics import (
    METRIC_KEYS,
    EpisodeRecord,
    compute_metrics,
    condition_result,
    paired_difference,
)

EVAL_SEED_BASE = 10**6
EVAL_SEED_STRIDE = 10**4

PolicyFactory = Callable[[], object]


def eval_seeds(base_seed: int, episodes: int) -> list[int]:
    """World seeds of an evaluation: ``10**6 + base_seed * 10**4 + k`` for k < episodes."""
    if not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"--episodes must be an integer >= 1, got {episodes!r}")
    if episodes > EVAL_SEED_STRIDE:
        raise ValueError(f"--episodes must be <= {EVAL_SEED_STRIDE} per base seed, got {episodes}")
    if not isinstance(base_seed, (int, np.integer)) or base_seed < 0:
        raise ValueError(f"--seed must be an integer >= 0, got {base_seed!r}")
    first = EVAL_SEED_BASE + int(base_seed) * EVAL_SEED_STRIDE
    return list(range(first, first + int(episodes)))


@dataclass(frozen=True)
class Condition:
    """One cell of a results table: the world family and team, without the policy."""

    scene: str = "pillars"
    density: float = 0.2
    uavs: int = 5
    range_sigma: float = 0.0
    """Rangefinder noise σ, m (``SimConfig.range_sigma``)."""
    max_steps: int = 400
    density_scale: str = "paper"
    """paper | volume: the scale of ``density`` (:mod:`mardpg_sim.density`)."""
    response: str = "none"
    """Vehicle response of the simulator (``SimConfig.response``; none = equation (1))."""

    def sim_config(self, spec=None, **overrides):
        from .core import SimConfig

        kw = dict(
            scene=self.scene,
            density=float(self.density),
            uavs=int(self.uavs),
            range_sigma=float(self.range_sigma),
            max_steps=int(self.max_steps),
            density_scale=self.density_scale,
            response=self.response,
        )
        if spec is not None:
            kw["spec"] = spec
        kw.update(overrides)
        return SimConfig(**kw)

    def as_dict(self, policy: str) -> dict:
        d = {
            "policy": policy,
            "scene": self.scene,
            "density": float(self.density),
            "uavs": int(self.uavs),
            "range_sigma": float(self.range_sigma),
            "density_scale": self.density_scale,
        }
        if self.response != "none":
            d["response"] = self.response
        return d

    @classmethod
    def from_sim_config(cls, config) -> Condition:
        return cls(
            scene=config.scene,
            density=float(config.density),
            uavs=int(config.uavs),
            range_sigma=float(config.range_sigma),
            max_steps=int(config.max_steps),
            density_scale=config.density_scale,
            response=getattr(config, "response", "none"),
        )


def check_policy_spec(policy, spec) -> None:
    """Raise ValueError when a policy carries a spec that differs from the env's."""
    pspec = getattr(policy, "spec", None)
    if pspec is None or spec is None or pspec == spec:
        return
    ph = pspec.hash() if hasattr(pspec, "hash") else "?"
    raise ValueError(
        f"policy {getattr(policy, 'name', policy)!r} was built for spec {ph}, "
        f"the environment uses spec {spec.hash()}: observation/action layouts differ"
    )


def run_episode(sim, policy, seed: int, keep_trajectory: bool = False) -> EpisodeRecord:
    """Fly one episode of ``sim`` from world ``seed`` with ``policy`` until every UAV finished."""
    obs = sim.reset(int(seed))
    policy.reset(sim)
    n = sim.n_uavs
    steps = np.zeros(n, dtype=np.int64)
    ret = np.zeros(n)
    calc: list[np.ndarray] = []
    traj = [sim.pos.copy()] if keep_trajectory else None
    perf = time.perf_counter
    while not sim.all_done:
        active = sim.active.copy()
        k = int(active.sum())
        t0 = perf()
        action = policy.act(obs, sim)
        dt_ms = (perf() - t0) * 1e3
        calc.append(np.full(k, dt_ms / k))
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (n, 2):
            raise ValueError(
                f"policy {getattr(policy, 'name', policy)!r} returned actions of shape "
                f"{action.shape}, "
                f"expected ({n}, 2)"
            )
        action = np.where(active[:, None], action, 0.0)
        obs, reward, _event, _done = sim.step(action)
        ret += reward
        steps += active
        if keep_trajectory:
            traj.append(sim.pos.copy())
    rec = EpisodeRecord(
        seed=int(seed),
        scene=str(sim.scene),
        outcome=sim.outcome.copy(),
        start_m=sim.start.copy(),
        goal_m=sim.goal.copy(),
        path_length_m=sim.path_length_m.copy(),
        steps=steps,
        episode_return=ret,
        calc_ms=np.concatenate(calc) if calc else np.zeros(0),
        step_dt_s=float(sim.spec.step_dt_s),
        volume_fraction=None if sim.scene == "custom" else float(sim.world.density_measured),
        hit=sim.hit.copy(),
    )
    if keep_trajectory:
        rec.trajectory_m = np.stack(traj).astype(np.float32)
        rec.obstacles = list(sim.world.obstacles)
        rec.bounds_m = tuple(tuple(float(v) for v in b) for b in sim.world.bounds_m)
    return rec


def evaluate_records(
    policy, config, seeds: Sequence[int], keep_trajectories: bool = False
) -> list[EpisodeRecord]:
    """One episode per seed, in order, in this process; returns the per-episode records."""
    from .core import MultiUAVSim

    check_policy_spec(policy, config.spec)
    sim = MultiUAVSim(config)
    try:
        return [run_episode(sim, policy, s, keep_trajectories) for s in seeds]
    finally:
        sim.close()


def evaluate(policy, config, seeds: Sequence[int]) -> dict:
    """One condition's metrics in the JSON shape of ``conditions[i]`` (policy, scene, ...,
    calc_time_ms).

    ``seeds``: world seeds, e.g. :func:`eval_seeds`. For the per-episode records (trajectories
    for plots) use :func:`evaluate_records`.
    """
    seeds = list(seeds)
    if not seeds:
        raise ValueError("evaluate needs at least one seed")
    records = evaluate_records(policy, config, seeds)
    cond = Condition.from_sim_config(config).as_dict(getattr(policy, "name", type(policy).__name__))
    return condition_result(cond, records)


# -- sweeps -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Task:
    policy_name: str
    factory: PolicyFactory
    condition: Condition
    seeds: tuple[int, ...]
    index: int  # (policy, condition) cell


def _run_task(task: _Task) -> tuple[int, list[EpisodeRecord]]:
    """Worker entry point: build the policy and the sim here, fly the task's episodes."""
    policy = task.factory()
    config = task.condition.sim_config(spec=getattr(policy, "spec", None))
    records = evaluate_records(policy, config, task.seeds)
    return task.index, [r.light() for r in records]


def _chunks(seeds: Sequence[int], size: int) -> list[tuple[int, ...]]:
    return [tuple(seeds[i : i + size]) for i in range(0, len(seeds), size)]


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def run_sweep(
    policies: dict[str, PolicyFactory],
    conditions: Sequence[Condition],
    seeds: Sequence[int],
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    chunk_episodes: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    all_pairs: bool = False,
) -> dict:
    """Evaluate every policy on every condition with the same ``seeds``.

    Returns ``{"conditions": [...], "overall": {name: metrics}}`` whatever the number of
    policies: ``conditions`` holds one entry per (condition, policy) in condition-major order and
    ``overall`` pools all of a policy's episodes (a metrics dict with ``"policy"``), keyed by the
    policy's name in the order of ``policies``. Every policy after the first gets ``"vs"``, its
    paired difference against the first; with ``all_pairs`` and three or more policies,
    ``"pairs"`` lists every pair (later minus earlier, all conditions pooled). Work is split
    into (policy, condition, seed chunk) tasks and run in ``workers`` local processes
    (``workers=1``: in this process), or as Ray tasks when ``ray_address`` is given
    (``"local"`` starts a local Ray instance). Results do not depend on how the work was split
    or where it ran (except ``calc_time_ms``).
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("a sweep needs at least one seed (episodes >= 1)")
    if not policies:
        raise ValueError("a sweep needs at least one policy")
    conditions = list(conditions)
    cells = [(c, name) for c in conditions for name in policies]
    workers = default_workers() if workers is None else max(1, int(workers))
    if chunk_episodes is None:
        # enough tasks to keep every worker busy, few enough that per-task start-up stays small
        par = workers if ray_address is None else max(workers, 4)
        chunk_episodes = max(1, math.ceil(len(seeds) * len(cells) / (4 * par)))
        chunk_episodes = min(chunk_episodes, len(seeds))
    tasks = [
        _Task(name, policies[name], c, ch, i)
        for i, (c, name) in enumerate(cells)
        for ch in _chunks(seeds, chunk_episodes)
    ]
    results: dict[int, list[tuple[int, list[EpisodeRecord]]]] = {i: [] for i in range(len(cells))}

    def collect(pos: int, out: tuple[int, list[EpisodeRecord]]) -> None:
        results[out[0]].append((pos, out[1]))
        if progress is not None:
            progress(sum(len(v) for v in results.values()), len(tasks))

    if ray_address is not None:
        _run_ray(tasks, ray_address, collect)
    elif workers == 1 or len(tasks) == 1:
        for pos, t in enumerate(tasks):
            collect(pos, _run_task(t))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: each worker starts clean (no inherited PyBullet client or onnxruntime threads)
        with ProcessPoolExecutor(
            max_workers=min(workers, len(tasks)), mp_context=mp.get_context("spawn")
        ) as ex:
            futs = {ex.submit(_run_task, t): pos for pos, t in enumerate(tasks)}
            for f in as_completed(futs):
                collect(futs[f], f.result())

    per_cell: list[list[EpisodeRecord]] = []
    for i in range(len(cells)):
        recs = [r for _pos, rs in sorted(results[i], key=lambda x: x[0]) for r in rs]
        per_cell.append(recs)
    out_conditions = [
        condition_result(c.as_dict(name), per_cell[i]) for i, (c, name) in enumerate(cells)
    ]
    overall = {}
    names = list(policies)
    for name in names:
        pooled = [r for i, (_c, nm) in enumerate(cells) if nm == name for r in per_cell[i]]
        overall[name] = {"policy": name, **compute_metrics(pooled)}
    if len(names) > 1:  # every other policy against the first, on the same worlds
        ref_name = names[0]
        for i, (c, name) in enumerate(cells):
            if name != ref_name:
                ref_i = cells.index((c, ref_name))
                out_conditions[i]["vs"] = {
                    "policy": ref_name,
                    **paired_difference(per_cell[ref_i], per_cell[i]),
                }
        pooled = {name: _pooled(cells, per_cell, name) for name in names}
        for name in names[1:]:
            overall[name]["vs"] = {
                "policy": ref_name,
                **paired_difference(pooled[ref_name], pooled[name]),
            }
    report = {"conditions": out_conditions, "overall": overall}
    if all_pairs and len(names) > 2:  # an ordering: every pair, all conditions pooled
        report["pairs"] = [
            {"policy": b, "minus": a, **paired_difference(pooled[a], pooled[b])}
            for k, a in enumerate(names)
            for b in names[k + 1 :]
        ]
    return report


def _pooled(cells: list, per_cell: list[list[EpisodeRecord]], name: str) -> list[EpisodeRecord]:
    """Every episode ``name`` flew, pooled condition by condition: a scene/seed key repeats
    across densities, noise and teams, so each record's scene is tagged with its condition."""
    out = []
    for i, (c, nm) in enumerate(cells):
        if nm == name:
            tag = f"{c.density:g}/{c.range_sigma:g}/{c.uavs}/"
            out += [_tagged(r, tag) for r in per_cell[i]]
    return out


def _tagged(rec: EpisodeRecord, tag: str) -> EpisodeRecord:
    """A light copy of ``rec`` whose scene carries ``tag`` (keeps pooled conditions apart)."""
    return dataclasses.replace(rec.light(), scene=tag + rec.scene)


def _run_ray(tasks: list[_Task], address: str, collect) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs Ray: pip install 'mardpg-nav[distributed]'") from None
    started = False
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=default_workers(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_run_task)
        refs = {remote.remote(t): pos for pos, t in enumerate(tasks)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                collect(refs[ref], ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def sweep_meta(**kw) -> dict:
    """Provenance block written next to the results: code version, seed scheme, arguments."""
    import platform
    import subprocess

    try:
        rev = (
            subprocess.run(
                ["git", "describe", "--always", "--dirty"],
                capture_output=True,
                text=True,
                cwd=os.path.dirname(__file__),
                timeout=5,
            ).stdout.strip()
            or None
        )
    except Exception:
        rev = None
    meta = {
        "code_version": rev,
        "seed_scheme": f"world seed = {EVAL_SEED_BASE} + seed * {EVAL_SEED_STRIDE} + episode index",
        "calc_time": "policy call only, divided by the number of flying UAVs it decided for",
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
    }
    meta.update(kw)
    return meta


__all__ = [
    "Condition",
    "EVAL_SEED_BASE",
    "EVAL_SEED_STRIDE",
    "METRIC_KEYS",
    "EpisodeRecord",
    "check_policy_spec",
    "eval_seeds",
    "evaluate",
    "evaluate_records",
    "run_episode",
    "run_sweep",
    "sweep_meta",
]
