"""Plots are produced headless; each PNG is decoded and its size and content checked."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("pybullet")

from pngcheck import assert_colours, line_pixels, pixels_of, read_png  # noqa: E402

from mardpg_sim import plots  # noqa: E402
from mardpg_sim.baselines import GreedyPolicy  # noqa: E402
from mardpg_sim.core import SimConfig  # noqa: E402
from mardpg_sim.evaluation import eval_seeds, evaluate_records  # noqa: E402
from mardpg_sim.metrics import ARRIVED, COLLIDED, TRAPPED  # noqa: E402

LEGEND_LINE_PX = 84  # pixels of one outcome's line in the trajectory legend (measured)


@pytest.mark.parametrize("scene", ["pillars", "rings", "forest"])
def test_trajectory_plot(tmp_path, scene):
    cfg = SimConfig(scene=scene, density=0.1, density_scale="volume", uavs=3, max_steps=40)
    rec = evaluate_records(GreedyPolicy(), cfg, eval_seeds(0, 1), keep_trajectories=True)[0]
    assert rec.trajectory_m.shape == (int(rec.steps.max()) + 1, 3, 3)
    img = read_png(plots.plot_trajectories(rec, tmp_path / f"{scene}.png"), (12, 5.5))
    # each UAV's path in its outcome's colour: an outcome no UAV had is only in the legend
    for k in (ARRIVED, COLLIDED, TRAPPED):
        n = pixels_of(img, plots.OUTCOME_COLOURS[k])
        assert (n > 2 * LEGEND_LINE_PX) == (k in rec.outcome), (k, n, rec.outcome)
    assert_colours(img, ["tab:blue", "gold"])  # starts, goals
    # the obstacles: filled footprints (pillars, trees) or drawn tubes (rings)
    assert pixels_of(img, "0.75" if scene != "rings" else "0.45") > 5000


def test_trajectory_plot_needs_a_trajectory(tmp_path):
    cfg = SimConfig(scene="pillars", density=0.0, uavs=1, max_steps=5)
    rec = evaluate_records(GreedyPolicy(), cfg, [1])[0]
    with pytest.raises(ValueError, match="trajectory"):
        plots.plot_trajectories(rec, tmp_path / "x.png")


def test_metrics_vs_density_plot(tmp_path):
    rows = []
    for pol in ("greedy", "orca3d"):
        for d in (0.1, 0.3, 0.5):
            rows.append(
                {
                    "policy": pol,
                    "scene": "pillars",
                    "density": d,
                    "success_rate": 1 - d,
                    "trapped_rate": d / 2,
                    "collision_rate": d / 2,
                    "path_efficiency": None if d == 0.5 else 0.8,
                }
            )
    img = read_png(
        plots.plot_metrics_vs_density({"conditions": rows}, tmp_path / "fig9.png"), (10, 7.5)
    )
    assert_colours(img, ["C0"], min_pixels=500)  # one scene: every line in its colour


def test_training_curves_from_csv_and_tensorboard(tmp_path):
    run = tmp_path / "run1"
    run.mkdir()
    lines = ["episode,episode_reward,actor_loss"] + [
        f"{i},{np.sin(i / 10):.4f},{i}" for i in range(100)
    ]
    (run / "progress.csv").write_text("\n".join(lines) + "\n")
    series = plots.read_training_scalars(run)
    assert (
        list(series) == ["progress/episode_reward"]
        and series["progress/episode_reward"][0][-1] == 99
    )
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:
        SummaryWriter = None
    if SummaryWriter is not None:
        tb = tmp_path / "run2"
        w = SummaryWriter(str(tb))
        for i in range(50):
            w.add_scalar("train/reward", float(i), i)
        w.close()
        assert "train/reward" in plots.read_training_scalars(tb)
        runs = [run, tb]
    else:
        runs = [run]
    img = read_png(plots.plot_training_curves(runs, tmp_path / "fig8.png"), (8, 4.5))
    assert line_pixels(img) > 500  # the curves
    with pytest.raises(ValueError, match="no scalar"):
        plots.plot_training_curves([run], tmp_path / "none.png", tag_filter="nothing")


def test_eval_curves_from_eval_csv(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [
        "wall_s,env_steps,updates,episodes,success_rate,collision_rate,trapped_rate,"
        "path_efficiency,mean_reward"
    ]
    rows += [f"{60 * i},{i},{i},{i},{i / 10},{1 - i / 10},0,0.8,1" for i in range(1, 8)]
    (run / "eval.csv").write_text("\n".join(rows) + "\n")
    img = read_png(plots.plot_eval_curves([run], tmp_path / "eval.png"), (8, 4.5))
    assert_colours(img, ["C0"], min_pixels=200)
    with pytest.raises(ValueError, match="no eval.csv"):
        plots.plot_eval_curves([tmp_path / "missing"], tmp_path / "none.png")


def test_eval_curves_against_environment_steps(tmp_path):
    """Two runs with the same evaluations at the same environment steps, one twice as slow:
    against wall time their lines part, against steps the second covers the first."""
    header = (
        "wall_s,env_steps,updates,episodes,success_rate,collision_rate,trapped_rate,"
        "path_efficiency,mean_reward"
    )
    runs = []
    for name, slow in (("fast", 1), ("slow", 2)):
        run = tmp_path / name
        run.mkdir()
        rows = [
            f"{60 * i * slow},{1000 * i},{i},{i},{i / 10},{1 - i / 10},0,0.8,1" for i in range(1, 8)
        ]
        (run / "eval.csv").write_text("\n".join([header, *rows]) + "\n")
        runs.append(run)
    wall = read_png(plots.plot_eval_curves(runs, tmp_path / "wall.png"), (8, 4.5))
    steps = read_png(plots.plot_eval_curves(runs, tmp_path / "steps.png", x="steps"), (8, 4.5))
    # C0/C1: the fast run's success/collision, drawn first; C2/C3: the slow run's, on top
    assert_colours(wall, ["C0", "C1", "C2", "C3"], min_pixels=200)
    assert_colours(steps, ["C2", "C3"], min_pixels=200)
    assert pixels_of(steps, "C0") < pixels_of(wall, "C0") / 4
    with pytest.raises(ValueError, match="x='episodes'"):
        plots.plot_eval_curves(runs, tmp_path / "bad.png", x="episodes")


def test_eval_curves_mark_curriculum_stages(tmp_path):
    import json

    header = (
        "wall_s,env_steps,updates,episodes,success_rate,collision_rate,trapped_rate,"
        "path_efficiency,mean_reward"
    )
    rows = [f"{60 * i},{i},{300 * i},{i},{i / 10},{1 - i / 10},0,0.8,1" for i in range(1, 8)]
    stages = [0, 0, 1, 1, 2, 2, 2]  # two advances: after the 2nd and the 4th evaluation
    imgs = {}
    for name, curriculum in (("flat", ""), ("curriculum", "1:0,5:0.1,5:0.3")):
        run = tmp_path / name
        run.mkdir()
        (run / "eval.csv").write_text("\n".join([header, *rows]) + "\n")
        (run / "config.json").write_text(json.dumps({"curriculum": curriculum}))
        metrics = ["wall_s,env_steps,updates,tag,value"]
        metrics += [f"{60 * i},{i},{300 * i},train/critic_loss,1.0" for i in range(1, 8)]
        if curriculum:
            metrics += [
                f"{60 * i},{i},{300 * i},curriculum/stage,{s}" for i, s in zip(range(1, 8), stages)
            ]
        (run / "metrics.csv").write_text("\n".join(metrics) + "\n")
        imgs[name] = read_png(plots.plot_eval_curves([run], tmp_path / f"{name}.png"), (8, 4.5))
    assert plots.curriculum_stages(tmp_path / "curriculum") == dict(
        zip(range(300, 2101, 300), stages)
    )
    assert plots.curriculum_stages(tmp_path / "flat") == {}
    # two dashed lines, the axes' height, in the success line's colour (C0)
    c0 = {k: pixels_of(img, "C0") for k, img in imgs.items()}
    assert c0["curriculum"] - c0["flat"] > 600, c0
    # a second curriculum run, the same wall times but 5000x the environment steps: against
    # wall time it is drawn over the first (its stage lines must not switch the axis to steps)
    twin = tmp_path / "twin"
    twin.mkdir()
    for f in ("config.json", "metrics.csv"):
        (twin / f).write_text((tmp_path / "curriculum" / f).read_text())
    far = [f"{60 * i},{5000 * i},{300 * i},{i},{i / 10},{1 - i / 10},0,0.8,1" for i in range(1, 8)]
    (twin / "eval.csv").write_text("\n".join([header, *far]) + "\n")
    both = read_png(
        plots.plot_eval_curves([tmp_path / "curriculum", twin], tmp_path / "both.png"), (8, 4.5)
    )
    assert pixels_of(both, "C2") > 200
    assert pixels_of(both, "C0") < c0["curriculum"] / 4


def _fake_run(root, name, algo, uavs, succ, rewards):
    import json

    run = root / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": algo, "uavs": uavs}))
    rows = [
        "wall_s,env_steps,updates,episodes,success_rate,collision_rate,trapped_rate,"
        "path_efficiency,mean_reward"
    ]
    rows += [
        f"{60 * (i + 1)},0,{100 * (i + 1)},{10 * (i + 1)},{s},0,0,1,0" for i, s in enumerate(succ)
    ]
    (run / "eval.csv").write_text("\n".join(rows) + "\n")
    m = ["wall_s,env_steps,updates,tag,value"] + [
        f"{i},0,{i},episode/reward,{r}" for i, r in enumerate(rewards)
    ]
    (run / "metrics.csv").write_text("\n".join(m) + "\n")
    return run


def test_convergence_summary_and_fig10(tmp_path, capsys):
    from mardpg_nav.cli import main as cli_main

    a = _fake_run(tmp_path, "a", "mardpg", 2, [0.1, 0.5, 0.95, 1.0, 0.9], [0.0] * 5 + [10.0] * 10)
    b = _fake_run(tmp_path, "b", "mardpg", 5, [0.2, 0.4, 0.8], [1.0, 2.0, 3.0])
    s = plots.convergence_summary(a)
    # best 1.0: the first eval >= 0.9 is the third (3 min, 30 episodes, 300 updates)
    assert (s["uavs"], s["converged_min"], s["converged_episodes"], s["converged_updates"]) == (
        2,
        3.0,
        30,
        300,
    )
    assert s["final_return"] == pytest.approx(10.0) and s["best_success"] == 1.0
    assert plots.convergence_summary(b)["converged_episodes"] == 30  # 0.8 >= 0.9 * 0.8
    assert cli_main(["eval", "--convergence", str(a), str(b), "--plot", str(tmp_path / "p")]) == 0
    out = capsys.readouterr().out
    assert "| a | mardpg | 2 | 1.000 | 3.0 / 30 / 300 | 10.0 |" in out
    img = read_png(tmp_path / "p" / "fig10.png", (7, 4.5))
    assert line_pixels(img) > 200  # the return and convergence lines
    with pytest.raises(ValueError, match="not a finished training run"):
        plots.convergence_summary(tmp_path / "missing")
