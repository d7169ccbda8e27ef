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

from mardpg_sim.spec import DEFAULT_SPEC, Spec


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

    def initial_state(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(1, batch, self.hidden_size, device=device)
        return z, z.clone()

    def forward(self, obs: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None):
        feat = self.encoder(obs)
        if self.recurrent:
            if state is None:
                state = self.initial_state(obs.shape[0], obs.device)
            out, state = self.core(feat, state)
        else:
            out = self.core(feat)
        return torch.tanh(self.head(out)), state

    def step(self, obs: torch.Tensor, h: torch.Tensor | None = None, c: torch.Tensor | None = None):
        state = None if (h is None or not self.recurrent) else (h, c)
        act, state = self.forward(obs.unsqueeze(1), state)
        if state is None:
            return act.squeeze(1), h, c
        return act.squeeze(1), state[0], state[1]
