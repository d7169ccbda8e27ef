"""The reward audit on the real simulator: a crash never pays more than an arrival."""

import dataclasses

import pytest

from mardpg_sim.reward_audit import audit, crash_after, detour_arrive
from mardpg_sim.reward_audit import main as audit_main
from mardpg_train.config import TrainConfig


def test_crash_pays_less_than_arrival_with_the_training_reward():
    reward = TrainConfig().sim_config().reward  # the reward as the learner uses it
    res = audit(reward, TrainConfig().gamma)
    assert [t.outcome for t in res["crashes"]] == ["collided"] * 5
    assert [t.outcome for t in res["detours"]] == ["arrived"] * 4
    assert res["crash_pays_less"]
    assert res["best_crash_return"] == pytest.approx(57.49, abs=0.005)
    assert res["worst_arrival_return"] == pytest.approx(81.29, abs=0.005)


def test_crash_happens_at_the_requested_step_and_the_extras_shift_returns_by_ten():
    tc = TrainConfig()
    paper = tc.sim_config().reward.__class__()  # the paper's constants, no extras
    ours = tc.sim_config().reward
    for k in (10, 60):
        a, b = crash_after(k, paper, 0.9), crash_after(k, ours, 0.9)
        assert a.steps == b.steps == k
        assert a.ret - b.ret == pytest.approx(10.0)
    d_paper, d_ours = detour_arrive(20.0, paper, 0.9), detour_arrive(20.0, ours, 0.9)
    assert d_ours.ret - d_paper.ret == pytest.approx(10.0)


def test_a_wall_beyond_the_goal_is_refused():
    with pytest.raises(ValueError, match="beyond the goal"):
        crash_after(500, TrainConfig().sim_config().reward, 0.9)


def test_break_even_risk_of_the_discounted_objective():
    """The crash probability a return-maximising policy accepts rather than detour: pinned for
    the training reward, lowered by a larger collision penalty and, for a crash 30 steps out, by
    a longer horizon."""
    tc = TrainConfig()

    def risk(gamma, penalty, ks=(10, 30)):
        rc = dataclasses.replace(tc.sim_config().reward, collision_penalty=penalty)
        return audit(rc, gamma, ks=ks, offsets=(0.0, 10.0))["break_even_risk"]

    base = risk(tc.gamma, tc.collision_penalty)
    assert round(base[(10, 10.0)], 4) == 0.0614
    assert round(base[(30, 10.0)], 4) == 0.4847
    harsh, longer = risk(tc.gamma, -50.0), risk(0.95, tc.collision_penalty)
    assert harsh[(10, 10.0)] < base[(10, 10.0)] and harsh[(30, 10.0)] < base[(30, 10.0)]
    assert longer[(30, 10.0)] < base[(30, 10.0)]


def test_audit_cli_refuses_a_positive_collision_penalty(capsys):
    with pytest.raises(SystemExit):
        audit_main(["--collision-penalty", "5"])
    assert "--collision-penalty must be a finite value <= 0, got 5.0" in capsys.readouterr().err
