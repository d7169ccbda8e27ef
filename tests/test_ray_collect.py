"""Collector workers as Ray actors: the same updates as the local pool, and clear errors."""

from __future__ import annotations

import socket

import pytest
import torch

pytest.importorskip("pybullet")
ray = pytest.importorskip("ray")

from tiny_train import tiny_config, train_tiny  # noqa: E402

from mardpg_train.ray_collect import check_address  # noqa: E402


@pytest.mark.integration
def test_ray_actors_give_the_same_updates_as_the_local_pool(tmp_path):
    r1, h1, p1, _ = train_tiny(tiny_config(n_workers=1), tmp_path / "local")
    try:
        r2, h2, p2, _ = train_tiny(tiny_config(n_workers=1, ray=True), tmp_path / "ray")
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
        tiny_config(n_workers=0, ray=True).validate()
