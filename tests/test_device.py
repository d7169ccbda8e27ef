"""--device selection of the learner."""

import pytest
import torch

from mardpg_train.config import TrainConfig
from mardpg_train.learner import Learner, resolve_device


def test_auto_picks_cuda_only_when_torch_sees_one(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("cpu") == torch.device("cpu")


def test_cuda_without_a_gpu_is_a_one_line_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"^--device cuda: torch sees no CUDA device") as e:
        resolve_device("cuda")
    assert "\n" not in str(e.value)


def test_unknown_device_is_refused_by_the_config():
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        TrainConfig(device="tpu").validate()


def test_cpu_and_auto_learners_are_identical_on_a_cpu_machine(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    a = Learner(TrainConfig(uavs=2, device="cpu"))
    b = Learner(TrainConfig(uavs=2, device="auto"))
    assert a.device == b.device == torch.device("cpu")
    for (ka, va), (kb, vb) in zip(
        a.state_dict()["actors"].items(), b.state_dict()["actors"].items()
    ):
        assert ka == kb and torch.equal(va, vb)
    # on the CPU the evaluation policy is the learner's own actors, not a copy
    assert a.actors_cpu() is a.actors
    assert all(v.device.type == "cpu" for v in a.actor_state_cpu().values())
