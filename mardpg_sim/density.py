"""The paper's density axis: a fixed map from the paper's density to the world generator.

The paper calls density "the percentage of space occupied by the obstacles", but its
ORCA-3D flies the "50 %" worlds at 82.5 % (5 UAVs) / 76.25 % (10 UAVs) (Table II), while a
literal 50 % volume fraction of floor-to-ceiling columns leaves almost no free path. So
the paper's density is read as an axis of *difficulty*, calibrated on the one baseline both
sides share: ORCA-3D (5 UAVs, ``pillars``) must fly the paper's figure at each calibrated
knot of the axis.

Two scales, chosen with ``density_scale``:

- ``paper`` (default): ``density`` ∈ [0, 0.5] is the paper's density. It maps to the
  generator's occupied volume fraction by :data:`PAPER_KNOTS`, piecewise linear between
  the knots (strictly increasing, so harder at every step). Every scene family uses the
  same map.
- ``volume``: ``density`` ∈ [0, 0.5] is the literal occupied volume fraction (the
  generator's own input; the worlds of releases before the paper axis).

The knots are constants, not fitted at run time. They were produced by

    python -m mardpg_sim.density --calibrate --episodes 50 --seed 9

(ORCA-3D, ``pillars``, 5 UAVs, world seeds 10**6 + 9·10**4 + k, a grid of volume fractions;
the knot is where the monotone success curve crosses the paper's figure), which gave 0.090
and 0.125; the 0.5 knot was then raised to 0.130 after the 100-episode check on the
evaluation worlds (86.4 % at 0.125 against the paper's 82.5 %). The grid, its success rates,
the crossings and that check are in docs/SIMULATOR.md. Only the generator's volume
fraction moves: obstacle shapes, sizes, heights and placement are those of the ``volume``
scale, so a paper-density world *is* the volume-scale world at the mapped fraction.
"""

from __future__ import annotations

import argparse

import numpy as np

DENSITY_SCALES = ("paper", "volume")
DENSITY_RANGES = {"paper": (0.0, 0.5), "volume": (0.0, 0.5)}

PAPER_KNOTS: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (0.1, 0.090),
    (0.5, 0.130),
)
"""(paper density, occupied volume fraction) knots, paper density increasing."""

CALIBRATION_TARGETS: tuple[tuple[float, float], ...] = ((0.1, 0.9425), (0.5, 0.825))
"""(paper density, ORCA-3D success with 5 UAVs on pillars) of the paper's Table II."""
CALIBRATION_VOLUMES = (0.09, 0.10, 0.11, 0.12, 0.13, 0.14)
"""Volume-fraction grid the calibration evaluates ORCA-3D on."""


def check_density(density: float, scale: str = "paper", name: str = "density") -> float:
    """``density`` as a float after checking it lies in ``scale``'s range; ValueError otherwise.

    ``name``: how the message calls the input (``--density`` on a command line)."""
    if scale not in DENSITY_SCALES:
        raise ValueError(f"density scale must be one of {', '.join(DENSITY_SCALES)}, got {scale!r}")
    lo, hi = DENSITY_RANGES[scale]
    ok = isinstance(density, (int, float, np.floating, np.integer)) and not isinstance(
        density, bool
    )
    if not ok or not (lo <= float(density) <= hi):
        raise ValueError(
            f"{name} {density!r} is outside the {scale} density scale's range [{lo:g}, {hi:g}]"
        )
    return float(density)


def volume_fraction(density: float, scale: str = "paper") -> float:
    """The generator's occupied volume fraction for ``density`` on ``scale``."""
    d = check_density(density, scale)
    if scale == "volume":
        return d
    xs, ys = zip(*PAPER_KNOTS, strict=True)
    return float(np.interp(d, xs, ys))


# -- calibration (produces PAPER_KNOTS; never run by the simulator) ----------------------


def orca_success_curve(
    volumes, episodes: int, seed: int, uavs: int = 5, scene: str = "pillars", workers: int = 1
) -> list[dict]:
    """ORCA-3D on ``scene`` at each volume fraction, the same world seeds for every one."""
    import functools

    from .baselines import make_baseline
    from .evaluation import Condition, eval_seeds, run_sweep

    seeds = eval_seeds(seed, episodes)
    conds = [
        Condition(scene=scene, density=float(v), uavs=uavs, density_scale="volume") for v in volumes
    ]
    rep = run_sweep(
        {"orca3d": functools.partial(make_baseline, "orca3d")}, conds, seeds, workers=workers
    )
    return [
        {"volume": float(v), "success": c["success_rate"], "success_ci95": c["success_ci95"]}
        for v, c in zip(volumes, rep["conditions"], strict=True)
    ]


def crossing(volumes, success, target: float) -> float:
    """Volume fraction where the success curve, made non-increasing, first falls to ``target``.

    The curve is made monotone by a running minimum (more obstacles never help), then
    interpolated linearly; a target outside the curve's span gives the nearest end.
    """
    v = np.asarray(volumes, dtype=np.float64)
    s = np.minimum.accumulate(np.asarray(success, dtype=np.float64))
    if target >= s[0]:
        return float(v[0])
    if target <= s[-1]:
        return float(v[-1])
    k = int(np.flatnonzero(s <= target)[0])  # s[k-1] > target >= s[k]
    if s[k] == s[k - 1]:
        return float(v[k])
    return float(v[k - 1] + (s[k - 1] - target) / (s[k - 1] - s[k]) * (v[k] - v[k - 1]))


def calibrate(
    episodes: int,
    seed: int,
    volumes=CALIBRATION_VOLUMES,
    targets=CALIBRATION_TARGETS,
    workers: int = 1,
) -> tuple[list[dict], list[tuple[float, float]]]:
    """(success curve, [(paper density, volume fraction)] knots) from a fresh ORCA-3D run."""
    curve = orca_success_curve(volumes, episodes, seed, workers=workers)
    succ = [c["success"] for c in curve]
    knots = [(p, round(crossing(volumes, succ, t), 3)) for p, t in targets]
    return curve, knots


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mardpg_sim.density",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="re-run the calibration (ORCA-3D on a volume grid) and print the knots",
    )
    p.add_argument("--episodes", type=int, default=50, help="episodes per grid point")
    p.add_argument(
        "--seed", type=int, default=9, help="base evaluation seed of the calibration worlds"
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    a = p.parse_args(argv)
    print("paper density -> volume fraction (constant map):")
    for d in (0.1, 0.2, 0.3, 0.4, 0.5):
        print(f"  {d:.1f} -> {volume_fraction(d):.4f}")
    if not a.calibrate:
        return 0
    if a.episodes < 5:
        p.exit(2, f"error: --episodes must be >= 5, got {a.episodes}\n")
    curve, knots = calibrate(a.episodes, a.seed, workers=a.workers)
    print(f"ORCA-3D, pillars, 5 UAVs, {a.episodes} episodes per point, seed {a.seed}:")
    print("| volume fraction | success | 95% CI |")
    print("|---:|---:|---:|")
    for c in curve:
        lo, hi = c["success_ci95"]
        print(f"| {c['volume']:.3f} | {100 * c['success']:.1f}% | {100 * lo:.1f}–{100 * hi:.1f}% |")
    for (pd, target), (_, v) in zip(CALIBRATION_TARGETS, knots, strict=True):
        print(f"paper {pd:g}: target {100 * target:.2f}% -> volume fraction {v:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
