"""Unit tests of mardpg_train on synthetic data: replay shapes/masks, hidden state, critics,
determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mardpg_core.spec import DEFAULT_SPEC
from mardpg_train.config import TrainConfig
from mardpg_train.learner import Learner
from mardpg_train.networks import Actor, ActorGroup, Critic
from mardpg_train.replay import Episode, EpisodeReplay

OBS = DEFAULT_SPEC.obs_dim


def _episode(rng, length, n, hs, active_until=None):
    active = np.ones((length, n), bool)
    term = np.zeros((length, n), bool)
    if active_until is not None:
        for i, u in enumerate(active_until):
            active[u + 1 :, i] = False
            term[u, i] = True
    h = rng.normal(size=(length, n, hs)).astype(np.float32) if hs else None
    c = rng.normal(size=(length, n, hs)).astype(np.float32) if hs else None
    act = rng.uniform(-1, 1, (length, n, 2)).astype(np.float32) * active[..., None]
    return Episode(
        rng.random((length + 1, n, OBS), dtype=np.float32),
        act,
        rng.normal(size=(length, n)).astype(np.float32) * active,
        term,
        active,
        h,
        c,
    )


def _cfg(algo="mardpg", **kw):
    base = dict(
        algo=algo,
        uavs=3,
        density_scale="volume",
        sharing="full" if algo == "rdpg" else "lower",
        actor_hidden=16,
        critic_hidden=16,
        batch_size=8,
        window=6,
        burn_in=3,
        max_steps=30,
        buffer_capacity=300,
    )
    base.update(kw)
    return TrainConfig(**base)


def _replay(cfg, rng, episodes=6):
    hs = cfg.actor_hidden if cfg.recurrent else 0
    rp = EpisodeReplay(cfg.buffer_capacity, cfg.max_steps, cfg.uavs, OBS, 2, hs)
    for _ in range(episodes):
        ln = int(rng.integers(4, cfg.max_steps + 1))
        rp.add(_episode(rng, ln, cfg.uavs, hs, active_until=rng.integers(0, ln, cfg.uavs)))
    return rp


# ---------------------------------------------------------------------- replay
def test_replay_shapes_and_masks():
    rng = np.random.default_rng(0)
    rp = EpisodeReplay(100, 20, 2, OBS, 2, 4)
    assert rp.n_slots == 5 and rp.obs.shape == (5, 21, 2, OBS) and rp.h.shape == (5, 20, 2, 4)
    ep = _episode(rng, 10, 2, 4, active_until=[3, 9])
    rp.add(ep)
    b = rp.sample(16, window=5, burn_in=2, rng=rng)
    assert b.obs.shape == (16, 8, 2, OBS) and b.act.shape == (16, 7, 2, 2)
    assert b.prev_act.shape == (16, 8, 2, 2) and b.h0.shape == (16, 2, 4)
    assert b.valid.shape == b.rew.shape == b.term.shape == (16, 7, 2) and b.loss_mask.shape == (
        16,
        7,
    )
    # agent 0 stops after step 3: never valid later; its terminal step is flagged
    v = b.valid.numpy()
    assert v.sum() > 0 and set(np.unique(v)) <= {0.0, 1.0}
    # reconstruct absolute steps from the stored obs to check validity exactly
    for k in range(16):
        t0 = int(np.flatnonzero((rp.obs[0, :11, 0] == b.obs[k, 0, 0].numpy()).all(-1))[0])
        for j in range(7):
            t = t0 + j
            assert v[k, j, 0] == float(t < 10 and t <= 3)
            assert v[k, j, 1] == float(t < 10)
            if t < 10:
                np.testing.assert_array_equal(b.act[k, j].numpy(), ep.act[t])
                want_prev = ep.act[t - 1] if t >= 1 else np.zeros((2, 2))
                np.testing.assert_array_equal(b.prev_act[k, j].numpy(), want_prev)
            else:
                assert not b.act[k, j].any() and not b.rew[k, j].any()
        # window at the episode start trains every step; later windows skip the burn-in
        lm = b.loss_mask[k].numpy()
        assert lm.all() if t0 == 0 else (not lm[:2].any() and lm[2:].all())  # burn-in = 2
        np.testing.assert_array_equal(
            b.h0[k].numpy(), ep.h[t0].astype(np.float16).astype(np.float32)
        )


def test_replay_ring_and_capacity(tmp_path):
    rng = np.random.default_rng(1)
    rp = EpisodeReplay(60, 20, 1, OBS, 2, 0)
    for ln in (5, 6, 7, 8):
        rp.add(_episode(rng, ln, 1, 0))
    assert len(rp) == 3 and rp.ptr == 1 and sorted(rp.length.tolist()) == [6, 7, 8]
    assert rp.n_transitions == 21 <= 60
    rp.save(str(tmp_path / "r.npz"))
    rp2 = EpisodeReplay(60, 20, 1, OBS, 2, 0)
    rp2.load(str(tmp_path / "r.npz"))
    np.testing.assert_array_equal(rp2.obs, rp.obs)
    assert (rp2.ptr, rp2.size) == (rp.ptr, rp.size)
    with pytest.raises(ValueError):
        rp.add(_episode(rng, 21, 1, 0))
    with pytest.raises(ValueError):
        EpisodeReplay(10, 20, 1, OBS)


# ---------------------------------------------------------------------- networks
def test_actor_interface_and_hidden_state():
    torch.manual_seed(0)
    a = Actor(DEFAULT_SPEC, hidden_size=8, recurrent=True)
    obs = torch.rand(2, 5, OBS)
    act, (h, c) = a(obs)
    assert act.shape == (2, 5, 2) and h.shape == c.shape == (1, 2, 8) and act.abs().max() <= 1
    # stepping one at a time carries the same state as the sequence
    hh, cc = a.initial_state(2)
    for t in range(5):
        at, hh, cc = a.step(obs[:, t], hh, cc)
        torch.testing.assert_close(at, act[:, t])
    # burn-in: continuing from the carried state equals running the whole sequence
    _, st = a(obs[:, :3])
    tail, _ = a(obs[:, 3:], st)
    torch.testing.assert_close(tail, act[:, 3:])
    # reset at episode start: zero state == no state
    torch.testing.assert_close(a(obs, a.initial_state(2))[0], act)
    ff = Actor(DEFAULT_SPEC, hidden_size=8, recurrent=False)
    x, h2, c2 = ff.step(obs[:, 0], None, None)
    assert x.shape == (2, 2) and h2 is None and not ff.recurrent


@pytest.mark.parametrize("sharing,k", [("lower", 3), ("full", 1), ("none", 3)])
def test_actor_group_sharing(sharing, k):
    g = ActorGroup(DEFAULT_SPEC, 3, sharing, hidden_size=8)
    assert g.k == k
    enc = {id(a.encoder) for a in g.actors}
    assert len(enc) == (1 if sharing in ("lower", "full") else 3)
    obs = torch.rand(2, 4, 3, OBS)
    act, (h, c) = g(obs)
    assert act.shape == (2, 4, 3, 2) and h.shape == (2, 3, 8)
    # agent i is driven by actor i % k from its own observation only
    for i in range(3):
        ai, _ = g.actors[i % k](obs[:, :, i])
        torch.testing.assert_close(act[:, :, i], ai)


def test_centralized_critic_sees_all_agents_local_sees_one():
    torch.manual_seed(0)
    n = 3
    obs = torch.rand(2, 5, n, OBS)
    prev = torch.rand(2, 5, n, 2)
    act = torch.rand(2, 5, n, 2)
    cen = Critic(DEFAULT_SPEC, n, centralized=True, recurrent=True, hidden_size=16)
    loc = Critic(DEFAULT_SPEC, n, centralized=False, recurrent=True, hidden_size=16)
    q_c = cen.q(cen.trunk(obs, prev), act)
    q_l = loc.q(loc.trunk(obs, prev), act)
    assert q_c.shape == q_l.shape == (2, 5, n)
    obs2, act2 = obs.clone(), act.clone()
    obs2[:, :, 2] += 1.0
    act2[:, :, 2] -= 0.5
    dq_c = (cen.q(cen.trunk(obs2, prev), act2) - q_c).abs()
    dq_l = (loc.q(loc.trunk(obs2, prev), act2) - q_l).abs()
    assert dq_c[..., 0].min() > 0  # agent 0's centralized Q depends on agent 2
    assert torch.all(dq_l[..., :2] == 0) and dq_l[..., 2].min() > 0  # local Q: own agent only
    # q_policy: agent i's own action replaced, others kept (eq. 11)
    pi = torch.rand(2, 5, n, 2)
    qp = cen.q_policy(cen.trunk(obs, prev), act, pi)
    for i in range(n):
        mixed = act.clone()
        mixed[:, :, i] = pi[:, :, i]
        torch.testing.assert_close(qp[..., i], cen.q(cen.trunk(obs, prev), mixed)[..., i])
    with pytest.raises(ValueError):
        cen.trunk(torch.rand(1, 2, n + 1, OBS), torch.rand(1, 2, n + 1, 2))


# ---------------------------------------------------------------------- learner
@pytest.mark.parametrize("algo", ["mardpg", "maddpg", "rdpg"])
def test_update_runs_and_is_deterministic(algo):
    cfg = _cfg(algo)
    outs = []
    for _ in range(2):
        rng = np.random.default_rng(3)
        rp = _replay(cfg, rng)
        ln = Learner(cfg)
        hist = [
            ln.update(rp.sample(cfg.batch_size, cfg.window, cfg.burn_in, ln.rng)) for _ in range(3)
        ]
        outs.append((hist, [p.detach().clone() for p in ln.actors.parameters()]))
    assert outs[0][0] == outs[1][0]
    for a, b in zip(outs[0][1], outs[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert all(np.isfinite(list(h.values())).all() for h in outs[0][0])


def test_learner_state_roundtrip():
    cfg = _cfg()
    rng = np.random.default_rng(0)
    rp = _replay(cfg, rng)
    a = Learner(cfg)
    a.update(rp.sample(8, 6, 3, a.rng))
    b = Learner(cfg, seed=99)
    b.load_state_dict(a.state_dict())
    ra, rb = a.update(rp.sample(8, 6, 3, a.rng)), b.update(rp.sample(8, 6, 3, b.rng))
    assert ra == rb


def test_bad_configs():
    with pytest.raises(ValueError, match="unknown algorithm"):
        TrainConfig(algo="ppo").validate()
    with pytest.raises(ValueError, match="positive"):
        TrainConfig(uavs=0).validate()
    with pytest.raises(ValueError, match="sharing"):
        TrainConfig(algo="rdpg", sharing="lower").validate()
    with pytest.raises(ValueError, match="buffer_capacity"):
        TrainConfig(buffer_capacity=10).validate()
    with pytest.raises(ValueError, match="n_workers"):
        TrainConfig(n_envs=1, n_workers=2).validate()
    with pytest.raises(ValueError, match="action_reg"):
        TrainConfig(action_reg=-1.0).validate()
    with pytest.raises(ValueError, match="n_step"):
        TrainConfig(n_step=0).validate()


@pytest.mark.parametrize("algo", ["mardpg", "maddpg", "rdpg"])
def test_learning_threshold_bandit(algo):
    """Fast learning test: on a contextual bandit (reward -(a - f(obs))^2, terminal every step)
    the actor must get within half the error of the zero policy on a small update budget."""
    cfg = _cfg(
        algo,
        uavs=2,
        actor_hidden=16,
        critic_hidden=32,
        batch_size=16,
        window=4,
        burn_in=1,
        max_steps=20,
        buffer_capacity=4000,
        tau=0.05,
        lr_actor=3e-3,
        lr_critic=3e-3,
    )
    torch.set_num_threads(1)
    learner = Learner(cfg)
    rng = np.random.default_rng(0)
    hs = cfg.actor_hidden if cfg.recurrent else 0
    rp = EpisodeReplay(cfg.buffer_capacity, 20, 2, OBS, 2, hs)

    def target(o):
        return np.stack([o[..., 28], -o[..., 29]], -1) * 0.8

    for _ in range(200):
        obs = rng.uniform(-1, 1, (21, 2, OBS)).astype(np.float32)
        act = rng.uniform(-1, 1, (20, 2, 2)).astype(np.float32)
        rew = -((act - target(obs[:20])) ** 2).sum(-1)
        h = np.zeros((20, 2, hs), np.float32) if hs else None
        rp.add(
            Episode(
                obs,
                act,
                rew.astype(np.float32),
                np.ones((20, 2), bool),
                np.ones((20, 2), bool),
                h,
                h,
            )
        )
    for _ in range(1000):
        learner.update(rp.sample(16, 4, 1, learner.rng))
    obs = rng.uniform(-1, 1, (64, 1, 2, OBS)).astype(np.float32)
    with torch.no_grad():
        a, _ = learner.actors(torch.from_numpy(obs))
    err = float(((a.numpy() - target(obs)) ** 2).mean())
    assert err < 0.5 * float((target(obs) ** 2).mean()), (err, float((target(obs) ** 2).mean()))


# ---------------------------------------------------------------------- stabilisers
def test_n_step_target_matches_reference():
    """n-step target stops at a terminal (no bootstrap), at a time-limit end (bootstrap) and at
    the window end; n = 1 is eq. (13)."""
    from mardpg_train.learner import n_step_target
    from mardpg_train.replay import Batch

    b_, w, n, g = 3, 7, 2, 0.9
    gen = torch.Generator().manual_seed(0)
    rew, q = torch.randn(b_, w, n, generator=gen), torch.randn(b_, w, n, generator=gen)
    term, nxt = torch.zeros(b_, w, n), torch.ones(b_, w, n)
    term[0, 3, 0], nxt[0, 3:, 0] = 1.0, 0.0  # agent 0 of window 0 terminates at step 3
    nxt[1, 4:, 1] = 0.0  # agent 1 of window 1 is truncated (trapped) at step 4
    batch = Batch(None, None, None, rew, term, torch.ones(b_, w, n), nxt, None, None, None)
    torch.testing.assert_close(n_step_target(batch, q, g, 1), rew + g * (1 - term) * q)
    ref = torch.zeros_like(rew)
    for i in range(b_):
        for t in range(w):
            for j in range(n):
                acc, d = 0.0, 1.0
                for k in range(3):
                    s = t + k
                    acc += d * rew[i, s, j]
                    if k == 2 or s == w - 1 or nxt[i, s, j] == 0:
                        acc += d * g * (1 - term[i, s, j]) * q[i, s, j]
                        break
                    d *= g
                ref[i, t, j] = acc
    torch.testing.assert_close(n_step_target(batch, q, g, 3), ref)


def test_actor_starts_near_zero_action():
    """DDPG final-layer init: the untrained policy flies ~straight (no random turn/climb bias)."""
    g = ActorGroup(DEFAULT_SPEC, 3, "lower", hidden_size=16)
    a, _ = g(torch.rand(4, 5, 3, OBS) * 2 - 1)
    assert float(a.detach().abs().max()) < 0.05


def test_action_reg_shrinks_pre_tanh_and_policy_delay_skips_actor():
    cfg = _cfg(action_reg=5.0, lr_actor=1e-2)
    rp = _replay(cfg, np.random.default_rng(0))
    ln = Learner(cfg)
    with torch.no_grad():  # start saturated
        for a in ln.actors.actors:
            a.head[-1].bias.fill_(3.0)
    first = ln.update(rp.sample(8, 6, 3, ln.rng))["pre_tanh_abs"]
    for _ in range(60):
        last = ln.update(rp.sample(8, 6, 3, ln.rng))
    assert last["pre_tanh_abs"] < 0.5 * first and last["action_saturated"] < 1.0

    ln = Learner(_cfg(policy_delay=2, target_noise=0.2))
    before = [p.detach().clone() for p in ln.actors.parameters()]
    ln.update(rp.sample(8, 6, 3, ln.rng))  # update 0 trains the actor
    mid = [p.detach().clone() for p in ln.actors.parameters()]
    ln.update(rp.sample(8, 6, 3, ln.rng))  # update 1 does not
    after = [p.detach().clone() for p in ln.actors.parameters()]
    assert any(not torch.equal(x, y) for x, y in zip(before, mid, strict=True))
    assert all(torch.equal(x, y) for x, y in zip(mid, after, strict=True))


def test_bc_weight_decays_and_pulls_the_actor_to_the_expert():
    """Demonstration guidance: labels come from the ray-gap expert on the replayed obs."""
    from mardpg_sim.baselines.gap import GapPolicy, expert_actions

    cfg = _cfg(bc_weight=20.0, bc_weight_end=2.0, bc_decay_updates=50, lr_actor=3e-3)
    rp = _replay(cfg, np.random.default_rng(1))
    ln = Learner(cfg)
    assert ln.bc_weight() == pytest.approx(20.0)
    b = rp.sample(8, 6, 3, ln.rng)
    labels = ln.expert_labels(b.obs)
    assert labels.shape == (*b.obs.shape[:-1], 2)
    ref = expert_actions(b.obs.reshape(-1, OBS).double().numpy(), GapPolicy())
    np.testing.assert_allclose(labels.reshape(-1, 2).numpy(), ref, atol=1e-6)
    first = ln.update(b)["bc_loss"]
    for _ in range(120):
        last = ln.update(rp.sample(8, 6, 3, ln.rng))
    assert last["bc_weight"] == pytest.approx(2.0)  # decayed to the end value and held
    assert last["bc_loss"] < 0.5 * first
    assert Learner(_cfg()).bc_weight() == 0.0  # off by default: the paper's MARDPG


def test_retired_options_load_at_their_old_default_and_are_refused_otherwise():
    """Configs and checkpoints of older builds name options that left the product (the stored-
    label experts, the gap base under the actor, the Q-filter, correlated exploration noise): at
    their old defaults they are dropped; set to anything else, loading stops with one sentence
    naming the option."""
    from mardpg_train.checkpoint import build_group
    from mardpg_train.config import RETIRED

    old = dict(_cfg().to_dict(), **RETIRED)
    assert TrainConfig.from_dict(old) == TrainConfig.from_dict(_cfg().to_dict())
    for name, value in (
        ("expert", "oracle"),
        ("actor_base", "gap"),
        ("bc_q_filter", True),
        ("noise_type", "ar1"),
        ("noise_corr", 0.5),
        ("scene_weights", "rings:2"),
    ):
        with pytest.raises(ValueError, match=f"sets {name}=.*retired"):
            TrainConfig.from_dict(dict(old, **{name: value}))
    meta = {
        "spec_json": DEFAULT_SPEC.to_json(),
        "n_agents": 2,
        "sharing": "lower",
        "hidden_size": 8,
        "recurrent": True,
        "conv_channels": 2,
        "enc_dim": 2,
    }
    assert build_group(dict(meta, actor_base="none")).k == 2
    with pytest.raises(ValueError, match="checkpoint sets actor_base='gap'"):
        build_group(dict(meta, actor_base="gap"))


def test_renamed_fields_load_under_their_current_name():
    """Saved configs name the rangefinder noise ``noise_sigma``; it loads as ``range_sigma``
    (also from the shipped checkpoints' train_config), and a config holding both is refused."""
    from pathlib import Path

    from mardpg_train.config import RENAMED, train_command

    assert RENAMED == {"noise_sigma": "range_sigma"}
    new = _cfg(range_sigma=0.5).to_dict()
    old = {("noise_sigma" if k == "range_sigma" else k): v for k, v in new.items()}
    assert "range_sigma" not in old
    assert TrainConfig.from_dict(old) == TrainConfig.from_dict(new)
    assert TrainConfig.from_dict(old).range_sigma == 0.5
    assert "--range-sigma 0.5" in train_command(old) == train_command(new)
    with pytest.raises(ValueError, match="both 'noise_sigma' and its current name 'range_sigma'"):
        TrainConfig.from_dict(dict(new, noise_sigma=0.5))
    root = Path(__file__).resolve().parents[1]
    saved = sorted(root.glob("onnx_models/*/actors.pt")) + sorted(
        root.glob("docs/notes/data/**/*.pt")
    )
    configs = {
        str(p.relative_to(root)): torch.load(p, map_location="cpu", weights_only=False)["meta"][
            "train_config"
        ]
        for p in saved
    }
    before = [n for n, tc in configs.items() if "noise_sigma" in tc]
    assert len(saved) == 18 and len(before) == 5, sorted(configs)  # 13 saved after the rename
    retired = {n for n, tc in configs.items() if tc.get("noise_type", "gaussian") != "gaussian"}
    assert retired == {"docs/notes/data/mardpg_ar1_curriculum_table1_u5_best.pt"}
    for name, tc in configs.items():
        assert ("noise_sigma" in tc) != ("range_sigma" in tc), name
        if name in retired:  # trained with an option that has left the product: refused
            with pytest.raises(ValueError, match="sets noise_type='ar1'.*retired"):
                TrainConfig.from_dict(tc)
            continue
        assert (
            TrainConfig.from_dict(tc).range_sigma
            == tc.get("noise_sigma", tc.get("range_sigma"))
            == 0.0
        )


def test_actor_average_follows_the_online_actors_and_is_the_policy():
    """--actor-avg: after each actor step avg <- d_t * avg + (1 - d_t) * online with the
    warmed-up decay d_t = min(actor_avg, (1 + t) / (10 + t)); the average is what evaluation and
    export read, it survives a state round trip, and a reset restarts it."""
    cfg = _cfg(actor_avg=0.3, lr_actor=1e-2)
    rp = _replay(cfg, np.random.default_rng(2))
    ln = Learner(cfg)
    off = Learner(_cfg())
    assert off.actors_avg is None and off.policy is off.actors
    for d in [0.1, 2 / 11, 0.25, 0.3, 0.3, 0.3]:  # (1 + t) / (10 + t) up to 0.3
        avg0 = [p.detach().clone() for p in ln.actors_avg.parameters()]
        assert ln.avg_decay() == pytest.approx(d)
        ln.update(rp.sample(8, 6, 3, ln.rng))
        online = [p.detach().clone() for p in ln.actors.parameters()]
        for a0, a1, o in zip(avg0, ln.actors_avg.parameters(), online, strict=True):
            torch.testing.assert_close(a1, d * a0 + (1 - d) * o)
    assert any(not torch.equal(a, o) for a, o in zip(ln.actors_avg.parameters(), online))
    assert ln.policy is ln.actors_avg and ln.actors_cpu() is ln.actors_avg
    state = ln.actor_state_cpu()
    for k, v in ln.actors_avg.state_dict().items():
        assert torch.equal(state[k], v)
    other = Learner(cfg, seed=7)
    other.load_state_dict(ln.state_dict())
    for a, b in zip(other.actors_avg.parameters(), ln.actors_avg.parameters(), strict=True):
        assert torch.equal(a, b)
    assert other.avg_steps == ln.avg_steps == 6
    ln.reset_average()
    assert ln.avg_steps == 0
    for a, o in zip(ln.actors_avg.parameters(), ln.actors.parameters(), strict=True):
        assert torch.equal(a, o)


def test_actor_learning_rate_decays_linearly_and_holds():
    cfg = _cfg(lr_actor=1e-3, lr_actor_end=1e-4, lr_decay_updates=4)
    rp = _replay(cfg, np.random.default_rng(3))
    ln = Learner(cfg)
    seen = []
    for _ in range(6):
        ln.update(rp.sample(8, 6, 3, ln.rng))
        seen.append(ln.actor_opt.param_groups[0]["lr"])
    np.testing.assert_allclose(seen, [1e-3, 7.75e-4, 5.5e-4, 3.25e-4, 1e-4, 1e-4], rtol=1e-12)
    assert Learner(_cfg()).lr_actor() == 1e-3  # off by default: constant
    with pytest.raises(ValueError, match="--lr-decay-updates 4 needs --lr-actor-end > 0"):
        _cfg(lr_decay_updates=4).validate()
    with pytest.raises(ValueError, match=r"actor_avg is an averaging decay in \[0, 1\)"):
        _cfg(actor_avg=1.0).validate()


def test_twin_critic_target_takes_the_smaller_target_critic_and_round_trips():
    """--twin-critic (TD3's clipped double Q): the target uses min(Q'_1, Q'_2); with the second
    target critic a copy of the first it equals the single-critic target exactly, lowered it
    lowers the target, raised it leaves it alone. Off, the learner is the single-critic one
    (same initial weights); on, a checkpoint restores the second critic and the next update."""
    import copy

    cfg = _cfg(twin_critic=True)
    rng = np.random.default_rng(5)
    rp = _replay(cfg, rng)
    ln = Learner(cfg)
    single = Learner(_cfg())
    for a, b in zip(single.state_dict()["critic"].values(), ln.state_dict()["critic"].values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    batch = rp.sample(cfg.batch_size, cfg.window, cfg.burn_in, ln.rng)
    state = (batch.h0, batch.c0)
    own, twin2 = ln.critic2_targ, copy.deepcopy(ln.critic_targ)
    ln.critic2_targ = twin2
    y_same = ln._target(batch, state)
    ln.critic2_targ = None
    y_single = ln._target(batch, state)
    torch.testing.assert_close(y_same, y_single, rtol=0, atol=0)
    ln.critic2_targ = twin2
    with torch.no_grad():
        twin2.head[-1].bias += 5.0  # the second target critic reads 5 higher everywhere
    torch.testing.assert_close(ln._target(batch, state), y_single, rtol=0, atol=0)
    with torch.no_grad():
        twin2.head[-1].bias -= 10.0  # and now 5 lower
    y_low = ln._target(batch, state)
    assert (y_low <= y_single).all() and (y_low < y_single - 1.0).sum() > y_low.numel() // 4
    ln.critic2_targ = own

    out = ln.update(batch)
    assert {"critic_loss", "critic2_loss"} <= set(out) and np.isfinite(out["critic2_loss"])
    b = Learner(cfg, seed=99)
    b.load_state_dict(ln.state_dict())
    ra = ln.update(rp.sample(8, 6, 3, ln.rng))
    rb = b.update(rp.sample(8, 6, 3, b.rng))
    assert ra == rb


def test_average_actors_refuses_actors_of_another_shape(tmp_path):
    from mardpg_train.checkpoint import FORMAT, atomic_torch_save, average_actors

    for name, n in (("a.pt", 3), ("b.pt", 3), ("c.pt", 4)):
        w = torch.full((n,), float(n == 3 and name == "b.pt"), dtype=torch.float32)
        atomic_torch_save({"meta": {"format": FORMAT}, "actors": {"w": w}}, tmp_path / name)
    avg = average_actors([tmp_path / "a.pt", tmp_path / "b.pt"])
    assert avg["w"].dtype == torch.float32 and torch.equal(avg["w"], torch.full((3,), 0.5))
    with pytest.raises(ValueError, match="c.pt: its actors differ in shape"):
        average_actors([tmp_path / "a.pt", tmp_path / "c.pt"])
    with pytest.raises(ValueError, match="at least one"):
        average_actors([])
