"""The training loop: rounds of (collect in workers ∥ learn), evaluation, logs, checkpoints.

One *round*: the collector thread steps the worlds (in worker processes) for
``update_every`` env steps with a snapshot of the actors taken at the round start, while
the main thread does ``updates_per_round`` learner updates on the replay as it was at the
round start; then the round's finished episodes enter the replay. The snapshot/lag makes
the overlap deterministic: the same seed gives the same updates with or without workers.

Run folder: ``config.json``, ``metrics.csv`` (long format: wall_s, env_steps, updates,
tag, value), ``eval.csv`` (one row per evaluation), ``tb/`` (TensorBoard),
``checkpoint.pt`` + ``replay-*.npz`` (resume), ``best.pt`` (best evaluation).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mardpg_core.spec import DEFAULT_SPEC, Spec

from .checkpoint import FORMAT, actors_meta, atomic_torch_save, average_actors
from .collect import Collector
from .config import TrainConfig
from .curriculum import next_stage, parse_schedule
from .learner import Learner, linear_schedule
from .malloc import retain_freed_memory
from .policy import NumpyPolicy
from .replay import EpisodeReplay

# fields that may change when a run is resumed (budget and housekeeping, not the algorithm)
RESUMABLE_OVERRIDES = (
    "total_steps",
    "wall_minutes",
    "eval_every",
    "eval_episodes",
    "checkpoint_every",
    "keep_eval_actors",
    "log_every",
    "torch_threads",
    "device",
    "ray",
    "ray_address",
)
EVAL_COLUMNS = (
    "wall_s",
    "env_steps",
    "updates",
    "episodes",
    "success_rate",
    "collision_rate",
    "trapped_rate",
    "path_efficiency",
    "mean_reward",
)


@contextlib.contextmanager
def quiet_c_stdout():
    """pybullet prints a line per world on the C-level stdout; silence it around evaluations."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)
        os.close(devnull)


def default_run_dir(cfg: TrainConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.algo}-{cfg.scene}-u{cfg.uavs}-s{cfg.seed}-{stamp}"


def load_run_config(run_dir: str | os.PathLike) -> TrainConfig:
    p = Path(run_dir)
    if not (p / "config.json").is_file() or not (p / "checkpoint.pt").is_file():
        raise FileNotFoundError(
            f"--resume {p}: not a run folder (needs config.json and checkpoint.pt)"
        )
    try:
        return TrainConfig.from_dict(json.loads((p / "config.json").read_text()))
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"--resume {p}: config.json is unreadable: {e}") from None


class Trainer:
    """Builds everything from a :class:`TrainConfig` (or resumes a run folder) and trains."""

    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: str | os.PathLike | None = None,
        resume: bool = False,
        spec: Spec = DEFAULT_SPEC,
        progress: bool = True,
        tensorboard: bool = True,
    ):
        self.cfg = cfg.validate()
        self.spec = spec
        self.run_dir = Path(run_dir or cfg.run_dir or default_run_dir(cfg))
        self.progress = progress
        torch.set_num_threads(cfg.torch_threads)
        retain_freed_memory()  # a third of an update was page faults under glibc's defaults
        self.learner = Learner(cfg, spec)
        hs = cfg.actor_hidden if cfg.recurrent else 0
        self.replay = EpisodeReplay(
            cfg.buffer_capacity, cfg.max_steps, cfg.uavs, spec.obs_dim, spec.act_dim, hs
        )
        self.stages = parse_schedule(cfg.curriculum, cfg.uavs, cfg.density, cfg.density_scale)
        self.stage = 0  # curriculum stage (0 = the target when there is no curriculum)
        self.env_steps = 0
        self.episodes = 0
        self.wall_s = 0.0
        self.best: dict | None = None
        self.last_eval: dict | None = None
        self._stop = False
        self._ep_window: list[dict] = []
        self._loss_window: list[dict] = []
        self.history: list[dict] = []  # per-update losses (tests use them)
        ckpt = None
        if resume:
            ckpt = self._read_checkpoint()
        else:
            if (self.run_dir / "checkpoint.pt").exists():
                raise ValueError(f"run folder {self.run_dir} already holds a run; use --resume")
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "config.json").write_text(cfg.to_json())
        if cfg.init_actors and ckpt is None:
            self._init_actors(cfg.init_actors)
        self.collector = Collector(cfg, cfg.sim_config())
        if ckpt is not None:
            self._apply_checkpoint(ckpt)
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.learner.n_updates)
        self._csv = open(self.run_dir / "metrics.csv", "a", newline="")  # noqa: SIM115
        self._csvw = csv.writer(self._csv)
        if self._csv.tell() == 0:
            self._csvw.writerow(["wall_s", "env_steps", "updates", "tag", "value"])

    # ------------------------------------------------------------------ schedule
    def sigma(self) -> float:
        c = self.cfg
        return linear_schedule(c.noise_start, c.noise_end, self.env_steps, c.noise_decay_steps)

    def _budget_left(self) -> bool:
        c = self.cfg
        if self.env_steps >= c.total_steps:
            return False
        return not (c.wall_minutes > 0 and self.wall_s >= c.wall_minutes * 60)

    # ------------------------------------------------------------------ one round
    def round(self) -> list[dict]:
        cfg = self.cfg
        vec = max(1, math.ceil(cfg.update_every / cfg.n_envs))
        # workers collect with a snapshot of the actors while this process learns
        self.collector.start(vec, self.sigma(), self.learner.actors, self.stage)
        losses = []
        if self.env_steps >= cfg.learning_starts and len(self.replay) > 0:
            for _ in range(cfg.updates_per_round):
                batch = self.replay.sample(
                    cfg.batch_size, cfg.window, cfg.burn_in, self.learner.rng
                )
                losses.append(self.learner.update(batch))
        episodes, stats = self.collector.wait()
        for ep in episodes:
            self.replay.add(ep)
        self.env_steps = self.collector.env_steps
        self.episodes += len(episodes)
        self._ep_window.extend(stats)
        self._loss_window.extend(losses)
        self.history.extend(losses)
        return losses

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict:
        from mardpg_sim.core import SimConfig

        cfg = self.cfg
        # paper reward for eval so mean_reward compares across runs with different extras
        sim_cfg = SimConfig(
            scene=cfg.scene,
            density=cfg.density,
            density_scale=cfg.density_scale,
            uavs=cfg.uavs,
            range_sigma=cfg.range_sigma,
            max_steps=cfg.max_steps,
            spec=self.spec,
            response=cfg.response,
            action_latency_s=cfg.action_latency_s,
        )
        st = self.stages[self.stage]
        final = self.stage == len(self.stages) - 1
        if not final:  # a curriculum stage is evaluated on its own (held-out) worlds
            sim_cfg = sim_cfg.replace(uavs=st.uavs, density=st.density)
        policy = NumpyPolicy(list(self.learner.actors_cpu().actors), name=cfg.algo)
        seeds = eval_seed_list(cfg.eval_seed, cfg.eval_episodes)
        with quiet_c_stdout():
            m = evaluate_policy(policy, sim_cfg, seeds)
        row = {
            "wall_s": round(self.wall_s, 1),
            "env_steps": self.env_steps,
            "updates": self.learner.n_updates,
            "episodes": self.episodes,
        }
        row.update({k: m.get(k) for k in EVAL_COLUMNS[4:]})
        self.last_eval = row
        path = self.run_dir / "eval.csv"
        new = not path.exists()
        with open(path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=EVAL_COLUMNS)
            if new:
                w.writeheader()
            w.writerow(row)
        for k in EVAL_COLUMNS[4:]:
            if row[k] is not None:
                self._log(f"eval/{k}", row[k])
        if len(self.stages) > 1:
            self._log("curriculum/stage", self.stage)
        key = (row["success_rate"], row["mean_reward"])
        # best.pt is the best policy on the target; earlier stages' worlds are easier. With a
        # demonstration warm-start that decays to 0, only the RL-only policies compete.
        rl_only = not (cfg.guided and cfg.bc_weight_end == 0.0 and self.learner.bc_weight() > 0)
        if (
            final
            and rl_only
            and (self.best is None or key > (self.best["success_rate"], self.best["mean_reward"]))
        ):
            self.best = row
            self._write_best()
        if final and cfg.keep_eval_actors:
            self._write_actors(row, self.run_dir / "evals" / f"actors-{row['updates']:06d}.pt")
            self._write_average(self.run_dir / "evals")
        nxt = next_stage(
            self.stage, len(self.stages), row["success_rate"], cfg.curriculum_threshold
        )
        if nxt != self.stage:
            print(
                f"curriculum: stage {self.stage + 1} ({st}) reached "
                f"{row['success_rate']:.2f} success at update {self.learner.n_updates}; "
                f"now stage {nxt + 1} ({self.stages[nxt]})",
                flush=True,
            )
            self.stage = nxt
            self.learner.reset_average()
        return row

    def _write_best(self) -> None:
        self._write_actors(self.best, self.run_dir / "best.pt")

    def _write_average(self, folder: Path) -> None:
        """``folder/average.pt``: the uniform weight average of every kept target evaluation's
        actors so far (not itself evaluated in the run: its ``eval`` is None)."""
        kept = sorted(folder.glob("actors-*.pt"))
        meta = actors_meta(self.cfg, self.spec, None, self._counters())
        meta["averaged"] = [p.name for p in kept]
        atomic_torch_save({"meta": meta, "actors": average_actors(kept)}, folder / "average.pt")

    def _write_actors(self, row: dict, path: Path) -> None:
        """The evaluated actors with the evaluation ``row`` in their meta (``mardpg eval`` and
        ``mardpg export`` read the file)."""
        path.parent.mkdir(exist_ok=True)
        meta = actors_meta(self.cfg, self.spec, row, self._counters())
        atomic_torch_save({"meta": meta, "actors": self.learner.actor_state_cpu()}, path)

    # ------------------------------------------------------------------ logging
    def _log(self, tag: str, value: float) -> None:
        step = self.learner.n_updates
        if self.writer is not None:
            self.writer.add_scalar(tag, value, step)
        self._csvw.writerow([round(self.wall_s, 2), self.env_steps, step, tag, f"{value:.6g}"])

    def _flush_logs(self, rates: dict[str, float]) -> None:
        if self._loss_window:
            for k in self._loss_window[0]:
                self._log(f"train/{k}", float(np.mean([d[k] for d in self._loss_window])))
        if self._ep_window:
            out = np.concatenate([s["outcome"] for s in self._ep_window])
            self._log("episode/reward", float(np.mean([s["return"] for s in self._ep_window])))
            self._log("episode/length", float(np.mean([s["length"] for s in self._ep_window])))
            self._log("episode/success_rate", float(np.mean(out == 1)))
            self._log("episode/collision_rate", float(np.mean(out == 2)))
            self._log("episode/trapped_rate", float(np.mean(out == 3)))
        self._log("train/exploration_sigma", self.sigma())
        if self.cfg.lr_decay_updates > 0:
            self._log("train/lr_actor", self.learner.lr_actor())
        for k, v in rates.items():
            self._log(f"perf/{k}", v)
        self._loss_window, self._ep_window = [], []
        self._csv.flush()
        if self.writer is not None:
            self.writer.flush()

    # ------------------------------------------------------------------ checkpoints
    def _counters(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "updates": self.learner.n_updates,
            "episodes": self.episodes,
            "wall_s": self.wall_s,
        }

    def save_checkpoint(self) -> Path:
        """Replay file first, then the checkpoint naming it (atomic renames), then old replays."""
        name = f"replay-{self.learner.n_updates:08d}-{self.env_steps:010d}.npz"
        self.replay.save(str(self.run_dir / name))
        meta = actors_meta(self.cfg, self.spec, self.last_eval, self._counters())
        ckpt = {
            "meta": meta,
            "actors": self.learner.actor_state_cpu(),
            "learner": self.learner.state_dict(),
            "collector": self.collector.state_dict(),
            "replay_file": name,
            "stage": self.stage,
            "best": self.best,
            "last_eval": self.last_eval,
        }
        path = self.run_dir / "checkpoint.pt"
        atomic_torch_save(ckpt, path)
        for old in self.run_dir.glob("replay-*.npz"):
            if old.name != name:
                old.unlink(missing_ok=True)
        return path

    def _read_checkpoint(self) -> dict:
        path = self.run_dir / "checkpoint.pt"
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"--resume: {path} cannot be read: {type(e).__name__}: {e}") from None
        meta = ckpt.get("meta", {}) if isinstance(ckpt, dict) else {}
        if meta.get("format") != FORMAT or "learner" not in ckpt:
            raise ValueError(f"--resume: {path} is not a full mardpg_train checkpoint")
        if meta["algo"] != self.cfg.algo:
            raise ValueError(
                f"--resume: {self.run_dir} is a {meta['algo']} run, not {self.cfg.algo}"
            )
        if meta["spec_hash"] != self.spec.hash():
            raise ValueError(
                f"--resume: {self.run_dir} was trained with spec {meta['spec_hash']}, "
                f"this build uses spec {self.spec.hash()}"
            )
        # the saved config as loading reads it (retired options dropped, predated fields filled)
        saved = TrainConfig.from_dict(meta["train_config"]).to_dict()
        diff = [
            k
            for k, v in self.cfg.to_dict().items()
            if k not in RESUMABLE_OVERRIDES and k != "run_dir" and saved[k] != v
        ]
        if diff:
            raise ValueError(
                f"--resume: settings differ from the saved run: {', '.join(sorted(diff))}"
            )
        return ckpt

    def _init_actors(self, path: str) -> None:
        """Load a checkpoint's actors into the learner's actors and target actors (fine-tuning)."""
        from .checkpoint import _load, resolve

        p = Path(path)
        if p.is_dir() and (p / "actors.pt").is_file():
            p = p / "actors.pt"
        d = _load(resolve(p))
        m, cfg = d["meta"], self.cfg
        want = {
            "sharing": cfg.sharing,
            "n_agents": cfg.uavs,
            "hidden_size": cfg.actor_hidden,
            "recurrent": cfg.recurrent,
            "conv_channels": cfg.conv_channels,
            "enc_dim": cfg.enc_dim,
            "actor_base": "none",
            "spec_hash": self.spec.hash(),
        }
        have = dict(m, actor_base=m.get("actor_base") or "none")  # residual actors are retired
        bad = [f"{k} {have.get(k)!r} (run: {v!r})" for k, v in want.items() if have.get(k) != v]
        if bad:
            raise ValueError(
                f"--init-actors {path}: the checkpoint's actors do not fit this run: "
                f"{', '.join(bad)}"
            )
        self.learner.actors.load_state_dict(d["actors"])
        self.learner.actors_targ.load_state_dict(d["actors"])
        self.learner.reset_average()

    def _apply_checkpoint(self, ckpt: dict) -> None:
        self.learner.load_state_dict(ckpt["learner"])
        rp = self.run_dir / ckpt["replay_file"]
        if not rp.is_file():
            raise FileNotFoundError(f"--resume: replay file {rp} is missing")
        self.replay.load(str(rp))
        self.collector.load_state_dict(ckpt["collector"])
        m = ckpt["meta"]
        self.env_steps, self.episodes, self.wall_s = m["env_steps"], m["episodes"], m["wall_s"]
        self.best, self.last_eval = ckpt.get("best"), ckpt.get("last_eval")
        self.stage = int(ckpt.get("stage", 0))

    # ------------------------------------------------------------------ main loop
    def _on_signal(self, signum, frame) -> None:
        if self._stop:  # second Ctrl-C: stop now
            raise KeyboardInterrupt
        self._stop = True

    def train(self) -> dict:
        cfg = self.cfg
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                handlers[s] = signal.signal(s, self._on_signal)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=cfg.total_steps,
                initial=self.env_steps,
                unit="step",
                dynamic_ncols=True,
                smoothing=0.05,
            )
        t_last = time.monotonic()
        u_mark, s_mark, t_mark = self.learner.n_updates, self.env_steps, t_last
        interrupted = False
        try:
            while self._budget_left() and not self._stop:
                u0 = self.learner.n_updates
                self.round()
                now = time.monotonic()
                self.wall_s += now - t_last
                t_last = now
                u1 = self.learner.n_updates
                if u1 // cfg.log_every > u0 // cfg.log_every and now > t_mark:
                    dt = now - t_mark
                    rates = {
                        "updates_per_s": (u1 - u_mark) / dt,
                        "agent_steps_per_s": (self.env_steps - s_mark) * cfg.uavs / dt,
                    }
                    self._flush_logs(rates)
                    u_mark, s_mark, t_mark = u1, self.env_steps, now
                    if bar is not None:
                        bar.set_postfix(
                            upd_s=f"{rates['updates_per_s']:.2f}",
                            eval_succ=self._succ_str(),
                            refresh=False,
                        )
                if cfg.eval_every and u1 // cfg.eval_every > u0 // cfg.eval_every:
                    self.evaluate()
                    t_last = time.monotonic()
                    self.wall_s += t_last - now
                    if bar is not None:
                        bar.set_postfix(eval_succ=self._succ_str(), refresh=False)
                if u1 // cfg.checkpoint_every > u0 // cfg.checkpoint_every:
                    self.save_checkpoint()
                if bar is not None:
                    bar.n = min(self.env_steps, cfg.total_steps)
                    bar.refresh()
            interrupted = self._stop
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
            for s, h in handlers.items():
                signal.signal(s, h)
        self.save_checkpoint()
        if self.best is None and self.learner.n_updates > 0 and cfg.eval_every:
            self.evaluate()
        return {
            "run_dir": str(self.run_dir),
            "interrupted": interrupted,
            **self._counters(),
            "best": self.best,
            "last_eval": self.last_eval,
        }

    def _succ_str(self) -> str:
        return "-" if self.last_eval is None else f"{self.last_eval['success_rate']:.2f}"

    def close(self) -> None:
        self.collector.close()
        if self.writer is not None:
            self.writer.close()
        self._csv.close()

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def eval_seed_list(base: int, episodes: int) -> list[int]:
    from mardpg_sim.evaluation import eval_seeds

    return eval_seeds(base, episodes)


def evaluate_policy(policy, sim_cfg, seeds: list[int]) -> dict:
    from mardpg_sim.evaluation import evaluate

    return evaluate(policy, sim_cfg, seeds)
