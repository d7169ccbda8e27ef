"""The one off-policy learner behind MARDPG, MADDPG and RDPG (paper Algorithm 1, eqs (11)-(13)).

Switches (from :class:`~mardpg_train.config.TrainConfig`): ``recurrent`` (LSTM actor
and critic with BPTT, or feed-forward), ``centralized`` (one critic over all agents'
observations and actions with a ``Q_i`` per agent, or a local critic on each agent's
own observation/action), ``sharing`` (how much of the actors is shared).

One update on a batch of windows:

1. target ``y_{i,t} = r_{i,t} + γ (1 - term_{i,t}) Q'_i(h_{t+1}, μ'(h_{1..N,t+1}))`` (13);
2. critic: masked mean of ``(Q_i(h_t, a_t) - y_{i,t})^2`` over flying agents and trained
   (non burn-in) steps, BPTT through the window (12);
3. actor: ``-Q_i(h_t, a_1..μ_i(h_{i,t})..a_N)`` (11), other agents' actions from the replay
   as in MADDPG; the critic trunk (the expensive LSTM) is reused from step 2, only the
   cheap head is re-evaluated per agent;
4. soft target updates with τ.

Stabilisers (``TrainConfig``, measured reasons in docs/TRAINING.md): ``n_step`` targets
(:func:`n_step_target`), ``action_reg`` (penalty on the pre-tanh actor output against
saturation), TD3's ``policy_delay``, ``target_noise`` and ``twin_critic`` (clipped double Q),
and the demonstration guidance
the shipped models were trained with: ``bc_weight`` adds ``bc · |mu(h_t) - gap(o_t)|^2`` to
the actor loss with a linearly decaying weight, where ``gap`` is the scripted ray-gap
expert (:mod:`mardpg_sim.baselines.gap`), a function of the observation alone that labels
every replayed observation at update time (DAgger-style: the states are the learner's own).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function

from mardpg_core.spec import DEFAULT_SPEC, Spec

from .config import TrainConfig
from .networks import ActorGroup, Critic
from .replay import Batch


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when torch sees a GPU, else cpu; ``cuda`` without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                "--device cuda: torch sees no CUDA device (torch.cuda.is_available() is False); "
                "use --device cpu or auto"
            )
        return torch.device("cuda")
    raise ValueError(f"unknown device {name!r}; expected auto, cpu or cuda")


def _to(batch: Batch, device: torch.device) -> Batch:
    return Batch(*(None if x is None else x.to(device, non_blocking=True) for x in batch))


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def linear_schedule(start: float, end: float, step: float, span: float) -> float:
    """``start`` moving linearly to ``end`` over ``span`` steps, then held (``end`` at once when
    ``span`` <= 0): exploration sigma, the demonstration weight, the actor learning rate."""
    f = min(1.0, step / span) if span > 0 else 1.0
    return start + f * (end - start)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for pt, ps in zip(target.parameters(), source.parameters(), strict=True):
            pt.lerp_(ps, tau)


def n_step_target(batch: Batch, q_next: torch.Tensor, gamma: float, n: int) -> torch.Tensor:
    """``y_t = sum_{k<m} gamma^k r_{t+k} + gamma^m (1 - term) Q'(h_{t+m})`` (B, W, n_agents).

    ``m <= n`` stops early where the agent's episode ends (terminal: no bootstrap; time
    limit: bootstrap) and at the window end. ``n = 1`` is (13).
    """
    if n == 1:
        return batch.rew + gamma * (1.0 - batch.term) * q_next
    w = batch.rew.shape[1]
    y = torch.zeros_like(batch.rew)
    alive = torch.ones_like(batch.rew)
    disc = 1.0
    for k in range(n):
        m = w - k  # steps t with t + k inside the window
        r, term, nxt, q = (x[:, k:] for x in (batch.rew, batch.term, batch.next_active, q_next))
        # a terminal always ends the sum (also where the data keep the agent "active")
        stop = torch.maximum(1.0 - nxt, term) if k < n - 1 else torch.ones_like(nxt)
        stop[:, -1] = 1.0  # window end
        a = alive[:, :m]
        y[:, :m] += a * disc * (r + gamma * stop * (1.0 - term) * q)
        alive[:, :m] = a * (1.0 - stop)
        disc *= gamma
    return y


class Learner:
    """Actors, critic, their targets and optimizers; :meth:`update` does one gradient step."""

    def __init__(self, cfg: TrainConfig, spec: Spec = DEFAULT_SPEC, seed: int | None = None):
        cfg.validate()
        self.cfg = cfg
        self.spec = spec
        seed = cfg.seed if seed is None else seed
        torch.manual_seed(seed)  # network init only; sampling uses self.rng
        self.actors = ActorGroup(
            spec,
            cfg.uavs,
            cfg.sharing,
            cfg.actor_hidden,
            cfg.recurrent,
            cfg.conv_channels,
            cfg.enc_dim,
        )

        def make_critic() -> Critic:
            return Critic(
                spec,
                cfg.uavs,
                cfg.centralized,
                cfg.recurrent,
                cfg.critic_hidden,
                cfg.conv_channels,
                cfg.enc_dim,
                cfg.critic_layout,
            )

        self.critic = make_critic()
        # TD3's second critic, initialised after everything else so that the first critic and
        # the actors start from the same weights with or without it
        self.critic2 = make_critic() if cfg.twin_critic else None
        self.device = resolve_device(cfg.device)
        self.actors.to(self.device)
        self.critic.to(self.device)
        self.actors_targ = copy.deepcopy(self.actors).requires_grad_(False)
        self.critic_targ = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic2_targ = None
        if self.critic2 is not None:
            self.critic2.to(self.device)
            self.critic2_targ = copy.deepcopy(self.critic2).requires_grad_(False)
        # the policy that is evaluated and exported when --actor-avg is on: an EMA of the actors
        self.actors_avg = (
            copy.deepcopy(self.actors).requires_grad_(False) if cfg.actor_avg > 0 else None
        )
        self.avg_steps = 0  # average steps since the last restart (its warm-up)
        self.actor_opt = torch.optim.Adam(self.actors.parameters(), lr=cfg.lr_actor)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic)
        self.critic2_opt = (
            None
            if self.critic2 is None
            else torch.optim.Adam(self.critic2.parameters(), lr=cfg.lr_critic)
        )
        self.rng = np.random.default_rng([seed, 2])  # replay sampling
        self.n_updates = 0
        self._actor_stats = {
            "actor_loss": 0.0,
            "bc_loss": 0.0,
            "bc_weight": 0.0,
            "pre_tanh_abs": 0.0,
            "action_saturated": 0.0,
        }
        self._expert = None
        if cfg.guided:
            from mardpg_sim.baselines.gap import GapPolicy

            self._expert = GapPolicy(spec)

    def bc_weight(self) -> float:
        """The demonstration weight at the current update (linear decay)."""
        cfg = self.cfg
        if not cfg.guided:
            return 0.0
        return linear_schedule(
            cfg.bc_weight, cfg.bc_weight_end, self.n_updates, cfg.bc_decay_updates
        )

    def lr_actor(self) -> float:
        """The actor learning rate at the current update (linear decay, or constant)."""
        cfg = self.cfg
        if cfg.lr_decay_updates <= 0:
            return cfg.lr_actor
        return linear_schedule(cfg.lr_actor, cfg.lr_actor_end, self.n_updates, cfg.lr_decay_updates)

    def avg_decay(self) -> float:
        """The decay of the next average step: ``actor_avg``, warmed up as TensorFlow's
        ``ExponentialMovingAverage(num_updates=...)`` does, min(d, (1 + t) / (10 + t)) after t
        steps since the last restart, so the average does not lag far behind a young actor."""
        t = self.avg_steps
        return min(self.cfg.actor_avg, (1.0 + t) / (10.0 + t))

    def reset_average(self) -> None:
        """Restart the actor average from the online weights (a curriculum advance)."""
        if self.actors_avg is not None:
            self.actors_avg.load_state_dict(self.actors.state_dict())
            self.avg_steps = 0

    @property
    def policy(self) -> ActorGroup:
        """The actors that are evaluated and exported: the average when on, else the online."""
        return self.actors if self.actors_avg is None else self.actors_avg

    def expert_labels(self, obs: torch.Tensor) -> torch.Tensor:
        """Expert actions (..., 2) for observations (..., obs_dim), no gradient."""
        from mardpg_sim.baselines.gap import expert_actions

        flat = obs.detach().reshape(-1, obs.shape[-1]).double().cpu().numpy()
        a = expert_actions(flat, self._expert)
        return torch.from_numpy(a).to(obs.dtype).to(obs.device).reshape(*obs.shape[:-1], 2)

    # ------------------------------------------------------------------ update
    def update(self, batch: Batch) -> dict[str, float]:
        """One update of Algorithm 1 on a batch of windows: the critic on the n-step target
        (13), then the actors on (11) (every ``policy_delay`` updates), then the soft target
        updates. Each phase is a ``torch.profiler`` range (``mardpg bench train --profile``)."""
        cfg = self.cfg
        if self.device.type != "cpu":
            batch = _to(batch, self.device)
        w = batch.act.shape[1]
        state = (batch.h0, batch.c0) if cfg.recurrent else None
        valid = batch.valid * batch.loss_mask.unsqueeze(-1)
        with record_function("update/target"):
            y = self._target(batch, state)
        twins = [(self.critic, self.critic_opt)]
        if self.critic2 is not None:
            twins.append((self.critic2, self.critic2_opt))
        with record_function("update/critic_forward"):
            z = self.critic.trunk(batch.obs[:, :w], batch.prev_act[:, :w])
            q = self.critic.q(z, batch.act)
            losses = [_masked_mean((q - y) ** 2, valid)]
            if self.critic2 is not None:
                z2 = self.critic2.trunk(batch.obs[:, :w], batch.prev_act[:, :w])
                losses.append(_masked_mean((self.critic2.q(z2, batch.act) - y) ** 2, valid))
        with record_function("update/critic_backward"):
            for _, opt in twins:
                opt.zero_grad(set_to_none=True)
            sum(losses).backward()  # the critics share no parameter: each gets its own gradient
        with record_function("update/critic_step"):
            for critic, opt in twins:
                if cfg.grad_clip > 0:
                    nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip)
                opt.step()
        critic_loss = losses[0]

        # TD3-style delayed policy (and target) updates; the first update always trains it
        stats = self._actor_stats  # repeated on updates that skip the actor (policy_delay)
        if self.n_updates % cfg.policy_delay == 0:
            stats = self._actor_stats = self._actor_update(batch, state, z, valid, w)

        with record_function("update/soft_update"):
            soft_update(self.critic_targ, self.critic, cfg.tau)
            if self.critic2 is not None:
                soft_update(self.critic2_targ, self.critic2, cfg.tau)
        self.n_updates += 1
        with torch.no_grad():
            q_mean = _masked_mean(q, valid)
        out = {
            "critic_loss": float(critic_loss.detach()),
            **stats,
            "q_mean": float(q_mean),
            "target_mean": float(_masked_mean(y, valid)),
        }
        if self.critic2 is not None:
            out["critic2_loss"] = float(losses[1].detach())
        return out

    def _target(self, batch: Batch, state) -> torch.Tensor:
        """The n-step target y of (13) from the target actors and the target critic."""
        cfg = self.cfg
        with torch.no_grad():
            a_next, _ = self.actors_targ(batch.obs, state)  # (B, W+1, n, 2)
            a_next = a_next[:, 1:]
            if cfg.target_noise > 0:  # TD3 target policy smoothing
                eps = (
                    torch.from_numpy(
                        self.rng.normal(0.0, cfg.target_noise, size=tuple(a_next.shape))
                    )
                    .to(a_next.dtype)
                    .to(self.device)
                )
                clip = cfg.target_noise_clip
                a_next = (a_next + eps.clamp(-clip, clip)).clamp(-1.0, 1.0)
            # agents flying at t+1, and agents truncated at t (trapped at the time limit: their
            # target bootstraps from mu'(h_{t+1}), not from a zero action)
            flying = (batch.next_active + batch.valid * (1.0 - batch.term)).clamp(max=1.0)
            a_next = a_next * flying.unsqueeze(-1)
            q_next = self._target_q(self.critic_targ, batch, a_next)  # (B, W, n)
            if self.critic2_targ is not None:  # TD3's clipped double Q
                q_next = torch.minimum(q_next, self._target_q(self.critic2_targ, batch, a_next))
            return n_step_target(batch, q_next, cfg.gamma, cfg.n_step)

    @staticmethod
    def _target_q(critic: Critic, batch: Batch, a_next: torch.Tensor) -> torch.Tensor:
        """Q'(h_{t+1}, mu'(h_{t+1})) of one target critic over the window (B, W, n)."""
        z_targ = critic.trunk(batch.obs, batch.prev_act)  # (B, W+1, G, H)
        return critic.q(z_targ[:, 1:], a_next)

    def _actor_update(self, batch: Batch, state, z, valid, w: int) -> dict[str, float]:
        """The actors on (11): -Q_i with agent i's action from its policy and the others'
        from the replay, plus the pre-tanh penalty and the optional demonstration term."""
        cfg = self.cfg
        with record_function("update/actor_forward"):
            u_pi, _ = self.actors(batch.obs[:, :w], state, pre=True)
            a_pi = torch.tanh(u_pi)
            self.critic.requires_grad_(False)
            q_pi = self.critic.q_policy(z.detach(), batch.act, a_pi)
            self.critic.requires_grad_(True)
            actor_loss = -_masked_mean(q_pi, valid)
            if cfg.action_reg > 0:  # keeps the pre-tanh output out of the flat tails of tanh
                actor_loss = actor_loss + cfg.action_reg * _masked_mean((u_pi**2).mean(-1), valid)
            bc_w = self.bc_weight()
            bc_loss = torch.zeros((), device=self.device)
            if bc_w > 0:  # demonstration guidance: the gap expert's action on the same obs
                a_exp = self.expert_labels(batch.obs[:, :w])
                bc_loss = _masked_mean(((a_pi - a_exp) ** 2).sum(-1), valid)
                actor_loss = actor_loss + bc_w * bc_loss
        with record_function("update/actor_backward"):
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
        with record_function("update/actor_step"):
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(self.actors.parameters(), cfg.grad_clip)
            if cfg.lr_decay_updates > 0:
                lr = self.lr_actor()
                for group in self.actor_opt.param_groups:
                    group["lr"] = lr
            self.actor_opt.step()
        with record_function("update/soft_update"):
            soft_update(self.actors_targ, self.actors, cfg.tau)
            if self.actors_avg is not None:
                soft_update(self.actors_avg, self.actors, 1.0 - self.avg_decay())
                self.avg_steps += 1
        with torch.no_grad():
            return {
                "actor_loss": float(actor_loss.detach()),
                "bc_loss": float(bc_loss.detach()),
                "bc_weight": float(bc_w),
                "pre_tanh_abs": float(_masked_mean(u_pi.abs().mean(-1), valid)),
                "action_saturated": float(
                    _masked_mean((a_pi.abs() > 0.99).float().mean(-1), valid)
                ),
            }

    # ------------------------------------------------------------------ persistence
    def actor_state_cpu(self) -> dict[str, torch.Tensor]:
        """The policy's weights (:attr:`policy`) as CPU tensors (best.pt, ONNX export)."""
        return {k: v.detach().to("cpu", copy=True) for k, v in self.policy.state_dict().items()}

    def actors_cpu(self) -> ActorGroup:
        """The policy (:attr:`policy`) on the CPU for evaluation: the modules themselves when
        the learner is on the CPU, else a copy."""
        if self.device.type == "cpu":
            return self.policy
        return copy.deepcopy(self.policy).cpu()

    def state_dict(self) -> dict[str, Any]:
        return {
            "actors": self.actors.state_dict(),
            "critic": self.critic.state_dict(),
            "actors_targ": self.actors_targ.state_dict(),
            "critic_targ": self.critic_targ.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "rng": self.rng.bit_generator.state,
            "n_updates": self.n_updates,
            "actor_stats": dict(self._actor_stats),
            **(
                {}
                if self.actors_avg is None
                else {"actors_avg": self.actors_avg.state_dict(), "avg_steps": self.avg_steps}
            ),
            **(
                {}
                if self.critic2 is None
                else {
                    "critic2": self.critic2.state_dict(),
                    "critic2_targ": self.critic2_targ.state_dict(),
                    "critic2_opt": self.critic2_opt.state_dict(),
                }
            ),
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        d = copy.deepcopy(d)  # optimizers would otherwise share state tensors with the source
        self.actors.load_state_dict(d["actors"])
        self.critic.load_state_dict(d["critic"])
        self.actors_targ.load_state_dict(d["actors_targ"])
        self.critic_targ.load_state_dict(d["critic_targ"])
        self.actor_opt.load_state_dict(d["actor_opt"])
        if self.actors_avg is not None:
            self.actors_avg.load_state_dict(d["actors_avg"])
            self.avg_steps = int(d["avg_steps"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        if self.critic2 is not None:
            self.critic2.load_state_dict(d["critic2"])
            self.critic2_targ.load_state_dict(d["critic2_targ"])
            self.critic2_opt.load_state_dict(d["critic2_opt"])
        self.rng.bit_generator.state = d["rng"]
        self.n_updates = int(d["n_updates"])
        saved = d.get("actor_stats", {})  # a checkpoint may log stats of retired options
        self._actor_stats = {k: saved.get(k, v) for k, v in self._actor_stats.items()}
