"""Collector workers as Ray actors: the same updates as the local pool, and clear errors."""

from __future__ import annotations

import socket

import pytest
import torch

pytest.importorskip("pybullet")
ray = pytest.importorskip("ray")

from mardpg_train.config import TrainConfig  # noqa: E402
from mardpg_train.ray_collect import check_address  # noqa: E402
from mardpg_train.trainer import Trainer  # noqa: E402

TINY = dict(
    uavs=2,
    density=0.0,
    max_steps=30,
    n_envs=2,
    n_workers=1,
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


def _train(cfg, run_dir):
    with Trainer(cfg, run_dir, progress=False, tensorboard=False) as tr:
        res = tr.train()
        params = [p.detach().clone() for p in tr.learner.actors.parameters()]
        params += [p.detach().clone() for p in tr.learner.critic.parameters()]
        return res, tr.history, params


@pytest.mark.integration
def test_ray_actors_give_the_same_updates_as_the_local_pool(tmp_path):
    r1, h1, p1 = _train(TrainConfig(**TINY), tmp_path / "local")
    try:
        r2, h2, p2 = _train(TrainConfig(**TINY, ray=True), tmp_path / "ray")
    finally:
        ray.shutdown()
    assert r1["updates"] == r2["updates"] > 3
    assert h1 == h2
    for a, b in zip(p1, p2, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_unreachable_ray_address_is_a_one_line_error():
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(
        ValueError, match=rf"^--ray-address 127.0.0.1:{port}: no Ray head node"
    ) as e:
        check_address(f"127.0.0.1:{port}")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        check_address("nowhere")


def test_ray_needs_a_worker():
    with pytest.raises(ValueError, match="n_workers must be >= 1"):
        TrainConfig(**{**TINY, "n_workers": 0}, ray=True).validate()
