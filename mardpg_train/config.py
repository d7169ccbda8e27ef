"""Training configuration: one dataclass for the three algorithms.

Every field's ``help`` metadata becomes its ``mardpg train --help`` text, and the
resolved config is saved as ``config.json`` in the run folder. The algorithm is a
preset over three switches of the one learner (recurrent, centralized critic,
actor sharing); see :data:`ALGOS`.

Where a value differs from the paper (Section VI.A) the help says why; the
measurements behind those choices are in ``docs/TRAINING.md``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

ALGOS: dict[str, dict[str, Any]] = {
    # recurrent actor+critic, centralized critic on all agents, lower layers shared
    "mardpg": {"recurrent": True, "centralized": True},
    # feed-forward actor+critic, centralized critic
    "maddpg": {"recurrent": False, "centralized": True},
    # Ind-RDPG: recurrent, critic on own obs/action only, one shared policy
    "rdpg": {"recurrent": True, "centralized": False},
}
SHARING = ("lower", "full", "none")
CRITIC_LAYOUTS = ("joint", "agent")
DEVICES = ("auto", "cpu", "cuda")
# Options that were measured not to help and left the product (docs/notes/training-history.md).
# A saved config or checkpoint may still name them: at these values they are dropped, at any
# other value loading stops with one sentence naming the option.
RETIRED: dict[str, Any] = {
    "expert": "gap",
    "actor_base": "none",
    "bc_q_filter": False,
    "noise_type": "gaussian",
    "noise_corr": 0.9,
    "scene_weights": "",
}
# Options that only chose, after a run's budget, which of its kept actors to copy out (never what
# the run trained), retired when measured not to help: a saved config may name them at any value,
# and they are dropped.
RETIRED_AFTER_RUN = ("select_episodes", "select_seed")
# Fields whose default changed after runs were saved without them: the value those runs used.
# (runs saved before the paper density axis trained on the volume fraction)
PREDATED: dict[str, Any] = {"critic_layout": "joint", "density_scale": "volume"}
# Fields saved under an older name (one name per concept across the CLI, configs and JSON):
# old name -> current name.
RENAMED: dict[str, str] = {"noise_sigma": "range_sigma"}
SCENES = ("pillars", "cylinders", "forest", "rings", "all")
# Named recipes (`mardpg train --recipe NAME`): the options of the best measured RL-only run on
# a task; options given on the command line override them (docs/TRAINING.md, "Recipes").
RECIPES: dict[str, dict[str, Any]] = {
    # Table I's worlds (four families, 5 UAVs, paper density 0.3), no demonstrations: a
    # curriculum from one UAV in an empty world, the -50 collision extra once the team flies
    # the target at -10, and the actors of every target evaluation kept: their weight average,
    # RUN/evals/average.pt, is the run's policy.
    "table1": {
        "scene": "all",
        "uavs": 5,
        "density": 0.3,
        "updates_per_round": 3,
        "curriculum": "1:0.0:-10,5:0.1:-10,5:0.3:-10,5:0.3",
        "collision_penalty": -50.0,
        "curriculum_threshold": 0.8,
        "eval_every": 300,
        "eval_episodes": 16,
        "keep_eval_actors": True,
        "wall_minutes": 130.0,
    },
}
# mardpg_sim.core.RESPONSE_CHOICES (stdlib-only module: repeated here, a test keeps them equal)
RESPONSES = ("none", "random", "ideal", "px4", "arducopter", "lag03")


def _f(default: Any, help: str, **kw: Any) -> Any:  # noqa: A002 - mirrors argparse
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrainConfig:
    """Resolved configuration of one training run."""

    algo: str = _f("mardpg", "algorithm: mardpg | maddpg | rdpg", choices=tuple(ALGOS))
    # --- world
    scene: str = _f("pillars", "scene family (all = random family per episode)", choices=SCENES)
    uavs: int = _f(5, "UAVs per world (= agents of the centralized critic)")
    density: float = _f(0.2, "obstacle density in [0, 0.5] on density_scale")
    density_scale: str = _f(
        "paper",
        "paper: the paper's density axis (calibrated on ORCA-3D, docs/SIMULATOR.md); volume: the "
        "occupied volume fraction (run folders saved without this field are volume)",
        choices=("paper", "volume"),
    )
    max_steps: int = _f(400, "episode time limit, steps (remaining agents become trapped)")
    range_sigma: float = _f(0.0, "rangefinder noise sigma, m")
    response: str = _f(
        "none",
        "vehicle response (docs/SIMULATOR.md): none = equation (1); random = lags, acceleration, "
        "climb and yaw-rate limits and setpoint latency drawn per episode and UAV; or a fixed "
        "preset (ideal, px4, arducopter, lag03)",
        choices=RESPONSES,
    )
    action_latency_s: float = _f(0.0, "setpoint latency with a fixed response preset, s (<= 0.1)")
    arrival_bonus: float = _f(
        10.0, "terminal reward on arrival (RewardConfig extra, paper: none; see TRAINING.md)"
    )
    collision_penalty: float = _f(
        -10.0,
        "terminal reward on collision, <= 0 (RewardConfig extra, paper: none; see TRAINING.md)",
    )
    # --- budget
    seed: int = _f(0, "seed of worlds, exploration noise, network init and replay sampling")
    total_steps: int = _f(
        3_000_000, "budget of collected env steps (one world step = all its UAVs)"
    )
    wall_minutes: float = _f(60.0, "wall-clock budget, minutes (0 = none); counts across resumes")
    # --- collection
    n_envs: int = _f(8, "worlds stepped in lockstep by the collector")
    n_workers: int = _f(1, "collector worker processes (0 = in-process, no overlap with learning)")
    # --- networks
    actor_hidden: int = _f(64, "actor LSTM / MLP width")
    critic_hidden: int = _f(64, "critic LSTM / MLP width (64: 1.4x faster updates than 128)")
    critic_layout: str = _f(
        "agent",
        "centralized critic shape: agent = one stream per agent (weights shared) that reads "
        "every agent's observation and action ordered from its own, Q_i from its own head; "
        "joint = the paper's single trunk over all agents with one head giving every Q_i "
        "(with 5 UAVs its training success never left zero, see TRAINING.md)",
        choices=CRITIC_LAYOUTS,
    )
    conv_channels: int = _f(8, "filters of the 2x2 rangefinder conv layer")
    enc_dim: int = _f(8, "width of the [theta, phi] and xi encoders (paper: 8)")
    sharing: str = _f(
        "lower",
        "actor parameter sharing: lower = shared encoder, per-agent LSTM+head (paper); "
        "full = one actor for any number of UAVs; none = independent actors. rdpg forces full",
        choices=SHARING,
    )
    # --- learner
    lr_actor: float = _f(1e-3, "actor Adam learning rate (paper 0.01 diverges, see TRAINING.md)")
    lr_critic: float = _f(1e-3, "critic Adam learning rate (paper 0.01 diverges, see TRAINING.md)")
    gamma: float = _f(
        0.9, "discount factor (paper 0.99: the critic's action signal drowns, see TRAINING.md)"
    )
    tau: float = _f(0.05, "soft target update rate (paper 0.01: Q lags returns, see TRAINING.md)")
    batch_size: int = _f(
        64, "minibatch, sequences (paper 128; 64 x 40 is 4.5x faster than 128 x 80)"
    )
    window: int = _f(40, "trained steps per sequence, BPTT length (paper LSTM time step: 80)")
    burn_in: int = _f(10, "steps before the window that only warm up the LSTM state")
    buffer_capacity: int = _f(100_000, "replay capacity, env steps (paper: 1e5)")
    learning_starts: int = _f(5_000, "env steps collected before the first update")
    update_every: int = _f(100, "env steps collected per round (paper: 100)")
    updates_per_round: int = _f(1, "learner updates per round")
    grad_clip: float = _f(1.0, "gradient norm clip (0 = none)")
    action_reg: float = _f(
        0.01,
        "weight of the mean squared pre-tanh actor output in the actor loss (0 = off; "
        "stops the actor saturating at +-1, see TRAINING.md)",
    )
    n_step: int = _f(
        3, "n-step return length of the critic target (paper: 1; faster value propagation)"
    )
    bc_weight: float = _f(
        0.0,
        "demonstration guidance (not in the paper; 0 = off): weight of the mean squared "
        "distance between the actor's action and the scripted ray-gap expert's action "
        "(mardpg_sim.baselines.gap) on every replayed observation, added to the actor loss "
        "(DAgger labels + DDPG, see TRAINING.md)",
    )
    bc_weight_end: float = _f(0.0, "bc_weight after the linear decay")
    bc_decay_updates: int = _f(10_000, "learner updates of the linear bc_weight decay")
    lr_actor_end: float = _f(
        0.0, "actor learning rate at the end of --lr-decay-updates (> 0 when a decay is set)"
    )
    lr_decay_updates: int = _f(
        0, "learner updates of the linear actor learning-rate decay to --lr-actor-end"
    )
    actor_avg: float = _f(
        0.0,
        "actor weight averaging (not in the paper; 0 = off): decay of an exponential moving "
        "average of the actors' weights, updated after every actor step (warmed up as "
        "TensorFlow's EMA: decay min(d, (1+t)/(10+t)) t steps after a restart) and restarted "
        "from the online weights at each curriculum advance. Evaluation, best.pt, checkpoints' "
        "actors and export use the average; collection flies the online actors (TRAINING.md)",
    )
    twin_critic: bool = _f(
        False,
        "TD3's clipped double Q (not in the paper): a second critic, trained on the same target; "
        "the target takes the smaller of the two target critics' values, the actors follow the "
        "first critic (TRAINING.md)",
    )
    policy_delay: int = _f(1, "critic updates per actor + target-actor update (TD3: 2)")
    target_noise: float = _f(
        0.0, "TD3 target policy smoothing: Gaussian sigma on the target action (0 = off)"
    )
    target_noise_clip: float = _f(0.5, "clip of the target policy smoothing noise")
    # --- curriculum
    curriculum: str = _f(
        "",
        "curriculum stages UAVS:DENSITY,... ending at the target --uavs:--density, e.g. "
        "1:0.0,3:0.05,5:0.2 (empty = train on the target only); a stage advances when a "
        "held-out evaluation on its worlds reaches --curriculum-threshold. A stage before the "
        "target may add :COLLISION, its own collision extra in place of --collision-penalty "
        "(e.g. 1:0.0:-10,5:0.1,5:0.3)",
    )
    curriculum_threshold: float = _f(
        0.8, "held-out success on the current stage's worlds that advances the curriculum"
    )
    # --- exploration
    noise_start: float = _f(0.3, "Gaussian exploration sigma at the start (action units)")
    noise_end: float = _f(0.05, "Gaussian exploration sigma after the decay")
    noise_decay_steps: int = _f(500_000, "env steps of linear sigma decay")
    # --- evaluation, logging, checkpoints
    eval_every: int = _f(250, "updates between evaluations (0 = never)")
    eval_episodes: int = _f(8, "held-out worlds per evaluation")
    eval_seed: int = _f(1, "base seed of the held-out evaluation worlds (10**6 + base*10**4 + k)")
    checkpoint_every: int = _f(1000, "updates between checkpoints")
    keep_eval_actors: bool = _f(
        False,
        "also keep the actors of every evaluation on the target as RUN/evals/actors-UPDATES.pt, "
        "and their uniform weight average as RUN/evals/average.pt, the policy to fly (it reads "
        "as well as or better than the best kept evaluation on fresh worlds)",
    )
    log_every: int = _f(20, "updates between loss logs")
    ray: bool = _f(
        False,
        "run the collector workers as Ray actors (same episodes as the local pool; "
        "n_workers actors, one CPU each)",
    )
    ray_address: str = _f(
        "", "Ray head node HOST:PORT for --ray (empty = start Ray on this machine)"
    )
    device: str = _f(
        "auto",
        "learner device: auto = cuda when torch sees a GPU, else cpu; cpu; cuda (collection "
        "and evaluation always run on the CPU)",
        choices=DEVICES,
    )
    torch_threads: int = _f(
        1, "torch intra-op threads of the learner (1: the collector has the other core)"
    )
    init_actors: str = _f(
        "",
        "fine-tune: start the actors (and their targets) from this checkpoint (a .pt file, a run "
        "folder, or a model folder's actors.pt); the critic starts fresh. Network shape, sharing "
        "and spec must match",
    )
    run_dir: str = _f("", "run folder (default runs/<algo>-<scene>-<seed>-<time>)")

    # ------------------------------------------------------------------ derived
    @property
    def recurrent(self) -> bool:
        return bool(ALGOS[self.algo]["recurrent"])

    @property
    def centralized(self) -> bool:
        return bool(ALGOS[self.algo]["centralized"])

    @property
    def n_actors(self) -> int:
        """Actor modules: 1 with full sharing, else one per UAV."""
        return 1 if self.sharing == "full" else self.uavs

    @property
    def guided(self) -> bool:
        """The demonstration term is on (at some point of the bc_weight schedule)."""
        return self.bc_weight > 0 or self.bc_weight_end > 0

    def validate(self) -> TrainConfig:
        """Raise ValueError with one sentence on an impossible configuration; return self."""
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algorithm {self.algo!r}; expected one of {sorted(ALGOS)}")
        if self.scene not in SCENES:
            raise ValueError(f"unknown scene {self.scene!r}; expected one of {list(SCENES)}")
        if self.sharing not in SHARING:
            raise ValueError(f"unknown sharing {self.sharing!r}; expected one of {list(SHARING)}")
        if self.device not in DEVICES:
            raise ValueError(f"unknown device {self.device!r}; expected one of {DEVICES}")
        if self.critic_layout not in CRITIC_LAYOUTS:
            raise ValueError(
                f"unknown critic_layout {self.critic_layout!r}; expected one of {CRITIC_LAYOUTS}"
            )
        if not 0.0 < self.curriculum_threshold <= 1.0:
            raise ValueError(
                f"curriculum_threshold must lie in (0, 1], got {self.curriculum_threshold}"
            )
        from .curriculum import parse_schedule

        parse_schedule(
            self.curriculum, self.uavs, self.density, self.density_scale
        )  # one-line error
        if self.ray and self.n_workers < 1:
            raise ValueError(
                "--ray runs the collector workers as Ray actors: n_workers must be >= 1"
            )
        if self.algo == "rdpg" and self.sharing != "full":
            raise ValueError("rdpg (Ind-RDPG) uses one shared policy: sharing must be 'full'")
        positive = (
            "uavs",
            "max_steps",
            "n_envs",
            "actor_hidden",
            "critic_hidden",
            "conv_channels",
            "enc_dim",
            "batch_size",
            "window",
            "buffer_capacity",
            "update_every",
            "updates_per_round",
            "policy_delay",
            "n_step",
            "total_steps",
            "eval_episodes",
            "checkpoint_every",
            "log_every",
            "torch_threads",
        )
        for name in positive:
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in (
            "burn_in",
            "learning_starts",
            "noise_decay_steps",
            "eval_every",
            "n_workers",
            "bc_decay_updates",
            "lr_decay_updates",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        from mardpg_sim.density import check_density  # pure numpy, no pybullet

        check_density(self.density, self.density_scale)
        if not 0.0 < self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(f"gamma and tau must lie in (0, 1], got {self.gamma}, {self.tau}")
        if self.lr_actor <= 0 or self.lr_critic <= 0:
            raise ValueError("learning rates must be > 0")
        if self.lr_decay_updates > 0 and self.lr_actor_end <= 0:
            raise ValueError(
                f"--lr-decay-updates {self.lr_decay_updates} needs --lr-actor-end > 0, "
                f"got {self.lr_actor_end}"
            )
        if not 0.0 <= self.actor_avg < 1.0:
            raise ValueError(f"actor_avg is an averaging decay in [0, 1), got {self.actor_avg}")
        if self.buffer_capacity < self.max_steps:
            raise ValueError(
                f"buffer_capacity={self.buffer_capacity} must hold at least one episode "
                f"of max_steps={self.max_steps}"
            )
        if self.n_workers > self.n_envs:
            raise ValueError(f"n_workers={self.n_workers} exceeds n_envs={self.n_envs}")
        for name in (
            "noise_start",
            "noise_end",
            "range_sigma",
            "wall_minutes",
            "grad_clip",
            "action_reg",
            "bc_weight",
            "bc_weight_end",
            "target_noise",
            "target_noise_clip",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.response not in RESPONSES:
            raise ValueError(
                f"unknown response {self.response!r}; expected one of {list(RESPONSES)}"
            )
        if self.collision_penalty > 0:
            raise ValueError(f"collision_penalty must be <= 0, got {self.collision_penalty}")
        return self

    # --------------------------------------------------------------- (de)serialise
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = drop_retired(renamed(d, "train config"), "train config")
        # configs saved before a field existed ran with its value of that time
        d = {**{k: v for k, v in PREDATED.items() if k not in d}, **d}
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"train config has unknown fields {sorted(unknown)}")
        return cls(**d)

    def sim_config(self, uavs: int | None = None):
        """The simulator's SimConfig for this run (imports pybullet lazily)."""
        from mardpg_sim.core import RewardConfig, SimConfig

        reward = RewardConfig(
            arrival_bonus=self.arrival_bonus, collision_penalty=self.collision_penalty
        )
        return SimConfig(
            scene=self.scene,
            density=self.density,
            density_scale=self.density_scale,
            uavs=self.uavs if uavs is None else uavs,
            range_sigma=self.range_sigma,
            max_steps=self.max_steps,
            reward=reward,
            response=self.response,
            action_latency_s=self.action_latency_s,
        )


def renamed(d: dict[str, Any], what: str) -> dict[str, Any]:
    """``d`` with the :data:`RENAMED` fields under their current names (order kept); ValueError
    when a config holds both the old and the new name."""
    for old, new in RENAMED.items():
        if old in d and new in d:
            raise ValueError(f"{what} holds both {old!r} and its current name {new!r}")
    return {RENAMED.get(k, k): v for k, v in d.items()}


def drop_retired(d: dict[str, Any], what: str) -> dict[str, Any]:
    """``d`` without the :data:`RETIRED` options at their old defaults; ValueError naming the
    first one set to anything else (that config needs the research code it was made with); the
    :data:`RETIRED_AFTER_RUN` options are dropped at any value."""
    for name, default in RETIRED.items():
        if name in d and d[name] != default:
            raise ValueError(
                f"{what} sets {name}={d[name]!r}: that option was retired from mardpg_train "
                f"(only {name}={default!r} loads; see docs/notes/training-history.md)"
            )
    return {k: v for k, v in d.items() if k not in RETIRED and k not in RETIRED_AFTER_RUN}


def train_command(cfg: dict[str, Any]) -> str:
    """The ``mardpg train`` command line that reproduces a saved config (non-default fields)."""
    base = TrainConfig()
    cfg = renamed(cfg, "train config")
    parts = ["mardpg train"]
    for f in dataclasses.fields(TrainConfig):
        if f.name == "run_dir" or f.name not in cfg:
            continue
        v = cfg[f.name]
        if v != getattr(base, f.name):
            parts.append(f"--{f.name.replace('_', '-')} {v}")
    return " ".join(parts)


def help_of(f: dataclasses.Field) -> str:
    return str(f.metadata.get("help", f.name))
