"""The evaluation harness over the real simulator: baselines, determinism, JSON, CLI, Ray."""

from __future__ import annotations

import functools
import json

import pytest

pytest.importorskip("pybullet")

from mardpg_nav.cli import main  # noqa: E402
from mardpg_nav.commands.eval import make_policy  # noqa: E402
from mardpg_sim.baselines import GreedyPolicy  # noqa: E402
from mardpg_sim.core import SimConfig  # noqa: E402
from mardpg_sim.evaluation import (  # noqa: E402
    EVAL_SEED_BASE,
    Condition,
    eval_seeds,
    evaluate,
    run_sweep,
)
from mardpg_sim.metrics import METRIC_KEYS, without_timing  # noqa: E402
from mardpg_sim.sweeps import markdown_table  # noqa: E402

CONDITION_KEYS = ["policy", "scene", "density", "uavs", "range_sigma", "density_scale"] + list(
    METRIC_KEYS
)


def _check_metrics(m: dict) -> None:
    for k in METRIC_KEYS:
        assert k in m, k
    assert set(m["calc_time_ms"]) == {"median", "p99"}
    assert m["success_rate"] + m["collision_rate"] + m["trapped_rate"] == pytest.approx(1.0)


def test_greedy_succeeds_in_an_empty_world():
    m = evaluate(GreedyPolicy(), SimConfig(scene="pillars", density=0.0, uavs=5), eval_seeds(0, 3))
    assert m["success_rate"] == 1.0 and m["collision_rate"] == 0.0
    assert set(CONDITION_KEYS) <= set(m)
    _check_metrics(m)


def test_greedy_collides_in_a_wall_world():
    wall = {
        "shape": "box",
        "position": [40.0, 40.0, 30.0],
        "orientation": [0, 0, 0, 1],
        "half_extents": [0.5, 40.0, 30.0],
    }
    starts = tuple((20.0, 20.0 + 10 * i, 30.0) for i in range(3))
    goals = tuple((60.0, 20.0 + 10 * i, 30.0) for i in range(3))
    cfg = SimConfig(scene="custom", uavs=3, obstacles=(wall,), starts=starts, goals=goals)
    m = evaluate(GreedyPolicy(), cfg, [1])
    assert m["collision_rate"] == 1.0


def test_seed_scheme_is_disjoint_from_training_seeds():
    s = eval_seeds(3, 5)
    assert s[0] == EVAL_SEED_BASE + 3 * 10**4 and len(set(s)) == 5
    assert min(s) >= EVAL_SEED_BASE
    with pytest.raises(ValueError, match="episodes"):
        eval_seeds(0, 0)


@pytest.mark.integration
def test_same_seed_same_metrics_however_the_work_is_split():
    pols = {
        "greedy": functools.partial(make_policy, "greedy"),
        "orca3d": functools.partial(make_policy, "orca3d"),
    }
    conds = [Condition("pillars", 0.1, 3, 0.0, 60), Condition("rings", 0.1, 2, 0.1, 60)]
    seeds = eval_seeds(1, 3)
    a = run_sweep(pols, conds, seeds, workers=1)
    b = run_sweep(pols, conds, seeds, workers=2, chunk_episodes=1)
    assert without_timing(a) == without_timing(b)
    assert [(r["policy"], r["scene"]) for r in a["conditions"]] == [
        ("greedy", "pillars"),
        ("orca3d", "pillars"),
        ("greedy", "rings"),
        ("orca3d", "rings"),
    ]
    assert set(a["overall"]) == {"greedy", "orca3d"}
    for r in a["conditions"]:
        assert list(r)[: len(CONDITION_KEYS)] == CONDITION_KEYS
        _check_metrics(r)
    # the second policy is compared with the first on the same worlds, per condition and pooled
    for r in a["conditions"]:
        if r["policy"] == "greedy":
            assert "vs" not in r
            continue
        ref = next(
            g for g in a["conditions"] if g["policy"] == "greedy" and g["scene"] == r["scene"]
        )
        assert r["vs"]["policy"] == "greedy"
        assert r["vs"]["success_diff"] == pytest.approx(r["success_rate"] - ref["success_rate"])
        assert r["vs"]["success_diff_ci95"] is None  # 3 worlds: too few for an interval
    o = a["overall"]
    assert o["orca3d"]["vs"]["success_diff"] == pytest.approx(
        o["orca3d"]["success_rate"] - o["greedy"]["success_rate"]
    )
    assert "vs" not in o["greedy"]
    assert "pairs" not in a


def test_three_policies_give_every_pair(tmp_path):
    pols = {n: functools.partial(make_policy, n) for n in ("greedy", "orca3d", "gap")}
    cond, seeds = [Condition("pillars", 0.1, 3, 0.0, 60)], eval_seeds(1, 3)
    assert "pairs" not in run_sweep(pols, cond, seeds, workers=1)
    rep = run_sweep(pols, cond, seeds, workers=1, all_pairs=True)
    o = rep["overall"]
    assert [(v["policy"], v["minus"]) for v in rep["pairs"]] == [
        ("orca3d", "greedy"),
        ("gap", "greedy"),
        ("gap", "orca3d"),
    ]
    for v in rep["pairs"]:
        for k in ("success", "collision"):
            assert v[f"{k}_diff"] == pytest.approx(
                o[v["policy"]][f"{k}_rate"] - o[v["minus"]][f"{k}_rate"]
            )
    # the pairs with the first policy are its "vs" figures
    keys = ("success_diff", "success_diff_ci95", "collision_diff", "collision_diff_ci95")
    for v in rep["pairs"][:2]:
        assert {k: v[k] for k in keys} == {k: o[v["policy"]]["vs"][k] for k in keys}
    # the CLI flag: the same pairs in the JSON and its Markdown table
    out = tmp_path / "pairs.json"
    argv = ["eval", "--policy", "greedy", "orca3d", "gap", "--scene", "pillars", "--density"]
    argv += ["0.1", "--uavs", "3", "--max-steps", "60", "--episodes", "3", "--seed", "1"]
    assert main([*argv, "--workers", "1", "--quiet", "--all-pairs", "--json", str(out)]) == 0
    cli = json.loads(out.read_text())
    assert without_timing(cli["pairs"]) == without_timing(rep["pairs"])
    assert "Paired, every pair" in out.with_suffix(".md").read_text()
    table = markdown_table(rep)
    assert "Paired, every pair" in table
    row = next(ln for ln in table.splitlines() if ln.startswith("| gap | orca3d |"))
    assert f"{100 * rep['pairs'][2]['success_diff']:+.1f} pts" in row


@pytest.mark.integration
def test_local_and_ray_sweeps_agree():
    pytest.importorskip("ray")
    pols = {"greedy": functools.partial(make_policy, "greedy")}
    conds = [Condition("pillars", 0.1, 2, 0.0, 40)]
    seeds = eval_seeds(2, 2)
    local = run_sweep(pols, conds, seeds, workers=1)
    ray = run_sweep(pols, conds, seeds, ray_address="local")
    assert without_timing(local) == without_timing(ray)


def test_cli_writes_the_json_schema_and_markdown(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(
        [
            "eval",
            "--policy",
            "greedy",
            "--scene",
            "pillars",
            "--density",
            "0.1",
            "--uavs",
            "2",
            "--episodes",
            "2",
            "--max-steps",
            "50",
            "--workers",
            "1",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    assert set(rep) >= {"conditions", "overall", "meta"}
    (cond,) = rep["conditions"]
    assert list(cond)[: len(CONDITION_KEYS)] == CONDITION_KEYS
    assert cond["policy"] == "greedy" and cond["episodes"] == 2 and cond["uavs"] == 2
    (overall,) = rep["overall"].values()  # one policy
    _check_metrics(overall)
    assert overall["policy"] == "greedy"
    assert "| greedy |" in capsys.readouterr().out
    assert out.with_suffix(".md").read_text().count("| pillars |") == 1


def test_plus_shield_flies_one_policy_shielded_beside_itself(tmp_path):
    out = tmp_path / "s.json"
    rc = main(
        [
            "eval",
            "--policy",
            "greedy",
            "--policy",
            "greedy+shield",
            "--scene",
            "pillars",
            "--density",
            "0.2",
            "--density-scale",
            "volume",
            "--uavs",
            "2",
            "--episodes",
            "3",
            "--max-steps",
            "120",
            "--workers",
            "1",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    plain, shielded = rep["conditions"]
    assert (plain["policy"], shielded["policy"]) == ("greedy", "greedy+shield")
    assert rep["meta"]["policies"]["greedy+shield"]["shield"] is True
    assert rep["meta"]["policies"]["greedy"]["shield"] is False
    # greedy flies into the pillars; the shield turns it away from them, on the same worlds
    assert plain["collision_rate"] > 0.5
    assert shielded["vs"]["collision_diff"] < -0.3


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--policy", "nope/missing.onnx"], "nope/missing.onnx"),
        (["--policy", "magic"], "'magic'"),
        (["--policy", "greedy", "--episodes", "0"], "--episodes"),
        (["--policy", "greedy", "--sweep", "table1", "--density", "0.3"], "--density"),
        (["--policy", "greedy", "--density", "0.9"], "--density"),
        (["--policy", "greedy", "--ray", "local", "--workers", "2"], "--ray"),
    ],
)
def test_bad_input_is_one_clear_line(argv, needle, capsys):
    rc = main(["eval", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and needle in err[0] and err[0].startswith("mardpg eval: error:")


def test_policy_with_another_spec_is_rejected(tmp_path, monkeypatch, capsys):
    from mardpg_core.spec import Spec
    from mardpg_nav.commands import eval as ev

    class Other(GreedyPolicy):
        def __init__(self):
            super().__init__(Spec(range_max_m=20.0))

    monkeypatch.setattr(ev, "make_policy", lambda kind, path=None: Other())
    rc = main(["eval", "--policy", "greedy", "--episodes", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "spec" in err and len(err.strip().splitlines()) == 1


def test_folder_and_file_descriptions(tmp_path):
    from mardpg_nav.commands.eval import describe_policy

    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "actor.onnx").write_bytes(b"")
    assert describe_policy(str(tmp_path / "m")) == ("m", "onnx", str(tmp_path / "m"))
    (tmp_path / "c.pt").write_bytes(b"")
    assert describe_policy(str(tmp_path / "c.pt"))[1] == "checkpoint"
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no actor"):
        describe_policy(str(tmp_path / "empty"))


def test_two_policies_over_team_sizes_of_one_density_pool_without_clashing():
    # Table II's shape: the same density with 5 and 10 UAVs, so a world seed repeats
    pols = {
        "greedy": functools.partial(make_policy, "greedy"),
        "gap": functools.partial(make_policy, "gap"),
    }
    conds = [Condition("pillars", 0.0, 1, 0.0, 5), Condition("pillars", 0.0, 2, 0.0, 5)]
    rep = run_sweep(pols, conds, eval_seeds(0, 2), workers=1)
    assert rep["overall"]["gap"]["episodes"] == 4
    assert rep["overall"]["gap"]["vs"]["policy"] == "greedy"


def test_select_writes_the_best_checkpoint_with_the_figures_it_was_chosen_on(tmp_path, capsys):
    import shutil
    from pathlib import Path

    import torch

    from mardpg_nav.commands.eval import selection_key
    from mardpg_train.checkpoint import load_policy

    data = Path(__file__).resolve().parents[1] / "docs" / "notes" / "data"
    # two runs' kept actors of one name: the labels take the run folder
    cands = []
    for run, src in (
        ("runA", "mardpg_late50_seed1_selected_table1_u5.pt"),
        ("runB", "mardpg_rl_only_pillars_u5_d005_best.pt"),
    ):
        (tmp_path / run / "evals").mkdir(parents=True)
        cands.append(tmp_path / run / "evals" / "actors-000300.pt")
        shutil.copy(data / src, cands[-1])
    out, rep = tmp_path / "sel" / "selected.pt", tmp_path / "r.json"
    argv = ["eval", "--scene", "pillars", "--density", "0.1", "--uavs", "3", "--episodes", "3"]
    argv += ["--max-steps", "300", "--workers", "1", "--quiet", "--json", str(rep)]
    # several files after one --policy, as a shell glob gives them
    rc = main([*argv, "--policy", str(cands[0]), str(cands[1]), "--select", str(out)])
    assert rc == 0
    overall = json.loads(rep.read_text())["overall"]
    assert set(overall) == {"runA/actors-000300", "runB/actors-000300"}
    label = max(overall, key=lambda k: selection_key(overall[k]))
    assert label == "runA/actors-000300"
    chosen = cands[0]
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    assert printed.startswith(f"selected {label}: success ") and printed.endswith(str(out))
    saved, src = (torch.load(p, weights_only=False) for p in (out, chosen))
    assert set(saved) == {"meta", "actors"}
    for k, v in src["actors"].items():
        assert torch.equal(v, saved["actors"][k]), k
    sel = saved["meta"]["selection"]
    assert sel["source"] == str(chosen) and sel["candidates"] == 2 and sel["seed"] == 0
    assert sel["episodes"] == 3 and sel["success_rate"] == overall[label]["success_rate"]
    assert saved["meta"]["eval"] == src["meta"]["eval"]  # the in-run figures stay
    assert load_policy(out).actors  # a policy file, as best.pt is


def test_select_refuses_a_candidate_that_is_not_a_checkpoint(tmp_path, capsys):
    from pathlib import Path

    ckpt = Path(__file__).resolve().parents[1] / "docs/notes/data/mardpg_rl_table1_u5_best.pt"
    out = tmp_path / "s.pt"
    rc = main(["eval", "--policy", "greedy", "--policy", str(ckpt), "--select", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--select" in err[0] and "greedy" in err[0]
    assert not out.exists()
