"""Actor networks (paper V.B, Fig. 5).

The 25 rangefinder readings as a 5×5 map through a conv layer (2×2 kernels,
stride 1); [ϑ, φ] and ξ = [d, ϖ, ϖ_z] each through a small fully connected
encoder (8-d); concatenated into an LSTM (or an MLP for feed-forward MADDPG);
a fully connected head with tanh gives (ρ, τ) ∈ [-1, 1]².

The encoder is a separate module so that it can be shared between agents
("lower layers shared, upper layers per agent") while the core and head are
per agent.
"""

from __future__ import annotations

import torch
from torch import nn

from mardpg_core.spec import DEFAULT_SPEC, Spec

from .config import CRITIC_LAYOUTS


class ObsEncoder(nn.Module):
    """obs (..., obs_dim) -> features (..., out_dim). Works on any leading shape."""

    def __init__(self, spec: Spec = DEFAULT_SPEC, conv_channels: int = 8, enc_dim: int = 8):
        super().__init__()
        self.spec = spec
        rows, cols = spec.grid_shape
        self.conv = nn.Conv2d(1, conv_channels, kernel_size=2, stride=1)
        conv_out = conv_channels * (rows - 1) * (cols - 1)
        self.att = nn.Linear(2, enc_dim)
        self.goal = nn.Linear(3, enc_dim)
        self.out_dim = conv_out + 2 * enc_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-1]
        n = self.spec.n_rays
        rows, cols = self.spec.grid_shape
        flat = obs.reshape(-1, obs.shape[-1])
        grid = flat[:, 2 : 2 + n].reshape(-1, 1, rows, cols)
        f_rays = torch.relu(self.conv(grid)).flatten(1)
        f_att = torch.relu(self.att(flat[:, 0:2]))
        f_goal = torch.relu(self.goal(flat[:, 2 + n :]))
        return torch.cat([f_rays, f_att, f_goal], dim=-1).reshape(*lead, self.out_dim)


class Actor(nn.Module):
    """Deterministic policy a = μ(h). Recurrent (LSTM) or feed-forward (MLP core).

    forward(obs (B, T, obs_dim), state=None) -> (action (B, T, 2), (h, c) each (1, B, H))
    step(obs (B, obs_dim), h (1, B, H), c (1, B, H)) -> (action (B, 2), h, c)
    Feed-forward actors ignore and return the state unchanged (or None).
    """

    def __init__(
        self,
        spec: Spec = DEFAULT_SPEC,
        hidden_size: int = 64,
        recurrent: bool = True,
        encoder: ObsEncoder | None = None,
    ):
        super().__init__()
        self.spec = spec
        self.recurrent = recurrent
        self.hidden_size = hidden_size
        self.encoder = encoder if encoder is not None else ObsEncoder(spec)
        if recurrent:
            self.core = nn.LSTM(self.encoder.out_dim, hidden_size, batch_first=True)
        else:
            self.core = nn.Sequential(nn.Linear(self.encoder.out_dim, hidden_size), nn.ReLU())
        self.head = nn.Sequential(
            nn.Linear(hidden_size, hidden_size), nn.ReLU(), nn.Linear(hidden_size, spec.act_dim)
        )
        # small final layer (as DDPG's +-3e-3 init, milder): the initial policy is ~0 (fly straight,
        # return ~+55 in the empty world) instead of a random ~+-0.4 turn/climb bias that
        # circles into the floor or ceiling and fills the replay with crashes only
        with torch.no_grad():
            self.head[-1].weight.mul_(0.1)
            self.head[-1].bias.zero_()

    def initial_state(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(1, batch, self.hidden_size, device=device)
        return z, z.clone()

    def forward(
        self,
        obs: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
        pre: bool = False,
    ):
        """``pre=True`` returns the head output ``u`` before the tanh (the learner penalises it);
        the action is ``tanh(u)``."""
        feat = self.encoder(obs)
        if self.recurrent:
            if state is None:
                state = self.initial_state(obs.shape[0], obs.device)
            out, state = self.core(feat, state)
        else:
            out = self.core(feat)
        u = self.head(out)
        return (u if pre else torch.tanh(u)), state

    def step(self, obs: torch.Tensor, h: torch.Tensor | None = None, c: torch.Tensor | None = None):
        state = None if (h is None or not self.recurrent) else (h, c)
        act, state = self.forward(obs.unsqueeze(1), state)
        if state is None:
            return act.squeeze(1), h, c
        return act.squeeze(1), state[0], state[1]


class ActorGroup(nn.Module):
    """The actors of a team: ``k`` :class:`Actor` modules, UAV ``i`` uses actor ``i % k``.

    sharing = ``lower`` (paper V.C): one :class:`ObsEncoder` shared by all actors, a
    per-agent LSTM core and head (k = n_agents); ``full``: one actor for every UAV
    (k = 1, any team size); ``none``: k = n_agents independent actors.

    Vectorised over agents: agents that map to the same actor are folded into the batch.
    """

    def __init__(
        self,
        spec: Spec,
        n_agents: int,
        sharing: str = "lower",
        hidden_size: int = 64,
        recurrent: bool = True,
        conv_channels: int = 8,
        enc_dim: int = 8,
    ):
        super().__init__()
        if sharing not in ("lower", "full", "none"):
            raise ValueError(f"unknown sharing {sharing!r}; expected lower, full or none")
        self.spec = spec
        self.n_agents = n_agents
        self.sharing = sharing
        self.recurrent = recurrent
        self.hidden_size = hidden_size
        k = 1 if sharing == "full" else n_agents
        shared = ObsEncoder(spec, conv_channels, enc_dim) if sharing == "lower" else None
        self.actors = nn.ModuleList(
            Actor(spec, hidden_size, recurrent, shared or ObsEncoder(spec, conv_channels, enc_dim))
            for _ in range(k)
        )

    @property
    def k(self) -> int:
        return len(self.actors)

    def groups(self, n: int) -> list[tuple[int, list[int]]]:
        """[(actor index, agent indices)] for a team of ``n`` UAVs."""
        return [(j, list(range(j, n, self.k))) for j in range(min(self.k, n))]

    def initial_state(self, batch: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(batch, n, self.hidden_size)
        return z, z.clone()

    def forward(
        self,
        obs: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
        pre: bool = False,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """obs (B, T, n, obs_dim), state (h, c) each (B, n, H) -> action (B, T, n, 2), state.

        ``pre=True``: the pre-tanh head output instead of the action."""
        b, t, n, _ = obs.shape
        out = obs.new_empty(b, t, n, self.spec.act_dim)
        if self.recurrent and state is None:
            state = self.initial_state(b, n)
        h_new = c_new = None
        if self.recurrent:
            h_new, c_new = torch.empty_like(state[0]), torch.empty_like(state[1])
        for j, idx in self.groups(n):
            m = len(idx)
            o = obs[:, :, idx].permute(0, 2, 1, 3).reshape(b * m, t, -1)
            st = None
            if self.recurrent:
                h = state[0][:, idx].reshape(1, b * m, -1)
                c = state[1][:, idx].reshape(1, b * m, -1)
                st = (h, c)
            a, st = self.actors[j](o, st, pre=pre)
            out[:, :, idx] = a.reshape(b, m, t, -1).permute(0, 2, 1, 3)
            if self.recurrent:
                h_new[:, idx] = st[0].reshape(b, m, -1)
                c_new[:, idx] = st[1].reshape(b, m, -1)
        return out, ((h_new, c_new) if self.recurrent else None)

    def step(self, obs: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None):
        """obs (B, n, obs_dim) one step -> action (B, n, 2), state."""
        a, state = self.forward(obs.unsqueeze(1), state)
        return a.squeeze(1), state


class Critic(nn.Module):
    """Q network (paper V.B): encoded observations and actions -> FC -> LSTM (or FC) -> Q.

    centralized: one trunk sees all ``n`` agents' observations (and previous actions),
    the head sees all current actions and gives ``Q_i`` for every agent ``i`` (the
    paper's shared centralized critic, one output per agent). Local (Ind-RDPG): the
    same network on one agent's own observation and action, agents folded into the batch.

    The trunk carries the history ``h_t = (o_1, a_1, ..., a_{t-1}, o_t)`` (Algorithm 1):
    its input at step t is ``[enc(o_t), a_{t-1}]``; the current action joins after the
    LSTM, so ``Q(h_{t+1}, a'_{t+1})`` of the target (13) comes from the same pass.
    Shapes: trunk z (B, T, G, H) with G = 1 (centralized) or n (local); Q (B, T, n).
    """

    def __init__(
        self,
        spec: Spec,
        n_agents: int,
        centralized: bool = True,
        recurrent: bool = True,
        hidden_size: int = 128,
        conv_channels: int = 8,
        enc_dim: int = 8,
        layout: str = "joint",
    ):
        super().__init__()
        if layout not in CRITIC_LAYOUTS:
            raise ValueError(f"unknown critic layout {layout!r}; expected one of {CRITIC_LAYOUTS}")
        self.spec = spec
        self.n_agents = n_agents
        self.centralized = centralized
        self.recurrent = recurrent
        self.hidden_size = hidden_size
        # "agent" only differs from "joint" for a centralized critic of several agents
        self.per_agent = layout == "agent" and centralized
        self.layout = layout
        self.encoder = ObsEncoder(spec, conv_channels, enc_dim)
        n_in = n_agents if centralized else 1
        self.n_in = n_in
        per_agent = self.encoder.out_dim + (spec.act_dim if recurrent else 0)
        # agent i sees everyone ordered from itself: (i, i+1, ..., i+n-1) mod n
        rel = torch.arange(n_agents)[:, None] + torch.arange(n_agents)[None, :]
        self.register_buffer("rel", rel % n_agents, persistent=False)
        self.fc = nn.Sequential(nn.Linear(n_in * per_agent, hidden_size), nn.ReLU())
        if recurrent:
            self.core = nn.LSTM(hidden_size, hidden_size, batch_first=True)
        else:
            self.core = nn.Sequential(nn.Linear(hidden_size, hidden_size), nn.ReLU())
        n_out = 1 if (self.per_agent or not centralized) else n_agents
        self.head = nn.Sequential(
            nn.Linear(hidden_size + n_in * spec.act_dim, hidden_size),
            nn.ReLU(),
            nn.Linear(hidden_size, n_out),
        )

    def trunk(self, obs: torch.Tensor, prev_act: torch.Tensor | None = None) -> torch.Tensor:
        """obs (B, T, n, obs_dim), prev_act (B, T, n, 2) -> z (B, T, G, H). Zero initial state."""
        b, t, n, _ = obs.shape
        if self.centralized and n != self.n_agents:
            raise ValueError(f"centralized critic was built for {self.n_agents} agents, got {n}")
        x = self.encoder(obs)
        if self.recurrent:
            x = torch.cat([x, prev_act], dim=-1)
        if self.per_agent:  # one shared stream per agent over everyone, own agent first
            x = x[:, :, self.rel].reshape(b, t, n, -1)
        elif self.centralized:
            x = x.reshape(b, t, 1, -1)
        g = x.shape[2]
        x = self.fc(x.permute(0, 2, 1, 3).reshape(b * g, t, -1))
        if self.recurrent:
            x, _ = self.core(x)
        else:
            x = self.core(x)
        return x.reshape(b, g, t, -1).permute(0, 2, 1, 3)

    def q(self, z: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """z (..., G, H), act (..., n, 2) -> Q (..., n): each agent's Q for the given joint
        action."""
        if self.per_agent:
            a = act[..., self.rel, :].flatten(-2)  # (..., n, n*2), own action first
            return self.head(torch.cat([z, a], dim=-1)).squeeze(-1)
        if self.centralized:
            a = act.reshape(*act.shape[:-2], 1, -1)
            return self.head(torch.cat([z, a], dim=-1)).squeeze(-2)
        return self.head(torch.cat([z.expand(*act.shape[:-1], z.shape[-1]), act], -1)).squeeze(-1)

    def q_policy(self, z: torch.Tensor, act: torch.Tensor, act_pi: torch.Tensor) -> torch.Tensor:
        """Q_i with agent i's action replaced by its policy action, others from ``act`` (eq. 11).

        z (B, T, G, H), act/act_pi (B, T, n, 2) -> (B, T, n). Gradients flow into ``act_pi``.
        """
        if not self.centralized:
            return self.q(z, act_pi)
        if self.per_agent:  # own action from the policy, the others' from the replay
            rel = act[..., self.rel[:, 1:], :].flatten(-2)
            return self.head(torch.cat([z, act_pi, rel], dim=-1)).squeeze(-1)
        n = act.shape[-2]
        eye = torch.eye(n, dtype=act.dtype, device=act.device).view(n, 1, 1, n, 1)
        variants = act.unsqueeze(0) * (1 - eye) + act_pi.unsqueeze(0) * eye  # (n, B, T, n, 2)
        q = self.q(z.unsqueeze(0).expand(n, *z.shape), variants)  # (n, B, T, n)
        return torch.diagonal(q, dim1=0, dim2=-1)  # (B, T, n)
