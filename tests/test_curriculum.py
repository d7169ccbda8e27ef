"""Curriculum over team size and density: schedule, advancement rule, slots, exact resume."""

from __future__ import annotations

import pytest
import torch

from mardpg_train.config import TrainConfig
from mardpg_train.curriculum import Stage, next_stage, parse_schedule, stage_slots


def test_schedule_parses_and_ends_at_the_target():
    assert parse_schedule("1:0.0, 3:0.05,5:0.2", 5, 0.2) == [
        Stage(1, 0.0),
        Stage(3, 0.05),
        Stage(5, 0.2),
    ]
    assert parse_schedule("", 5, 0.2) == [Stage(5, 0.2)]
    # a stage before the target may carry its own collision extra; the target's is the run's
    st = parse_schedule("1:0.0:-10,5:0.1,5:0.3", 5, 0.3)
    assert st == [Stage(1, 0.0, -10.0), Stage(5, 0.1), Stage(5, 0.3)]
    assert [str(s) for s in st] == ["1:0:-10", "5:0.1", "5:0.3"]


@pytest.mark.parametrize(
    "spec, msg",
    [
        ("1:0.0,x", r"stage 2 'x' is not UAVS:DENSITY"),
        ("1-0.0,5:0.2", r"stage 1 '1-0.0' is not UAVS:DENSITY"),
        ("7:0.0,5:0.2", r"stage 1 has 7 UAVs; expected 1 to --uavs 5"),
        ("1:0.9,5:0.2", r"stage 1 density 0.9 is outside"),
        ("1:0.0,3:0.2", r"the last stage must be the run's target 5:0.2"),
        ("1:0.0:5,5:0.2", r"stage 1 collision extra 5 must be <= 0"),
        ("1:0.0:nan,5:0.2", r"stage 1 collision extra nan must be <= 0"),
        ("1:0.0:-1:2,5:0.2", r"stage 1 '1:0.0:-1:2' is not UAVS:DENSITY or UAVS:DENSITY:COLLISION"),
        ("1:0.0,5:0.2:-50", r"the last stage is the target, whose collision extra is"),
    ],
)
def test_bad_schedules_are_one_line_errors(spec, msg):
    with pytest.raises(ValueError, match=msg) as e:
        TrainConfig(uavs=5, density=0.2, curriculum=spec).validate()
    assert "\n" not in str(e.value)


def test_advancement_rule():
    assert next_stage(0, 3, 0.8, 0.8) == 1  # reaching the threshold advances one stage
    assert next_stage(0, 3, 0.79, 0.8) == 0
    assert next_stage(1, 3, 1.0, 0.8) == 2
    assert next_stage(2, 3, 1.0, 0.8) == 2  # never past the last stage
    assert next_stage(0, 3, None, 0.8) == 0  # no evaluation result, no change


def test_slots_rotate_over_every_agent():
    assert stage_slots(5, 5, 3).tolist() == [0, 1, 2, 3, 4]
    seen = {tuple(stage_slots(2, 5, e).tolist()) for e in range(5)}
    assert seen == {(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)}


pytest.importorskip("pybullet")

from tiny_train import TINY as _TINY  # noqa: E402
from tiny_train import train_tiny  # noqa: E402

from mardpg_train.collect import CollectorCore  # noqa: E402
from mardpg_train.trainer import Trainer  # noqa: E402

TINY = dict(_TINY, uavs=3, curriculum="1:0.0,3:0.0")


def test_a_stage_with_its_own_collision_extra_pays_it_and_the_target_pays_the_runs():
    cfg = TrainConfig(**dict(TINY, curriculum="1:0.0:-10,3:0.0", collision_penalty=-50.0))
    core = CollectorCore(cfg.to_dict(), cfg.sim_config(), [0], 1, 0)
    try:
        stage0, target = core._sim_for(0), core._sim_for(1)
        assert stage0.config.reward.collision_penalty == -10.0 and stage0.n_uavs == 1
        assert target.config.reward.collision_penalty == -50.0 and target.n_uavs == 3
        assert stage0.config.reward.arrival_bonus == target.config.reward.arrival_bonus == 10.0
        stage0.close()
        target.close()
    finally:
        core.close()


def test_a_small_stage_flies_some_slots_and_leaves_the_others_empty():
    cfg = TrainConfig(**TINY)
    core = CollectorCore(cfg.to_dict(), cfg.sim_config(), [0, 1], 2, 0)
    try:
        assert core.active.sum(axis=1).tolist() == [1, 1]
        eps, stats, _ = core.collect(40, 0.3, None, stage=0)
        assert eps, "episodes of 30 steps finish within 40 steps"
        for ep, st in zip(eps, stats, strict=True):
            flying = ep.active.any(axis=0)
            assert flying.sum() == 1  # one UAV in one of the three slots
            assert not ep.obs[:, ~flying].any() and not ep.act[:, ~flying].any()
            assert st["outcome"].shape == (1,) and st["stage"] == 0
        # episodes that start from now on are of the new stage: all three slots; the open
        # ones finish at the stage they started in
        eps, stats, _ = core.collect(40, 0.3, None, stage=1)
        assert {st["stage"] for st in stats} == {0}
        eps, stats, _ = core.collect(40, 0.3, None, stage=1)
        assert {st["stage"] for st in stats} == {1}
        assert all(ep.active[0].all() for ep in eps)
    finally:
        core.close()


class _StubTrainer(Trainer):
    """Evaluations score 1.0 from update 8 on: the stage advances there (no simulator eval)."""

    def evaluate(self):
        ok = self.learner.n_updates >= 8
        row = {"success_rate": 1.0 if ok else 0.0, "mean_reward": 0.0}
        self.last_eval = row
        self.stage = next_stage(
            self.stage, len(self.stages), row["success_rate"], self.cfg.curriculum_threshold
        )
        self.__dict__.setdefault("stages_seen", []).append(self.stage)
        return row


def _train(cfg, run_dir, resume=False):
    res, history, params, tr = train_tiny(cfg, run_dir, resume, trainer_cls=_StubTrainer)
    return res, history, params, tr.stages_seen, tr.stage


def test_curriculum_advances_and_resume_is_exact(tmp_path):
    full = TrainConfig(**{**TINY, "eval_every": 2, "total_steps": 400})
    _, h_full, p_full, seen, stage = _train(full, tmp_path / "full")
    assert seen[0] == 0 and stage == 1  # advanced on the stub's evaluation
    half = TrainConfig(**{**TINY, "eval_every": 2, "total_steps": 240})
    _, h_a, _, _, stage_a = _train(half, tmp_path / "part")
    _, h_b, p_res, _, _ = _train(full, tmp_path / "part", resume=True)
    assert stage_a == 1
    assert h_a + h_b == h_full
    for a, b in zip(p_res, p_full, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_resume_with_another_schedule_is_refused(tmp_path):
    cfg = TrainConfig(**{**TINY, "total_steps": 120})
    with Trainer(cfg, tmp_path / "r", progress=False, tensorboard=False) as tr:
        tr.train()
    other = TrainConfig(**{**TINY, "curriculum": "2:0.0,3:0.0"})
    with pytest.raises(ValueError, match="settings differ from the saved run: curriculum"):
        Trainer(other, tmp_path / "r", resume=True, progress=False, tensorboard=False)


class _UntilAdvance(Trainer):
    """The real trainer, stopped at its first curriculum advance."""

    advanced_at = None

    def _budget_left(self) -> bool:
        return self.stage == 0 and super()._budget_left()

    def evaluate(self) -> dict:
        stage = self.stage
        row = super().evaluate()
        if self.stage != stage:
            self.advanced_at = row
        return row


@pytest.mark.slow
def test_first_stage_of_a_curriculum_reaches_its_threshold_on_the_real_simulator(tmp_path):
    """The recipe's first stage (1 UAV of the team, empty world) for a 2-UAV team passes its
    0.8 held-out threshold within the budget (measured in docs/TRAINING.md, "Tests")."""
    cfg = TrainConfig(
        algo="mardpg",
        scene="all",
        uavs=2,
        density=0.1,
        curriculum="1:0.0,2:0.1",
        curriculum_threshold=0.8,
        max_steps=200,
        n_envs=4,
        n_workers=1,
        learning_starts=1000,
        eval_every=150,
        eval_episodes=8,
        checkpoint_every=10**6,
        log_every=50,
        updates_per_round=3,
        wall_minutes=15,
    )
    torch.set_num_threads(1)
    with _UntilAdvance(cfg, tmp_path / "run", progress=False, tensorboard=False) as tr:
        tr.train()
        assert tr.stage == 1, tr.last_eval
        assert tr.advanced_at["success_rate"] >= 0.8
        row = tr.advanced_at
        print(f"stage 1 passed at {row['updates']} updates, {row['wall_s']:.0f} s")
