"""Is there any way through? The share of start–goal pairs joined by free space.

A world's difficulty is not only its density: past some density the obstacles close every
passage. This measures that directly, independent of any policy. On a grid of ``cell_m``
cells, a cell is free when its centre clears every obstacle, the floor and the ceiling by
``clearance_m`` (default: the UAV radius). A pair is passable when a 6-connected flood fill
through free cells joins the start cell to the goal cell. The grid is a sampling, so a
passage narrower than about one cell may be missed; halve ``cell_m`` to check.

    python -m mardpg_sim.passability --scene pillars --density 0.5 --uavs 10 --episodes 10 \\
        --cell 0.5

``--density`` is on ``--density-scale`` (``paper``, the default, or ``volume``; see
:mod:`mardpg_sim.density`).
"""

from __future__ import annotations

import argparse

import numpy as np


def free_grid(world, cell_m: float, clearance_m: float) -> np.ndarray:
    """(X, Y, Z) bool: cells whose centre clears everything by more than ``clearance_m``."""
    lo = np.asarray(world.bounds_m[0], dtype=np.float64)
    hi = np.asarray(world.bounds_m[1], dtype=np.float64)
    shape = np.maximum(np.ceil((hi - lo) / cell_m).astype(int), 1)
    axes = [lo[k] + cell_m * (np.arange(shape[k]) + 0.5) for k in range(3)]
    free = np.empty(int(np.prod(shape)), dtype=bool)
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    cutoff = clearance_m + cell_m
    for k in range(0, centres.shape[0], 200_000):  # bounded memory on fine grids
        free[k : k + 200_000] = world.clearance_m(centres[k : k + 200_000], cutoff) > clearance_m
    return free.reshape(shape)


def connected(free: np.ndarray, a: tuple[int, int, int], b: tuple[int, int, int]) -> bool:
    """6-connected flood fill from cell ``a`` through ``free`` (a and b count as free)."""
    ok = free.copy()
    ok[a] = ok[b] = True
    reach = np.zeros_like(ok)
    reach[a] = True
    while True:
        grow = reach.copy()
        grow[1:] |= reach[:-1]
        grow[:-1] |= reach[1:]
        grow[:, 1:] |= reach[:, :-1]
        grow[:, :-1] |= reach[:, 1:]
        grow[:, :, 1:] |= reach[:, :, :-1]
        grow[:, :, :-1] |= reach[:, :, 1:]
        grow &= ok
        if grow[b]:
            return True
        if np.array_equal(grow, reach):
            return False
        reach = grow


def passable_pairs(config, seeds, cell_m: float = 1.0, clearance_m: float | None = None):
    """(passable, total) start–goal pairs over the worlds of ``seeds`` under ``config``."""
    from .core import MultiUAVSim

    if cell_m <= 0:
        raise ValueError(f"--cell must be > 0 m, got {cell_m}")
    clear = config.spec.uav_radius_m if clearance_m is None else float(clearance_m)
    sim = MultiUAVSim(config)
    ok = total = 0
    try:
        for s in seeds:
            sim.reset(int(s))
            free = free_grid(sim.world, cell_m, clear)
            lo = np.asarray(sim.world.bounds_m[0])
            top = np.asarray(free.shape) - 1
            for st, gl in zip(sim.start, sim.goal, strict=True):
                a = tuple(np.clip(((st - lo) // cell_m).astype(int), 0, top))
                b = tuple(np.clip(((gl - lo) // cell_m).astype(int), 0, top))
                ok += connected(free, a, b)
                total += 1
    finally:
        sim.close()
    return ok, total


def main(argv=None) -> int:
    from .core import SimConfig
    from .density import check_density
    from .evaluation import eval_seeds

    p = argparse.ArgumentParser(
        prog="python -m mardpg_sim.passability",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--scene", default="pillars", choices=("pillars", "cylinders", "forest", "rings")
    )
    p.add_argument("--density", type=float, default=0.2)
    p.add_argument(
        "--density-scale",
        choices=("paper", "volume"),
        default="paper",
        help="paper: the paper's density axis; volume: occupied volume fraction",
    )
    p.add_argument("--uavs", type=int, default=5)
    p.add_argument("--episodes", type=int, default=10, help="worlds (evaluation seeds)")
    p.add_argument("--seed", type=int, default=0, help="base seed, as mardpg eval --seed")
    p.add_argument("--cell", type=float, default=1.0, help="grid cell, m")
    p.add_argument("--clearance", type=float, default=None, help="m (default: UAV radius)")
    a = p.parse_args(argv)
    try:
        check_density(a.density, a.density_scale, "--density")
        cfg = SimConfig(
            scene=a.scene, density=a.density, density_scale=a.density_scale, uavs=a.uavs
        )
        ok, total = passable_pairs(cfg, eval_seeds(a.seed, a.episodes), a.cell, a.clearance)
    except ValueError as e:
        p.exit(2, f"error: {e}\n")
    print(
        f"{a.scene} density {a.density} ({a.density_scale} scale) {a.uavs} UAVs, "
        f"{a.episodes} worlds, cell {a.cell} m: "
        f"{ok}/{total} start-goal pairs passable ({100.0 * ok / total:.1f} %)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
