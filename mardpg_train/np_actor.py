"""The collector's actors in plain numpy: :meth:`ActorGroup.step` from its state dict.

One step of every UAV of every world at once, float32, no torch: the collector workers run
it on the snapshot the learner ships each round. The agents are grouped by actor index
``i % k`` and each layer is one batched matmul over the ``k`` actors:

- the encoder (2×2 conv on the 5×5 ranges, the 8-d [ϑ, φ] and ξ encoders) is one
  ``(obs_dim, features)`` matrix per actor: the conv is written out as the dense matrix of
  its sliding kernel, the three blocks side by side, then ReLU;
- the LSTM cell (PyTorch's gate order i, f, g, o; both biases summed) or the FC core;
- the head (FC, ReLU, FC) and the tanh.

Sums come in another order than PyTorch's kernels, so actions agree with the torch actor
to float32 rounding (``tests/test_np_actor.py``), not bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _arr(v: Any) -> np.ndarray:
    """A state-dict entry (torch tensor or array) as float32 numpy."""
    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    return np.asarray(v, dtype=np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 + 0.5 * np.tanh(0.5 * x)  # one transcendental, no overflow warning


class NumpyActorGroup:
    """``step(obs (B, n, obs_dim), h, c) -> (action (B, n, 2), h, c)`` as ``ActorGroup.step``.

    ``h``/``c`` are ``(B, n, H)`` float32 (ignored, and returned as given, by feed-forward
    actors). Load the weights with :meth:`load_state_dict` (an ``ActorGroup`` state dict).
    """

    def __init__(
        self,
        spec,
        n_agents: int,
        sharing: str = "lower",
        hidden_size: int = 64,
        recurrent: bool = True,
        conv_channels: int = 8,
        enc_dim: int = 8,
    ):
        if sharing not in ("lower", "full", "none"):
            raise ValueError(f"unknown sharing {sharing!r}; expected lower, full or none")
        self.spec = spec
        self.n_agents = n_agents
        self.k = 1 if sharing == "full" else n_agents
        self.recurrent = recurrent
        self.hidden_size = hidden_size
        self.conv_channels = conv_channels
        self.enc_dim = enc_dim
        self.loaded = False

    def _encoder_matrix(self, sd: dict, p: str) -> tuple[np.ndarray, np.ndarray]:
        """Actor ``p``'s encoder as one dense ``(obs_dim, features)`` matrix and bias."""
        spec = self.spec
        rows, cols = spec.grid_shape
        n = spec.n_rays
        w = _arr(sd[p + "conv.weight"])  # (C, 1, kh, kw)
        ch, _, kh, kw = w.shape
        orow, ocol = rows - kh + 1, cols - kw + 1
        n_conv = ch * orow * ocol
        wa, wg = _arr(sd[p + "att.weight"]), _arr(sd[p + "goal.weight"])  # (E, 2), (E, 3)
        e = wa.shape[0]
        m = np.zeros((spec.obs_dim, n_conv + 2 * e), np.float32)
        out = np.arange(n_conv).reshape(ch, orow, ocol)
        r, q = np.meshgrid(np.arange(orow), np.arange(ocol), indexing="ij")
        for dr in range(kh):
            for dc in range(kw):
                ray = (r + dr) * cols + (q + dc)  # (orow, ocol) input ray of each output
                m[2 + ray[None], out] = w[:, 0, dr, dc][:, None, None]
        m[0:2, n_conv : n_conv + e] = wa.T
        m[2 + n :, n_conv + e :] = wg.T
        b = np.concatenate(
            [
                np.repeat(_arr(sd[p + "conv.bias"]), orow * ocol),
                _arr(sd[p + "att.bias"]),
                _arr(sd[p + "goal.bias"]),
            ]
        )
        return m, b

    def load_state_dict(self, sd: dict) -> None:
        """Take the weights of an ``ActorGroup`` state dict (tensors or arrays)."""
        enc, core, head = [], [], []
        for j in range(self.k):
            p = f"actors.{j}."
            enc.append(self._encoder_matrix(sd, p + "encoder."))
            if self.recurrent:
                core.append(
                    (
                        _arr(sd[p + "core.weight_ih_l0"]).T,
                        _arr(sd[p + "core.weight_hh_l0"]).T,
                        _arr(sd[p + "core.bias_ih_l0"]) + _arr(sd[p + "core.bias_hh_l0"]),
                    )
                )
            else:
                core.append((_arr(sd[p + "core.0.weight"]).T, None, _arr(sd[p + "core.0.bias"])))
            head.append(
                (
                    _arr(sd[p + "head.0.weight"]).T,
                    _arr(sd[p + "head.0.bias"]),
                    _arr(sd[p + "head.2.weight"]).T,
                    _arr(sd[p + "head.2.bias"]),
                )
            )

        def stack(rows, i):  # (k, ...) weights; biases as (k, 1, out) to broadcast over rows
            a = np.ascontiguousarray(np.stack([r[i] for r in rows]))
            return a[:, None, :] if a.ndim == 2 else a

        self.w_enc, self.b_enc = stack(enc, 0), stack(enc, 1)
        self.w_x, self.b_core = stack(core, 0), stack(core, 2)
        self.w_h = stack(core, 1) if self.recurrent else None
        self.w_h1, self.b_h1 = stack(head, 0), stack(head, 1)
        self.w_h2, self.b_h2 = stack(head, 2), stack(head, 3)
        self.loaded = True

    def _group(self, x: np.ndarray) -> np.ndarray:
        """(B, n, d) -> (k, B * ceil(n/k), d): actor j's rows are agents j, j+k, ..."""
        b, n, d = x.shape
        g = -(-n // self.k)
        if g * self.k != n:  # a team that is not a multiple of k: zero rows, dropped after
            x = np.concatenate([x, np.zeros((b, g * self.k - n, d), x.dtype)], axis=1)
        return x.reshape(b, g, self.k, d).transpose(2, 0, 1, 3).reshape(self.k, b * g, d)

    def _ungroup(self, y: np.ndarray, b: int, n: int) -> np.ndarray:
        """Inverse of :meth:`_group`: (k, B * g, d) -> (B, n, d)."""
        g = y.shape[1] // b
        y = y.reshape(self.k, b, g, -1).transpose(1, 2, 0, 3).reshape(b, g * self.k, -1)
        return y[:, :n]

    def step(self, obs: np.ndarray, h: np.ndarray | None = None, c: np.ndarray | None = None):
        b, n, _ = obs.shape
        x = np.maximum(self._group(obs.astype(np.float32, copy=False)) @ self.w_enc + self.b_enc, 0)
        if self.recurrent:
            hg, cg = self._group(h), self._group(c)
            z = x @ self.w_x + hg @ self.w_h + self.b_core  # (k, rows, 4H): i, f, g, o
            hs = self.hidden_size
            i, f = _sigmoid(z[..., :hs]), _sigmoid(z[..., hs : 2 * hs])
            gg, o = np.tanh(z[..., 2 * hs : 3 * hs]), _sigmoid(z[..., 3 * hs :])
            cg = f * cg + i * gg
            hg = o * np.tanh(cg)
            out = hg
        else:
            out = np.maximum(x @ self.w_x + self.b_core, 0)
        u = np.maximum(out @ self.w_h1 + self.b_h1, 0) @ self.w_h2 + self.b_h2
        a = self._ungroup(np.tanh(u), b, n)
        if not self.recurrent:
            return a, h, c
        return a, self._ungroup(hg, b, n), self._ungroup(cg, b, n)
