"""Paper metrics (Section VI.C) from per-episode records. Pure numpy, no pybullet.

Every rate is *per agent*: an episode with ``n`` UAVs contributes ``n`` outcomes, and
each agent ends in exactly one of arrived / collided / trapped (the time limit turns
UAVs still flying into "trapped"), so ``success + collision + trapped = 1``.

=================== =========================================================================
key                 definition
=================== =========================================================================
success_rate        agents that arrived / all agents
collision_rate      agents that hit an obstacle, the floor/ceiling or another UAV / all agents
uav_collision_rate  agents whose collision was with another UAV / all agents (part of
                    collision_rate; ``None`` when a record does not say what its UAVs hit)
trapped_rate        agents that neither arrived nor collided by the time limit / all agents
path_efficiency     Σ‖goal − start‖ / Σ flown path length, over *all* agents (paper VI.C e)
mean_reward         mean over agents of the episode return (sum of that agent's step rewards)
flight_distance_m   mean flown path length of the agents that arrived, m (``None`` if none)
flight_time_s       mean flight time (steps × dt) of the agents that arrived, s (``None`` if none)
calc_time_ms        median and p99 of one UAV's decision time (the policy call only; a batched
                    call over ``k`` active UAVs counts ``call_time / k`` for each of them), ms
volume_fraction     mean measured occupied volume fraction of the episodes' worlds (``None`` when
                    no episode carries one, e.g. custom worlds)
success_ci95        95 % confidence interval [lo, hi] of success_rate (``None`` for < 5 episodes)
collision_ci95      the same for collision_rate
episodes            number of episodes
=================== =========================================================================

The intervals are a percentile bootstrap that resamples whole *episodes* (the UAVs of one
episode share a world and meet each other, so their outcomes are not independent), within
strata of scene and team size, 2 000 resamples from a fixed seed: the same records always give
the same interval.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

# Same values as mardpg_sim.core.EVENT_* (checked by a test); repeated here so this module
# stays importable without pybullet.
ARRIVED, COLLIDED, TRAPPED = 1, 2, 3
HIT_UAV = 2  # mardpg_sim.core.HIT_UAV: a collision with another UAV

METRIC_KEYS = (
    "episodes",
    "success_rate",
    "collision_rate",
    "trapped_rate",
    "path_efficiency",
    "mean_reward",
    "flight_distance_m",
    "flight_time_s",
    "calc_time_ms",
    "volume_fraction",
    "success_ci95",
    "collision_ci95",
    "uav_collision_rate",
)
CONDITION_KEYS = ("policy", "scene", "density", "uavs", "range_sigma")
OPTIONAL_CONDITION_KEYS = ("density_scale",)
"""Written right after CONDITION_KEYS when the condition carries them."""


@dataclass
class EpisodeRecord:
    """What one evaluated episode leaves behind. Shapes use ``n`` = number of UAVs."""

    seed: int
    scene: str
    outcome: np.ndarray
    """(n,) int8 final event per agent: 1 arrived, 2 collided, 3 trapped."""
    start_m: np.ndarray
    """(n, 3) start positions, world frame."""
    goal_m: np.ndarray
    """(n, 3) goal positions, world frame."""
    path_length_m: np.ndarray
    """(n,) flown path length."""
    steps: np.ndarray
    """(n,) decision steps each agent flew before it finished."""
    episode_return: np.ndarray
    """(n,) sum of each agent's step rewards."""
    calc_ms: np.ndarray
    """(k,) per-UAV decision times of this episode, ms (one entry per active UAV per step)."""
    step_dt_s: float = 0.1
    trajectory_m: np.ndarray | None = None
    """(T + 1, n, 3) positions after reset and after every step (only when kept)."""
    obstacles: list[dict] | None = None
    bounds_m: tuple | None = None
    extra: dict = field(default_factory=dict)
    volume_fraction: float | None = None
    """Measured occupied volume fraction of the episode's world (``None``: not measured)."""
    hit: np.ndarray | None = None
    """(n,) int8 what each collided agent hit (``mardpg_sim.core.HIT_*``; 0 for the others),
    ``None`` when the source does not say."""

    @property
    def n_uavs(self) -> int:
        return int(self.outcome.shape[0])

    def light(self) -> EpisodeRecord:
        """A copy without the trajectory and obstacles (cheap to ship between processes)."""
        return EpisodeRecord(
            self.seed,
            self.scene,
            self.outcome,
            self.start_m,
            self.goal_m,
            self.path_length_m,
            self.steps,
            self.episode_return,
            self.calc_ms,
            self.step_dt_s,
            volume_fraction=self.volume_fraction,
            hit=self.hit,
        )


def _none_if_nan(x: float) -> float | None:
    return None if (x is None or not math.isfinite(x)) else float(x)


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_MIN_EPISODES = 5  # fewer worlds than this: no interval (resampling 2 worlds says nothing)


def bootstrap_ci95(
    hits: np.ndarray, totals: np.ndarray, strata: Sequence, resamples: int = BOOTSTRAP_RESAMPLES
) -> list[float] | None:
    """95 % percentile-bootstrap interval of ``Σ hits / Σ totals`` resampling episodes.

    ``hits``, ``totals``: (E,) per-episode counts (e.g. arrived agents, agents); ``strata``: (E,)
    labels; each resample draws every stratum's episodes with replacement, keeping its size.
    """
    hits = np.asarray(hits, dtype=np.float64)
    totals = np.asarray(totals, dtype=np.float64)
    if hits.size < BOOTSTRAP_MIN_EPISODES:
        return None
    rng = np.random.default_rng(0)
    num = np.zeros(resamples)
    den = np.zeros(resamples)
    labels = np.asarray([str(s) for s in strata])
    for lab in sorted(set(labels.tolist())):
        idx = np.flatnonzero(labels == lab)
        draw = idx[rng.integers(0, idx.size, size=(resamples, idx.size))]
        num += hits[draw].sum(axis=1)
        den += totals[draw].sum(axis=1)
    lo, hi = np.percentile(num / den, [2.5, 97.5])
    return [float(lo), float(hi)]


def _episode_counts(records: Sequence[EpisodeRecord], code: int) -> np.ndarray:
    """(E,) how many agents of each episode ended with outcome ``code``."""
    return np.array(
        [np.count_nonzero(np.asarray(r.outcome) == code) for r in records], dtype=np.float64
    )


def _strata(records: Sequence[EpisodeRecord]) -> list[str]:
    """The bootstrap strata of the episodes: scene and team size."""
    return [f"{r.scene}/{r.n_uavs}" for r in records]


def paired_difference(reference: Sequence[EpisodeRecord], other: Sequence[EpisodeRecord]) -> dict:
    """``other`` minus ``reference`` on the *same* worlds: success and collision rate differences
    with 95 % intervals from a paired bootstrap (both policies' outcomes of an episode are drawn
    together, so the worlds' difficulty cancels). Raises ValueError unless both sets hold the same
    seeds and team sizes."""
    ref = {(r.scene, r.seed): r for r in reference}
    oth = {(r.scene, r.seed): r for r in other}
    if set(ref) != set(oth) or len(ref) != len(reference) or len(oth) != len(other):
        raise ValueError("a paired difference needs both policies flown on the same seeds")
    keys = sorted(ref)
    ref_recs, oth_recs = [ref[k] for k in keys], [oth[k] for k in keys]
    if any(r.n_uavs != o.n_uavs for r, o in zip(ref_recs, oth_recs, strict=True)):
        raise ValueError("a paired difference needs the same team size in every episode")
    totals = np.array([r.n_uavs for r in ref_recs])
    strata = _strata(ref_recs)
    out: dict = {}
    for name, code in (("success", ARRIVED), ("collision", COLLIDED)):
        a, b = _episode_counts(ref_recs, code), _episode_counts(oth_recs, code)
        out[f"{name}_diff"] = float((b.sum() - a.sum()) / totals.sum())
        # a ratio of sums with shifted numerators: Σ(b - a + n) / Σn - 1 keeps it non-negative
        ci = bootstrap_ci95(b - a + totals, totals, strata)
        out[f"{name}_diff_ci95"] = None if ci is None else [ci[0] - 1.0, ci[1] - 1.0]
    return out


def compute_metrics(records: Iterable[EpisodeRecord]) -> dict:
    """Metrics of a set of episodes (one condition, or several pooled) — keys :data:`METRIC_KEYS`.

    Raises ValueError on an empty set or an agent whose outcome is not arrived/collided/trapped.
    """
    records = list(records)
    if not records:
        raise ValueError("no episodes to compute metrics from")
    outcome = np.concatenate([np.asarray(r.outcome, dtype=np.int64) for r in records])
    bad = ~np.isin(outcome, (ARRIVED, COLLIDED, TRAPPED))
    if bad.any():
        raise ValueError(
            f"{int(bad.sum())} agent(s) have no final outcome (values "
            f"{sorted(set(outcome[bad]))}); "
            "an evaluated episode must run until every agent has finished"
        )
    straight = np.concatenate(
        [np.linalg.norm(np.asarray(r.goal_m) - np.asarray(r.start_m), axis=-1) for r in records]
    )
    path = np.concatenate([np.asarray(r.path_length_m, dtype=np.float64) for r in records])
    ret = np.concatenate([np.asarray(r.episode_return, dtype=np.float64) for r in records])
    time_s = np.concatenate([np.asarray(r.steps, dtype=np.float64) * r.step_dt_s for r in records])
    calc = np.concatenate([np.asarray(r.calc_ms, dtype=np.float64).ravel() for r in records])
    n = outcome.size
    arrived = outcome == ARRIVED
    n_agents = np.array([r.n_uavs for r in records])
    strata = _strata(records)
    total_path = float(path.sum())
    vols = [r.volume_fraction for r in records if r.volume_fraction is not None]
    return {
        "episodes": len(records),
        "success_rate": float(arrived.sum() / n),
        "collision_rate": float((outcome == COLLIDED).sum() / n),
        "trapped_rate": float((outcome == TRAPPED).sum() / n),
        "path_efficiency": _none_if_nan(
            float(straight.sum()) / total_path if total_path > 0 else math.nan
        ),
        "mean_reward": float(ret.mean()),
        "flight_distance_m": _none_if_nan(
            float(path[arrived].mean()) if arrived.any() else math.nan
        ),
        "flight_time_s": _none_if_nan(float(time_s[arrived].mean()) if arrived.any() else math.nan),
        "calc_time_ms": {
            "median": _none_if_nan(float(np.median(calc)) if calc.size else math.nan),
            "p99": _none_if_nan(float(np.percentile(calc, 99)) if calc.size else math.nan),
        },
        "volume_fraction": float(np.mean(vols)) if vols else None,
        "success_ci95": bootstrap_ci95(_episode_counts(records, ARRIVED), n_agents, strata),
        "collision_ci95": bootstrap_ci95(_episode_counts(records, COLLIDED), n_agents, strata),
        "uav_collision_rate": (
            None
            if any(r.hit is None for r in records)
            else float(sum(int((np.asarray(r.hit) == HIT_UAV).sum()) for r in records) / n)
        ),
    }


def condition_result(condition: dict, records: Sequence[EpisodeRecord]) -> dict:
    """One entry of the JSON ``conditions`` list: the condition's keys, then the metrics."""
    out = {k: condition[k] for k in CONDITION_KEYS}
    out.update({k: condition[k] for k in OPTIONAL_CONDITION_KEYS if k in condition})
    out.update(compute_metrics(records))
    return out


def without_timing(result: dict) -> dict:
    """A metrics dict (or a whole report) minus ``calc_time_ms``, the one non-deterministic
    metric."""
    if isinstance(result, dict):
        return {k: without_timing(v) for k, v in result.items() if k != "calc_time_ms"}
    if isinstance(result, list):
        return [without_timing(v) for v in result]
    return result
