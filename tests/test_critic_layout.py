"""The centralized critic's two shapes: the paper's joint trunk and the per-agent stream."""

import pytest
import torch

from mardpg_core.spec import DEFAULT_SPEC
from mardpg_train.config import TrainConfig
from mardpg_train.networks import Critic


def _critic(layout):
    torch.manual_seed(0)
    return Critic(DEFAULT_SPEC, 5, True, True, 16, layout=layout)


def _data():
    g = torch.Generator().manual_seed(1)
    o = torch.randn(3, 7, 5, DEFAULT_SPEC.obs_dim, generator=g)
    pa = torch.randn(3, 7, 5, 2, generator=g)
    a = torch.randn(3, 6, 5, 2, generator=g)
    return o, pa, a


def test_agent_layout_is_one_shared_stream_per_agent_ordered_from_itself():
    c = _critic("agent")
    o, pa, a = _data()
    z = c.trunk(o, pa)
    assert z.shape == (3, 7, 5, 16)
    q = c.q(z[:, 1:], a)
    assert q.shape == (3, 6, 5)
    # relabelling the agents cyclically relabels their Q values: no agent index is learned
    perm = [1, 2, 3, 4, 0]
    q2 = c.q(c.trunk(o[:, :, perm], pa[:, :, perm])[:, 1:], a[:, :, perm])
    torch.testing.assert_close(q2, q[:, :, perm])


@pytest.mark.parametrize("layout", ["agent", "joint"])
def test_actor_loss_q_replaces_only_the_agents_own_action(layout):
    c = _critic(layout)
    o, pa, a = _data()
    z = c.trunk(o, pa)[:, 1:]
    a_pi = torch.randn_like(a)
    qp = c.q_policy(z, a, a_pi)
    torch.testing.assert_close(c.q_policy(z, a, a), c.q(z, a))
    for i in range(5):
        mixed = a.clone()
        mixed[..., i, :] = a_pi[..., i, :]
        torch.testing.assert_close(qp[..., i], c.q(z, mixed)[..., i])


def test_the_default_is_agent_and_older_runs_keep_joint():
    assert TrainConfig().critic_layout == "agent"
    old = TrainConfig().to_dict()
    del old["critic_layout"]  # a config.json written before the option existed
    assert TrainConfig.from_dict(old).critic_layout == "joint"


def test_unknown_layout_is_a_one_line_error():
    with pytest.raises(ValueError, match="unknown critic_layout 'star'"):
        TrainConfig(critic_layout="star").validate()
