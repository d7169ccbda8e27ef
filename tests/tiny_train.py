"""A tiny training run on the real simulator, shared by the trainer tests."""

from __future__ import annotations

from mardpg_train.config import TrainConfig
from mardpg_train.trainer import Trainer

TINY = dict(
    uavs=2,
    density=0.0,
    max_steps=30,
    n_envs=2,
    n_workers=0,
    total_steps=240,
    learning_starts=60,
    batch_size=4,
    window=6,
    burn_in=2,
    actor_hidden=8,
    critic_hidden=8,
    update_every=20,
    eval_every=0,
    checkpoint_every=1000,
    log_every=2,
    wall_minutes=0,
    buffer_capacity=600,
)


def tiny_config(**kw) -> TrainConfig:
    """:data:`TINY` with ``kw`` on top."""
    return TrainConfig(**{**TINY, **kw})


def train_tiny(cfg: TrainConfig, run_dir, resume: bool = False, trainer_cls=Trainer):
    """Train ``cfg`` into ``run_dir``: (result, per-update losses, actor + critic parameters,
    the trainer after it closed)."""
    with trainer_cls(cfg, run_dir, resume=resume, progress=False, tensorboard=False) as tr:
        res = tr.train()
        params = [p.detach().clone() for p in tr.learner.actors.parameters()]
        params += [p.detach().clone() for p in tr.learner.critic.parameters()]
    return res, tr.history, params, tr
