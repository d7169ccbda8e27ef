"""Trainer integration: determinism, exact resume, checkpoints/loaders, CLI errors, learning
threshold."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from tiny_train import TINY, train_tiny  # noqa: E402

from mardpg_nav.cli import main as cli_main  # noqa: E402
from mardpg_train.checkpoint import load_actors, load_policy  # noqa: E402
from mardpg_train.config import TrainConfig  # noqa: E402
from mardpg_train.trainer import Trainer  # noqa: E402


def _tiny(algo="mardpg", **kw):
    d = dict(TINY, algo=algo, sharing="full" if algo == "rdpg" else "lower")
    d.update(kw)
    return TrainConfig(**d)


def _train(cfg, run_dir, resume=False):
    res, history, params, _ = train_tiny(cfg, run_dir, resume)
    return res, history, params


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_same_seed_same_updates_with_and_without_workers(tmp_path):
    r1, h1, p1 = _train(_tiny(), tmp_path / "a")
    r2, h2, p2 = _train(_tiny(n_workers=1), tmp_path / "b")
    assert r1["updates"] == r2["updates"] > 3
    assert h1 == h2
    _same(p1, p2)
    _, h3, _ = _train(_tiny(seed=1), tmp_path / "c")
    assert h3 != h1


@pytest.mark.parametrize("twin", [False, True], ids=["one_critic", "twin_critic"])
def test_resume_equals_uninterrupted(tmp_path, twin):
    full = _tiny(total_steps=320, twin_critic=twin)
    _, h_full, p_full = _train(full, tmp_path / "full")
    half = _tiny(total_steps=160, twin_critic=twin)
    _, h_a, _ = _train(half, tmp_path / "part")
    _, h_b, p_res = _train(full, tmp_path / "part", resume=True)
    assert h_a + h_b == h_full
    _same(p_res, p_full)


def test_best_is_chosen_among_rl_only_evaluations_of_a_warm_start(tmp_path):
    # demonstrations decaying to 0 at update 6: evaluations while bc > 0 never become best.pt
    cfg = _tiny(eval_every=2, eval_episodes=1, bc_weight=1.0, bc_weight_end=0.0)
    res, _, _ = _train(dataclasses.replace(cfg, bc_decay_updates=6), tmp_path / "w")
    rows = (tmp_path / "w" / "eval.csv").read_text().splitlines()[1:]
    assert min(int(r.split(",")[2]) for r in rows) < 6 <= res["best"]["updates"]
    # a weight still above 0 at the end: no RL-only evaluation, no best.pt
    res, _, _ = _train(dataclasses.replace(cfg, bc_decay_updates=10_000), tmp_path / "g")
    assert res["best"] is None and not (tmp_path / "g" / "best.pt").exists()


def test_keep_eval_actors_writes_the_actors_of_every_target_evaluation(tmp_path):
    from mardpg_train.checkpoint import load_actor_group

    res, _, _ = _train(_tiny(eval_every=2, eval_episodes=1, keep_eval_actors=True), tmp_path / "k")
    rows = (tmp_path / "k" / "eval.csv").read_text().splitlines()[1:]
    kept = sorted((tmp_path / "k" / "evals").glob("actors-*.pt"))
    assert [p.name for p in kept] == [f"actors-{int(r.split(',')[2]):06d}.pt" for r in rows]
    assert len(kept) >= 2
    best = torch.load(tmp_path / "k" / "best.pt", weights_only=False)
    same = torch.load(
        kept[[int(r.split(",")[2]) for r in rows].index(res["best"]["updates"])], weights_only=False
    )
    assert same["meta"]["eval"] == best["meta"]["eval"]
    for k, v in best["actors"].items():
        assert torch.equal(v, same["actors"][k]), k
    group, meta = load_actor_group(str(kept[-1]))  # what mardpg eval --policy reads
    assert meta["eval"]["updates"] == int(rows[-1].split(",")[2]) and group.k == TINY["uavs"]
    # their uniform weight average, rewritten at every kept evaluation
    avg = torch.load(tmp_path / "k" / "evals" / "average.pt", weights_only=False)
    assert avg["meta"]["averaged"] == [p.name for p in kept] and avg["meta"]["eval"] is None
    states = [torch.load(p, weights_only=False)["actors"] for p in kept]
    for k, v in avg["actors"].items():
        mean = sum(st[k].double() for st in states) / len(states)
        torch.testing.assert_close(v, mean.to(v.dtype), rtol=0, atol=0)
        assert v.dtype == states[0][k].dtype
    assert any(not torch.equal(avg["actors"][k], states[-1][k]) for k in avg["actors"])
    assert load_actor_group(str(tmp_path / "k" / "evals" / "average.pt"))[0].k == TINY["uavs"]
    # off by default: no evals/ folder
    _train(_tiny(eval_every=2, eval_episodes=1), tmp_path / "d")
    assert not (tmp_path / "d" / "evals").exists()


def test_train_ends_by_naming_the_average_as_the_policy_to_fly(tmp_path, capsys):
    run = tmp_path / "cli"
    argv = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    argv += ["--eval-every=2", "--eval-episodes=1", "--keep-eval-actors", "--no-progress"]
    assert cli_main(["train", *argv, "--run-dir", str(run)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert (run / "evals" / "average.pt").exists()
    assert err[-1] == (
        f"policy to fly: {run / 'evals' / 'average.pt'} "
        "(the weight average of the kept target evaluations)"
    )
    # without kept evaluations there is no average to name
    assert cli_main(["train", *argv[:-2], "--no-progress", "--run-dir", str(tmp_path / "n")]) == 0
    assert "policy to fly" not in capsys.readouterr().err


def test_the_recipe_flies_its_average_and_older_configs_with_a_selection_still_load(tmp_path):
    """The trainer's own best-of-N selection left the product (the weight average read as well
    or better on fresh worlds): configs saved with it load, with any value, and resume the same
    run; the recipe keeps the evaluations whose average is its policy."""
    from mardpg_train.config import RECIPES

    recipe = TrainConfig(**RECIPES["table1"]).validate()
    assert recipe.keep_eval_actors and "select_episodes" not in RECIPES["table1"]
    saved = dict(recipe.to_dict(), select_episodes=25, select_seed=2)
    assert TrainConfig.from_dict(saved) == recipe
    assert TrainConfig.from_dict(dict(saved, select_episodes=100, select_seed=7)) == recipe
    # a run saved with it resumes: the config and checkpoint name it, the trainer drops it
    run = tmp_path / "old"
    cfg = _tiny(keep_eval_actors=True)
    _train(cfg, run)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    ckpt["meta"]["train_config"].update(select_episodes=25, select_seed=2)
    torch.save(ckpt, run / "checkpoint.pt")
    saved = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(dict(saved, select_episodes=25, select_seed=2)))
    res, _, _ = _train(dataclasses.replace(cfg, total_steps=2 * cfg.total_steps), run, resume=True)
    assert res["env_steps"] >= 2 * cfg.total_steps


def test_actor_average_is_evaluated_saved_and_restarted_at_a_stage_advance(tmp_path, monkeypatch):
    import mardpg_train.trainer as trainer_mod
    from mardpg_train.learner import Learner

    seen = []  # (updates, the evaluated modules, their weights) per evaluation

    def fake_eval(policy, sim_cfg, seeds):
        state = [{k: v.clone() for k, v in a.state_dict().items()} for a in policy.actors]
        seen.append((sim_cfg.uavs, list(policy.actors), state))
        return {"success_rate": 1.0, "mean_reward": 0.0}

    resets = []
    reset = Learner.reset_average

    def checked_reset(self):
        reset(self)
        resets.append(self.n_updates)
        for a, o in zip(self.actors_avg.parameters(), self.actors.parameters(), strict=True):
            assert torch.equal(a, o)

    monkeypatch.setattr(trainer_mod, "evaluate_policy", fake_eval)
    monkeypatch.setattr(Learner, "reset_average", checked_reset)
    cfg = _tiny(eval_every=2, eval_episodes=1, actor_avg=0.5, curriculum="1:0.0,2:0.0")
    res, _, _, tr = train_tiny(cfg, tmp_path / "avg")
    assert [s[0] for s in seen][:2] == [1, 2]  # stage 1 (1 UAV) advanced at once
    assert resets == [2]
    avg = tr.learner.actors_avg.actors
    assert all(m is a for _, mods, _ in seen for m, a in zip(mods, avg, strict=True))
    best = torch.load(tmp_path / "avg" / "best.pt", weights_only=False)["actors"]
    assert res["best"]["updates"] == 4  # the first evaluation on the target
    for k, v in best.items():  # ActorGroup keys: actors.J.<name>
        j, name = int(k.split(".")[1]), k.split(".", 2)[2]
        assert torch.equal(v, seen[1][2][j][name])


def test_checkpoint_files_and_loaders(tmp_path):
    run = tmp_path / "r"
    res, _, _ = _train(_tiny(eval_every=4, eval_episodes=1), run)
    for name in ("config.json", "checkpoint.pt", "best.pt", "metrics.csv", "eval.csv"):
        assert (run / name).is_file(), name
    assert len(list(run.glob("replay-*.npz"))) == 1 and not list(run.glob("*.tmp"))
    assert json.loads((run / "config.json").read_text())["algo"] == "mardpg"
    actors, meta = load_actors(run / "best.pt")
    assert len(actors) == 2 and meta["algo"] == "mardpg" and meta["sharing"] == "lower"
    assert meta["train_config"]["uavs"] == 2 and "spec_json" in meta and meta["eval"] is not None
    actors2, _ = load_actors(run / "checkpoint.pt")
    assert actors2[0].hidden_size == 8 and actors2[0].recurrent
    pol = load_policy(run)

    class FakeSim:
        n_uavs = 5  # more UAVs than trained agents: UAV i uses actor i % 2

    pol.reset(FakeSim())
    obs = np.random.default_rng(0).random((5, 30), dtype=np.float32)
    a = pol.act(obs, FakeSim())
    assert a.shape == (5, 2) and np.abs(a).max() <= 1
    with torch.inference_mode():
        a0, _, _ = actors[0].step(
            torch.from_numpy(obs[[2]]), torch.zeros(1, 1, 8), torch.zeros(1, 1, 8)
        )
    np.testing.assert_allclose(a[2], a0[0].numpy(), rtol=1e-6)
    pol.reset(FakeSim())
    np.testing.assert_allclose(pol.act(obs, FakeSim()), a)  # reset clears the LSTM state
    assert not np.allclose(pol.act(obs, FakeSim()), a)  # memory is carried between calls


def test_resume_errors(tmp_path):
    run = tmp_path / "r"
    _train(_tiny(), run)
    with pytest.raises(ValueError, match="mardpg run"):
        cli_args = ["train", "--resume", str(run), "--algo", "maddpg"]
        from mardpg_nav.cli import build_parser
        from mardpg_nav.commands.train import build_config

        build_config(build_parser().parse_args(cli_args))
    with pytest.raises(ValueError, match="settings differ"):
        Trainer(_tiny(uavs=3), run, resume=True, progress=False, tensorboard=False)
    with pytest.raises(ValueError, match="already holds a run"):
        Trainer(_tiny(), run, progress=False, tensorboard=False)
    with pytest.raises(FileNotFoundError):
        load_actors(tmp_path / "nope")


def test_cli_bad_input_is_one_line(capsys, tmp_path):
    assert cli_main(["train", "--uavs", "0", "--run-dir", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "uavs" in err[0]
    assert cli_main(["train", "--resume", str(tmp_path / "missing")]) == 2
    with pytest.raises(SystemExit):
        cli_main(["train", "--algo", "ppo"])


def test_cli_train_tiny_run_and_sigint_checkpoint(tmp_path):
    run = tmp_path / "cli"
    args = [
        sys.executable,
        "-m",
        "mardpg_nav.cli",
        "train",
        "--run-dir",
        str(run),
        "--no-progress",
        "--uavs",
        "1",
        "--density",
        "0",
        "--max-steps",
        "30",
        "--n-envs",
        "2",
        "--n-workers",
        "1",
        "--total-steps",
        "100000000",
        "--learning-starts",
        "60",
        "--batch-size",
        "4",
        "--window",
        "6",
        "--burn-in",
        "2",
        "--actor-hidden",
        "8",
        "--critic-hidden",
        "8",
        "--update-every",
        "20",
        "--eval-every",
        "0",
        "--buffer-capacity",
        "600",
        "--wall-minutes",
        "0",
    ]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (run / "metrics.csv").exists():
        time.sleep(0.5)
    time.sleep(4)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-2000:]
    res = json.loads(out)
    assert res["interrupted"] and res["updates"] > 0
    _, meta = load_actors(run / "checkpoint.pt")
    assert meta["updates"] == res["updates"]


def _fast_learning_cfg(algo, **kw):
    # the 1-UAV configuration measured in docs/TRAINING.md (MARDPG: eval success 0.5 at 1 500
    # updates / 85 s, 1.0 at 3 000 updates / 170 s, eval every 500 updates on 8 worlds)
    d = dict(
        algo=algo,
        sharing="full" if algo == "rdpg" else "lower",
        uavs=1,
        density=0.0,
        max_steps=200,
        n_envs=4,
        n_workers=1,
        total_steps=2_000_000,
        learning_starts=1000,
        eval_every=500,
        eval_episodes=8,
        checkpoint_every=10**6,
        log_every=50,
        wall_minutes=3,
        gamma=0.9,
        n_step=3,
        action_reg=0.01,
        noise_start=0.3,
        noise_end=0.1,
        noise_decay_steps=60000,
        updates_per_round=3,
    )
    d.update(kw)
    return TrainConfig(**d)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mardpg", "maddpg", "rdpg"])
def test_learning_threshold_slow(tmp_path, algo):
    """1 UAV, empty world: reach >= 50% eval success within 6 min (measured for mardpg only)."""
    cfg = _fast_learning_cfg(algo, wall_minutes=6)
    res, _, _ = _train(cfg, tmp_path / algo)
    assert res["best"]["success_rate"] >= 0.5, res["best"]


def test_real_sim_actor_does_not_saturate(tmp_path):
    """Regression guard for the collapse of the first runs (every action at +-1, identical eval
    paths): on the real simulator the default pre-tanh penalty keeps the actor in tanh's linear
    range, while without it the same short run saturates."""
    kw = dict(
        uavs=1,
        density=0.0,
        max_steps=100,
        n_envs=2,
        n_workers=0,
        total_steps=6000,
        learning_starts=400,
        batch_size=16,
        window=10,
        burn_in=2,
        actor_hidden=16,
        critic_hidden=16,
        update_every=20,
        eval_every=0,
        checkpoint_every=10**6,
        log_every=50,
        wall_minutes=0,
        buffer_capacity=6000,
        updates_per_round=4,
    )
    torch.set_num_threads(1)
    _, hist, _ = _train(TrainConfig(**kw), tmp_path / "reg")
    _, hist0, _ = _train(TrainConfig(**kw, action_reg=0.0), tmp_path / "noreg")
    sat = float(np.mean([h["action_saturated"] for h in hist[-50:]]))
    sat0 = float(np.mean([h["action_saturated"] for h in hist0[-50:]]))
    assert len(hist) > 1000 and sat < 0.05, sat
    pre = float(np.mean([h["pre_tanh_abs"] for h in hist[-50:]]))
    pre0 = float(np.mean([h["pre_tanh_abs"] for h in hist0[-50:]]))
    # measured: with the penalty 0 % saturated, |pre| 0.66; without it 50 %, |pre| 2.7
    assert sat0 > 0.2 and pre0 > 2 * pre, (sat0, pre0, pre)


@pytest.mark.parametrize("algo", ["mardpg", "maddpg", "rdpg"])
def test_guided_learning_threshold_real_sim(tmp_path, algo):
    """Real simulator, pillars at density 0.1, 2 UAVs: with demonstration guidance (the
    ray-gap expert's labels, ``bc_weight``) each algorithm's actor must reach >= 50 % eval
    success on 6 held-out worlds within 300 updates. Measured at 300 updates: mardpg 0.92,
    rdpg 0.92; the same run without guidance (bc_weight 0): 0.0."""
    cfg = TrainConfig(
        algo=algo,
        sharing="full" if algo == "rdpg" else "lower",
        scene="pillars",
        uavs=2,
        density=0.1,
        density_scale="volume",
        max_steps=200,
        n_envs=4,
        n_workers=0,
        total_steps=10**6,
        learning_starts=800,
        batch_size=16,
        window=20,
        burn_in=5,
        actor_hidden=32,
        critic_hidden=32,
        update_every=100,
        updates_per_round=10,
        eval_every=150,
        eval_episodes=6,
        checkpoint_every=10**6,
        log_every=50,
        wall_minutes=0,
        buffer_capacity=20_000,
        bc_weight=10.0,
        bc_weight_end=10.0,
        lr_actor=3e-3,
    )
    cfg.total_steps = cfg.learning_starts + 30 * cfg.update_every  # 300 updates
    torch.set_num_threads(1)
    res, _, _ = _train(cfg, tmp_path / algo)
    assert res["updates"] >= 300 and res["best"]["success_rate"] >= 0.5, res["best"]


def test_recipe_sets_its_options_and_the_command_line_overrides_them(tmp_path):
    from mardpg_nav.cli import build_parser
    from mardpg_nav.commands.train import build_config
    from mardpg_train.config import RECIPES

    def config(*argv):
        return build_config(build_parser().parse_args(["train", *argv]))

    cfg, _, resume = config("--recipe", "table1")
    assert not resume
    for k, v in RECIPES["table1"].items():
        assert getattr(cfg, k) == v, k
    assert cfg.algo == "mardpg" and cfg.keep_eval_actors
    cfg, _, _ = config("--recipe", "table1", "--algo", "rdpg", "--seed", "3", "--wall-minutes", "5")
    assert (cfg.algo, cfg.sharing, cfg.seed, cfg.wall_minutes) == ("rdpg", "full", 3, 5.0)
    assert cfg.curriculum == RECIPES["table1"]["curriculum"]
    cfg, _, _ = config("--recipe", "table1", "--no-keep-eval-actors")
    assert not cfg.keep_eval_actors
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--select-episodes", "25"])
    with pytest.raises(ValueError, match="--recipe table1 sets up a new run"):
        config("--recipe", "table1", "--resume", str(tmp_path))
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--recipe", "paper"])
