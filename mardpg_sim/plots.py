"""Headless PNG plots: trajectories (Figs. 7/11), metrics vs density (Fig. 9), training curves (Fig.
8).

matplotlib is imported lazily with the Agg backend, so importing this module costs nothing.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .metrics import ARRIVED, COLLIDED, TRAPPED, EpisodeRecord

OUTCOME_COLOURS = {ARRIVED: "tab:green", COLLIDED: "tab:red", TRAPPED: "tab:orange", 0: "tab:gray"}
OUTCOME_LABELS = {ARRIVED: "arrived", COLLIDED: "collided", TRAPPED: "trapped", 0: "flying"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str | os.PathLike, ax=None) -> Path:
    """Finish a figure (grid + legend on ``ax`` when given), write the PNG, close it."""
    if ax is not None:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _box_corners(o: dict) -> np.ndarray:
    from .geometry import quat_xyzw_to_matrix

    h = np.asarray(o["half_extents"], dtype=float)
    signs = np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
    )
    R = quat_xyzw_to_matrix(np.asarray(o["orientation"], dtype=float))
    return (signs * h) @ R.T + np.asarray(o["position"], dtype=float)


def _draw_obstacles_top(ax, obstacles: list[dict]) -> None:
    from matplotlib.patches import Circle, Polygon

    from .geometry import quat_xyzw_to_matrix

    style = dict(facecolor="0.75", edgecolor="0.45", lw=0.5, zorder=1)
    for o in obstacles:
        c = np.asarray(o["position"], dtype=float)
        s = o["shape"]
        if s == "box":
            pts = _box_corners(o)[:, :2]
            hull = pts[[0, 2, 6, 4]]  # bottom face corners in order
            ax.add_patch(Polygon(hull, closed=True, **style))
        elif s in ("cylinder", "sphere"):
            ax.add_patch(Circle(c[:2], o["radius"], alpha=0.6 if s == "sphere" else 1.0, **style))
        elif s == "torus":
            R = quat_xyzw_to_matrix(np.asarray(o["orientation"], dtype=float))
            u = np.linspace(0, 2 * np.pi, 48)
            ring = np.stack([np.cos(u), np.sin(u), 0 * u], -1) * o["major_radius"]
            w = ring @ R.T + c
            ax.plot(
                w[:, 0],
                w[:, 1],
                color="0.45",
                lw=max(0.5, 2 * o["minor_radius"]),
                alpha=0.7,
                zorder=1,
            )


def _draw_obstacles_3d(ax, obstacles: list[dict], max_obstacles: int = 400) -> None:
    from .geometry import quat_xyzw_to_matrix

    for o in obstacles[:max_obstacles]:
        c = np.asarray(o["position"], dtype=float)
        R = quat_xyzw_to_matrix(np.asarray(o.get("orientation", (0, 0, 0, 1)), dtype=float))
        s = o["shape"]
        if s == "box":
            k = _box_corners(o)
            for a, b in (
                (0, 1),
                (2, 3),
                (4, 5),
                (6, 7),
                (0, 2),
                (1, 3),
                (4, 6),
                (5, 7),
                (0, 4),
                (1, 5),
                (2, 6),
                (3, 7),
            ):
                ax.plot(*k[[a, b]].T, color="0.55", lw=0.4)
        elif s == "cylinder":
            u = np.linspace(0, 2 * np.pi, 16)
            for z in (-0.5 * o["height"], 0.5 * o["height"]):
                ring = (
                    np.stack(
                        [o["radius"] * np.cos(u), o["radius"] * np.sin(u), np.full_like(u, z)], -1
                    )
                    @ R.T
                    + c
                )
                ax.plot(*ring.T, color="0.55", lw=0.4)
        elif s == "sphere":
            u = np.linspace(0, 2 * np.pi, 16)
            for plane in ((0, 1), (0, 2)):
                ring = np.zeros((u.size, 3))
                ring[:, plane[0]] = o["radius"] * np.cos(u)
                ring[:, plane[1]] = o["radius"] * np.sin(u)
                ax.plot(*(ring + c).T, color="0.55", lw=0.4)
        elif s == "torus":
            u = np.linspace(0, 2 * np.pi, 32)
            ring = np.stack([np.cos(u), np.sin(u), 0 * u], -1) * o["major_radius"] @ R.T + c
            ax.plot(*ring.T, color="0.45", lw=1.0)


def plot_trajectories(
    record: EpisodeRecord, path: str | os.PathLike, title: str | None = None
) -> Path:
    """Top view and 3-D view of one episode: obstacles, paths coloured by outcome, starts/goals."""
    if record.trajectory_m is None or record.obstacles is None:
        raise ValueError(
            "plot_trajectories needs a record with trajectory_m and obstacles "
            "(keep_trajectories=True)"
        )
    plt = _plt()
    from matplotlib.lines import Line2D

    traj = np.asarray(record.trajectory_m)
    fig = plt.figure(figsize=(12, 5.5))
    ax1 = fig.add_subplot(1, 2, 1)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    _draw_obstacles_top(ax1, record.obstacles)
    _draw_obstacles_3d(ax2, record.obstacles)
    for i in range(record.n_uavs):
        end = int(record.steps[i]) + 1
        p = traj[:end, i]
        col = OUTCOME_COLOURS.get(int(record.outcome[i]), "k")
        ax1.plot(p[:, 0], p[:, 1], color=col, lw=1.5, zorder=3)
        ax2.plot(p[:, 0], p[:, 1], p[:, 2], color=col, lw=1.5)
        if int(record.outcome[i]) == COLLIDED:
            ax1.plot(*p[-1, :2], "x", color=col, ms=8, mew=2, zorder=4)
    st, gl = np.asarray(record.start_m), np.asarray(record.goal_m)
    for ax, dims in ((ax1, 2), (ax2, 3)):
        ax.scatter(*st[:, :dims].T, marker="o", s=30, c="tab:blue", zorder=5)
        ax.scatter(*gl[:, :dims].T, marker="*", s=80, c="gold", edgecolors="k", zorder=5)
    if record.bounds_m is not None:
        lo, hi = record.bounds_m
        ax1.set_xlim(lo[0], hi[0])
        ax1.set_ylim(lo[1], hi[1])
        ax2.set_xlim(lo[0], hi[0])
        ax2.set_ylim(lo[1], hi[1])
        ax2.set_zlim(lo[2], hi[2])
    ax1.set_aspect("equal")
    ax1.set_xlabel("x east (m)")
    ax1.set_ylabel("y north (m)")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_zlabel("z (m)")
    handles = [
        Line2D([], [], color=OUTCOME_COLOURS[k], lw=2, label=OUTCOME_LABELS[k])
        for k in (ARRIVED, COLLIDED, TRAPPED)
    ]
    handles += [
        Line2D([], [], marker="o", ls="", color="tab:blue", label="start"),
        Line2D([], [], marker="*", ls="", color="gold", mec="k", ms=10, label="goal"),
    ]
    ax1.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.8)
    fig.suptitle(title or f"{record.scene}, seed {record.seed}")
    return _save(plt, fig, path)


FIG9_PANELS = (
    ("success_rate", "(a) success rate"),
    ("trapped_rate", "(b) trapped rate"),
    ("collision_rate", "(c) collision rate"),
    ("path_efficiency", "(d) path efficiency"),
)


def plot_metrics_vs_density(report: dict, path: str | os.PathLike) -> Path:
    """Fig. 9 from a sweep report: four panels, one line per (policy, scene), x = density."""
    plt = _plt()
    rows = report["conditions"]
    if not rows:
        raise ValueError("the report has no conditions to plot")
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    keys = sorted({(r["policy"], r["scene"]) for r in rows})
    styles = ["-", "--", ":", "-."]
    policies = sorted({k[0] for k in keys})
    scenes = sorted({k[1] for k in keys})
    for ax, (metric, title) in zip(axes.ravel(), FIG9_PANELS, strict=True):
        for pol, scene in keys:
            pts = sorted(
                (r["density"], r[metric])
                for r in rows
                if r["policy"] == pol and r["scene"] == scene
            )
            xs = [p[0] for p in pts]
            ys = [np.nan if p[1] is None else 100 * p[1] for p in pts]
            ax.plot(
                xs,
                ys,
                styles[policies.index(pol) % 4],
                marker="o",
                ms=4,
                color=f"C{scenes.index(scene)}",
                label=f"{pol} / {scene}",
            )
        ax.set_title(title)
        ax.set_xlabel("obstacle density")
        ax.set_ylabel("%")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    return _save(plt, fig, path)


_X_NAMES = ("episode", "global_step", "step", "iteration", "update", "env_steps")


def read_training_scalars(
    run_dir: str | os.PathLike, tag_filter: str = "reward"
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Scalar series whose name contains ``tag_filter`` from a training run folder.

    Reads every ``*.csv`` (header row; the x column is the first of episode/global_step/step/
    iteration present, else the row index) and, when tensorboard is installed, every
    TensorBoard event file. Returns ``{name: (x, y)}``.
    """
    run = Path(run_dir)
    if not run.exists():
        raise FileNotFoundError(f"training run folder {str(run)!r} does not exist")
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for f in sorted(run.rglob("*.csv")):
        with open(f, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            continue
        cols = list(rows[0].keys())
        xname = next((c for c in _X_NAMES if c in cols), None)
        for c in cols:
            if c == xname or tag_filter not in c.lower():
                continue
            xs, ys = [], []
            for k, r in enumerate(rows):
                try:
                    y = float(r[c])
                    x = float(r[xname]) if xname else float(k)
                except (TypeError, ValueError):
                    continue
                xs.append(x)
                ys.append(y)
            if ys:
                series[f"{f.stem}/{c}"] = (np.asarray(xs), np.asarray(ys))
    events = sorted(run.rglob("events.out.tfevents.*"))
    if events:
        try:
            from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
        except ImportError:
            EventAccumulator = None
        for ev in events if EventAccumulator else []:
            acc = EventAccumulator(str(ev), size_guidance={"scalars": 0})
            acc.Reload()
            for tag in acc.Tags().get("scalars", []):
                if tag_filter in tag.lower():
                    sc = acc.Scalars(tag)
                    x = np.asarray([s.step for s in sc], float)
                    y = np.asarray([s.value for s in sc], float)
                    if tag in series:  # a resumed run writes one event file per session
                        x = np.concatenate([series[tag][0], x])
                        y = np.concatenate([series[tag][1], y])
                        order = np.argsort(x, kind="stable")
                        x, y = x[order], y[order]
                    series[tag] = (x, y)
    return series


def plot_training_curves(
    run_dirs: Sequence[str | os.PathLike],
    path: str | os.PathLike,
    tag_filter: str = "reward",
    smooth: int = 10,
) -> Path:
    """Fig. 8: reward vs episode for one or more training runs (moving average of ``smooth``)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    n = 0
    for run in run_dirs:
        for name, (x, y) in read_training_scalars(run, tag_filter).items():
            k = max(1, min(int(smooth), len(y)))
            ys = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x[k - 1 :], ys, label=f"{Path(run).name}: {name}")
            n += 1
    if n == 0:
        plt.close(fig)
        raise ValueError(
            f"no scalar containing {tag_filter!r} found in {', '.join(map(str, run_dirs))}"
        )
    ax.set_xlabel("episode / step")
    ax.set_ylabel(tag_filter)
    return _save(plt, fig, path, ax)


def curriculum_stages(run_dir: str | os.PathLike) -> dict[int, int]:
    """``{updates: stage index}`` of each evaluation of a curriculum run, from the
    ``curriculum/stage`` rows of its ``metrics.csv`` (the stage the evaluation was made on;
    empty for a run without a curriculum)."""
    f = Path(run_dir) / "metrics.csv"
    if not f.exists():
        return {}
    with open(f, newline="") as fh:
        return {
            int(r["updates"]): int(float(r["value"]))
            for r in csv.DictReader(fh)
            if r.get("tag") == "curriculum/stage"
        }


def plot_eval_curves(
    run_dirs: Sequence[str | os.PathLike], path: str | os.PathLike, x: str = "wall"
) -> Path:
    """Held-out eval success and collision rate vs wall-clock minutes (``x="wall"``) or
    environment steps (``x="steps"``: runs of different speed, or sharing a machine, compared
    at equal samples), from each run's eval.csv.

    In a curriculum run the evaluations before the last stage fly that stage's (easier) worlds:
    they are drawn with open markers, and a dashed line in the run's success colour, labelled
    with the stage, marks each advance."""
    import json

    if x not in ("wall", "steps"):
        raise ValueError(f"x={x!r}: expected 'wall' or 'steps'")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    n = 0
    for run in run_dirs:
        f = Path(run) / "eval.csv"
        if not f.exists():
            continue
        rows = list(csv.DictReader(f.open()))
        if not rows:
            continue
        if x == "wall":
            t = np.array([float(r["wall_s"]) for r in rows]) / 60.0
        else:
            t = np.array([float(r["env_steps"]) for r in rows]) / 1000.0
        stage_of = curriculum_stages(run)
        stage = np.array([stage_of.get(int(float(r["updates"])), -1) for r in rows])
        final = stage == stage.max()  # every row when the run has no curriculum
        colour = None  # the run's success colour: its stage lines are drawn in it
        for key, style in (("success_rate", "-"), ("collision_rate", ":")):
            y = np.array([float(r[key]) for r in rows])
            (line,) = ax.plot(t, y, style, label=f"{Path(run).name}: {key.replace('_rate', '')}")
            colour = colour or line.get_color()
            ax.plot(t[final], y[final], ".", color=line.get_color())
            if not final.all():
                ax.plot(t[~final], y[~final], "o", mfc="none", ms=4, color=line.get_color())
        if stage.max() > 0:
            cfg = Path(run) / "config.json"
            spec = json.loads(cfg.read_text()).get("curriculum", "") if cfg.exists() else ""
            names = [s.strip() for s in spec.split(",")] if spec else []
            for k in np.flatnonzero(np.diff(stage) > 0) + 1:  # first evaluation of a new stage
                at = 0.5 * (t[k - 1] + t[k])
                ax.axvline(at, color=colour, ls="--", lw=1.5)
                s = int(stage[k])
                label = f"stage {s + 1}" + (f" ({names[s]})" if s < len(names) else "")
                ax.text(at, 1.0, label, rotation=90, va="top", ha="right", fontsize=7)
        n += 1
    if n == 0:
        plt.close(fig)
        raise ValueError(f"no eval.csv with rows in {', '.join(map(str, run_dirs))}")
    ax.set_xlabel("wall time, min" if x == "wall" else "environment steps, thousands")
    ax.set_ylabel("held-out eval rate")
    ax.set_ylim(-0.02, 1.02)
    return _save(plt, fig, path, ax)


def convergence_summary(run_dir: str | os.PathLike, fraction: float = 0.9, last: int = 10) -> dict:
    """Fig. 10 figures of one training run (its ``config.json``, ``eval.csv``, ``metrics.csv``).

    ``converged_*``: the first held-out evaluation reaching ``fraction`` of the run's best
    success rate (wall minutes, training episodes, updates). ``final_return``: the mean of the
    last ``last`` logged ``episode/reward`` values (per-agent training episode return).
    """
    import json

    run = Path(run_dir)
    try:
        cfg = json.loads((run / "config.json").read_text())
        evals = list(csv.DictReader((run / "eval.csv").open()))
        rows = list(csv.DictReader((run / "metrics.csv").open()))
    except (OSError, ValueError) as e:
        raise ValueError(f"{run}: not a finished training run with evaluations ({e})") from None
    if not evals:
        raise ValueError(f"{run}: eval.csv has no evaluations (train with --eval-every > 0)")
    succ = np.array([float(r["success_rate"]) for r in evals])
    best = float(succ.max())
    k = int(np.argmax(succ >= fraction * best)) if best > 0 else len(evals) - 1
    rew = [float(r["value"]) for r in rows if r.get("tag") == "episode/reward"]
    return {
        "run": run.name,
        "algo": cfg.get("algo"),
        "uavs": int(cfg.get("uavs")),
        "best_success": best,
        "converged_min": float(evals[k]["wall_s"]) / 60.0,
        "converged_episodes": int(float(evals[k]["episodes"])),
        "converged_updates": int(float(evals[k]["updates"])),
        "final_return": float(np.mean(rew[-last:])) if rew else float("nan"),
    }


def plot_convergence_vs_uavs(summaries: Sequence[dict], path: str | os.PathLike) -> Path:
    """Fig. 10: final return (solid) and time to converge (dashed) against the number of UAVs."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax2 = ax.twinx()
    for algo in sorted({s["algo"] for s in summaries}):
        pts = sorted((s for s in summaries if s["algo"] == algo), key=lambda s: s["uavs"])
        n = [s["uavs"] for s in pts]
        (line,) = ax.plot(n, [s["final_return"] for s in pts], "-o", label=f"{algo}: final return")
        ax2.plot(
            n,
            [s["converged_episodes"] for s in pts],
            "--s",
            color=line.get_color(),
            label=f"{algo}: episodes to converge",
        )
    ax.set_xlabel("UAVs")
    ax.set_ylabel("final training return (per UAV)")
    ax2.set_ylabel("training episodes to reach 90 % of best eval success")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="best")
    return _save(plt, fig, path)
