"""The collector's numpy actor: the torch ActorGroup's step to float32 rounding, and the same
transitions from the collector on the real simulator for the same seeds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mardpg_core.spec import DEFAULT_SPEC
from mardpg_train.networks import ActorGroup
from mardpg_train.np_actor import NumpyActorGroup


def _group(n_agents, sharing, recurrent, hidden=16, seed=0):
    """An ActorGroup with every weight far from its init (a non-trivial policy)."""
    torch.manual_seed(seed)
    g = ActorGroup(DEFAULT_SPEC, n_agents, sharing, hidden, recurrent).requires_grad_(False)
    for p in g.parameters():
        p.add_(0.5 * torch.randn_like(p))
    return g


@pytest.mark.parametrize(
    "n_agents,team,sharing,recurrent",
    [
        (3, 3, "lower", True),
        (3, 3, "full", True),
        (3, 3, "none", False),
        (3, 3, "lower", False),
        (2, 5, "none", True),  # agents 0, 2, 4 fly actor 0 and 1, 3 actor 1
        (4, 2, "lower", True),  # a team smaller than the group
    ],
)
def test_numpy_step_equals_torch_step(n_agents, team, sharing, recurrent):
    g = _group(n_agents, sharing, recurrent)
    na = NumpyActorGroup(DEFAULT_SPEC, n_agents, sharing, 16, recurrent)
    na.load_state_dict(g.state_dict())
    rng = np.random.default_rng(1)
    obs = rng.random((7, team, DEFAULT_SPEC.obs_dim), dtype=np.float32)
    h, c = (rng.normal(size=(7, team, 16)).astype(np.float32) for _ in range(2))
    with torch.inference_mode():
        st = (torch.from_numpy(h), torch.from_numpy(c)) if recurrent else None
        a_t, st = g.step(torch.from_numpy(obs), st)
    a, h2, c2 = na.step(obs, h, c)
    assert a.dtype == np.float32 and a.shape == (7, team, 2)
    assert np.abs(a).max() > 0.3  # a policy that actually steers, not ~0 everywhere
    np.testing.assert_allclose(a, a_t.numpy(), rtol=0, atol=2e-6)
    if recurrent:
        np.testing.assert_allclose(h2, st[0].numpy(), rtol=0, atol=2e-6)
        np.testing.assert_allclose(c2, st[1].numpy(), rtol=0, atol=5e-6)
    else:
        assert h2 is h and c2 is c


def test_numpy_step_rejects_unknown_sharing():
    with pytest.raises(ValueError, match="sharing"):
        NumpyActorGroup(DEFAULT_SPEC, 2, "some")


pytest.importorskip("pybullet")

from tiny_train import tiny_config  # noqa: E402

from mardpg_train.collect import Collector  # noqa: E402


def _collect(cfg, actors, backend, rounds, vec):
    col = Collector(cfg, cfg.sim_config(), actor=backend)
    episodes, stats = [], []
    try:
        for _ in range(rounds):
            col.start(vec, 0.3, actors)
            eps, st = col.wait()
            episodes += eps
            stats += st
        open_eps = col.state_dict()
        counters = col.counters()
    finally:
        col.close()
    # the bench's diagnostics count what was collected: flying UAVs stepped, episodes finished
    flying = sum(int(e.active.sum()) for e in episodes)
    flying += sum(int(np.sum(b["active"])) for w in open_eps for b in w["bufs"])
    assert (counters["agent_steps"], counters["episodes"]) == (flying, len(episodes))
    assert counters["env_steps"] == rounds * vec * cfg.n_envs
    return episodes, stats, open_eps


# (algo, density, weight seed): policies whose episodes mix crashes with time-outs
@pytest.mark.parametrize("algo,density,seed", [("mardpg", 0.3, 3), ("maddpg", 0.5, 5)])
def test_collector_numpy_actor_gives_the_torch_actors_transitions(algo, density, seed):
    cfg = tiny_config(algo=algo, density=density, max_steps=40, uavs=2, n_envs=2)
    actors = _group(2, "lower", cfg.recurrent, hidden=cfg.actor_hidden, seed=seed)
    ref = _collect(cfg, actors, "torch", rounds=3, vec=25)
    out = _collect(cfg, actors, "numpy", rounds=3, vec=25)
    (eps_t, st_t, open_t), (eps_n, st_n, open_n) = ref, out
    assert len(eps_t) >= 2 and len(eps_n) == len(eps_t)
    outcomes = np.concatenate([s["outcome"] for s in st_t])
    assert (outcomes == 2).any() and (outcomes != 2).any()  # crashes and others: a real mix
    for a, b, sa, sb in zip(eps_t, eps_n, st_t, st_n, strict=True):
        assert (sa["seed"], sa["env"], sa["length"]) == (sb["seed"], sb["env"], sb["length"])
        np.testing.assert_array_equal(sa["outcome"], sb["outcome"])
        np.testing.assert_array_equal(a.term, b.term)
        np.testing.assert_array_equal(a.active, b.active)
        np.testing.assert_allclose(b.act, a.act, rtol=0, atol=5e-5)
        np.testing.assert_allclose(b.obs, a.obs, rtol=0, atol=1e-4)
        np.testing.assert_allclose(b.rew, a.rew, rtol=1e-4, atol=1e-4)
        if cfg.recurrent:
            assert np.abs(a.h).max() > 0.05  # the stored LSTM states are not all zero
            np.testing.assert_allclose(b.h, a.h, rtol=1e-4, atol=5e-5)
            np.testing.assert_allclose(b.c, a.c, rtol=1e-4, atol=5e-5)
        else:
            assert a.h is None and b.h is None
    # the open episodes at the end of the run, too
    for wa, wb in zip(open_t, open_n, strict=True):
        np.testing.assert_array_equal(wa["ep_idx"], wb["ep_idx"])
        np.testing.assert_allclose(wb["obs"], wa["obs"], rtol=0, atol=1e-4)
        np.testing.assert_allclose(wb["h"], wa["h"], rtol=1e-4, atol=5e-5)
        assert wa["rng"] == wb["rng"]  # the same noise draws


def test_collector_rejects_unknown_actor_backend():
    with pytest.raises(ValueError, match="collector actor 'jax'"):
        Collector(tiny_config(), tiny_config().sim_config(), actor="jax")


@pytest.mark.parametrize("flag", ["--update-every", "--torch-threads"])
def test_bench_train_bad_count_is_one_line(capsys, flag):
    from mardpg_nav.cli import main as cli_main

    assert cli_main(["bench", "train", flag, "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0] and ">= 1" in err[0]


@pytest.mark.parametrize(
    "n_agents,team,sharing,recurrent",
    [(2, 5, "lower", True), (1, 3, "full", True), (3, 3, "none", False)],
)
def test_numpy_policy_flies_as_the_torch_policy(n_agents, team, sharing, recurrent):
    """What `mardpg eval --policy RUN.pt` and the trainer's evaluations fly: the torch
    policy's actions, memory and i % k assignment, to float32 rounding, over 30 steps."""
    from mardpg_train.policy import NumpyPolicy, TorchPolicy

    g = _group(n_agents, sharing, recurrent)
    ref, pol = TorchPolicy(list(g.actors)), NumpyPolicy(list(g.actors))
    rng = np.random.default_rng(3)
    for _episode in range(2):  # the second checks that reset clears the state
        ref.reset(n_uavs=team)
        pol.reset(n_uavs=team)
        for _ in range(30):
            obs = rng.random((team, DEFAULT_SPEC.obs_dim), dtype=np.float32)
            a_ref, a = ref.act(obs), pol.act(obs)
            assert a.shape == (team, 2) and a.dtype == np.float32
            np.testing.assert_allclose(a, a_ref, rtol=0, atol=2e-6)
    if recurrent:  # memory is carried: the same observation twice gives two actions
        pol.reset(n_uavs=team)
        assert not np.allclose(pol.act(obs), pol.act(obs))
    with pytest.raises(ValueError, match=r"obs must have shape \(n_uavs, 30\)"):
        pol.act(np.zeros((team, 29), np.float32))
