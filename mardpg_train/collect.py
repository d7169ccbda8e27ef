"""Experience collection for the learner: K worlds in worker processes, episodes out.

Built on :class:`mardpg_sim.core.MultiUAVSim` rather than ``mardpg_sim.collector`` because
the learner needs three things a generic collector does not give it:

- **seeds the trainer owns**: episode ``j`` of world ``e`` uses world seed
  ``(seed * 1_000_003 + j * K + e) % 10**6`` — always below the evaluation seeds (10^6+);
- **the final observation** of a finished episode (time-limit truncation bootstraps from it);
- **exact resume**: a world in the middle of an episode is restored by resetting its seed
  and replaying the actions taken so far (the simulator is deterministic given both).

Each worker process owns some worlds, a copy of the actors (refreshed every round from
the learner's snapshot), its exploration-noise RNG and the open episodes; it runs the whole
round (inference, noise, stepping, episode assembly) and ships finished episodes back, so
the learner's process never competes with collection for the GIL. Workers ignore SIGINT:
the trainer handles it and checkpoints.

The actors run as :class:`~mardpg_train.np_actor.NumpyActorGroup` (plain numpy, all worlds ×
all UAVs in one batched step, BLAS held to one thread); ``actor="torch"`` runs the
``ActorGroup`` itself under ``inference_mode`` (the reference the numpy one is tested against).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
import time
from typing import Any

import numpy as np

from mardpg_sim.evaluation import EVAL_SEED_BASE as EVAL_SEED_FLOOR

from .curriculum import parse_schedule, stage_slots

ACTOR_BACKENDS = ("numpy", "torch")
_BLAS_LIMITED = False


def _one_blas_thread() -> None:
    """numpy's BLAS on one thread in this process, from the first collector core on (kept):
    at the actor's sizes extra OpenBLAS threads add CPU time, not speed, and fight the
    learner for the cores."""
    global _BLAS_LIMITED
    if not _BLAS_LIMITED:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1, user_api="blas")
        _BLAS_LIMITED = True


def episode_seed(seed: int, episode: int, env: int, n_envs: int) -> int:
    return int((seed * 1_000_003 + episode * n_envs + env) % EVAL_SEED_FLOOR)


class CollectorCore:
    """The worlds of one worker, a copy of the actors, the noise RNG and the open episodes.

    Runs inside a worker process (or in the trainer's process with ``n_workers=0``): the
    whole round — inference, noise, stepping, episode assembly — happens here, so the
    learner's process never competes with collection for the GIL.
    """

    def __init__(
        self,
        cfg_dict: dict,
        sim_config,
        envs: list[int],
        n_envs: int,
        worker: int,
        actor: str = "numpy",
    ):
        from mardpg_sim.core import MultiUAVSim

        from .config import TrainConfig
        from .replay import Episode  # imports torch: here, not in the first round

        self._episode = Episode

        if actor not in ACTOR_BACKENDS:
            raise ValueError(f"collector actor {actor!r}: expected one of {ACTOR_BACKENDS}")
        _one_blas_thread()
        cfg = TrainConfig.from_dict(cfg_dict)
        self.cfg = cfg
        self.envs = list(envs)
        self.n_envs = n_envs
        self.k = len(self.envs)
        self.n = cfg.uavs
        self.backend = actor
        self._net_args = (
            sim_config.spec,
            cfg.uavs,
            cfg.sharing,
            cfg.actor_hidden,
            cfg.recurrent,
            cfg.conv_channels,
            cfg.enc_dim,
        )
        self.policy = None  # built on the first collect (from its snapshot, or a fresh init)
        self.recurrent = cfg.recurrent
        self.hs = cfg.actor_hidden if cfg.recurrent else 0
        self.rng = np.random.default_rng([cfg.seed, 3, worker])
        # curriculum: a stage flies m <= n UAVs in m of the n agent slots (curriculum.py)
        self.stages = parse_schedule(cfg.curriculum, cfg.uavs, cfg.density, cfg.density_scale)
        self.stage = 0
        self._sim_config = sim_config
        self._make_sim = MultiUAVSim
        self.ep_stage = np.zeros(self.k, np.int64)  # the stage of each world's open episode
        self.sims = [self._sim_for(0) for _ in self.envs]
        self.ep_idx = np.zeros(self.k, np.int64)
        self.obs = np.zeros((self.k, self.n, sim_config.spec.obs_dim), np.float32)
        self.active = np.zeros((self.k, self.n), bool)
        for i in range(self.k):
            self._reset_world(i)
        self.h = np.zeros((self.k, self.n, self.hs), np.float32)
        self.c = np.zeros((self.k, self.n, self.hs), np.float32)
        self.bufs = [self._empty(i) for i in range(self.k)]
        self.env_steps = 0
        # diagnostics for `mardpg bench train` (not checkpointed): flying UAVs stepped, episodes
        # finished and this process's CPU seconds in collect(): actor / sim.step / sim.reset
        self.cpu = dict(agent_steps=0, episodes=0, collect_s=0.0, actor_s=0.0, step_s=0.0)
        self.cpu["reset_s"] = 0.0

    def _load_actor(self, actor_state: dict | None) -> None:
        """Load the learner's snapshot (tensors or arrays); a fresh init when there is none."""
        if self.policy is None:
            if self.backend == "torch":
                from .networks import ActorGroup

                self.policy = ActorGroup(*self._net_args).requires_grad_(False)
            else:
                from .np_actor import NumpyActorGroup

                self.policy = NumpyActorGroup(*self._net_args)
                if actor_state is None:
                    from .networks import ActorGroup

                    actor_state = ActorGroup(*self._net_args).state_dict()
        if actor_state is None:
            return
        if self.backend == "torch":
            import torch

            self.policy.load_state_dict({k: torch.as_tensor(v) for k, v in actor_state.items()})
        else:
            self.policy.load_state_dict(actor_state)

    def _act(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Every world's UAVs one step: (actions (k, n, 2) float64, next h, next c)."""
        if self.backend == "numpy":
            a, h2, c2 = self.policy.step(self.obs, self.h, self.c)
            return a.astype(np.float64), h2, c2
        import torch

        with torch.inference_mode():
            o = torch.from_numpy(self.obs)
            st = (torch.from_numpy(self.h), torch.from_numpy(self.c)) if self.recurrent else None
            a, st = self.policy.step(o, st)
            a = a.numpy().astype(np.float64)
        if not self.recurrent:
            return a, None, None
        return a, st[0].numpy().copy(), st[1].numpy().copy()

    def counters(self) -> dict[str, float]:
        """Cumulative diagnostics since this core was built (see ``self.cpu``)."""
        return {"env_steps": self.env_steps, **self.cpu}

    def _sim_for(self, stage: int):
        st = self.stages[stage]
        if stage == len(self.stages) - 1:  # the target: the run's own simulator config
            return self._make_sim(self._sim_config)
        cfg = self._sim_config.replace(uavs=st.uavs, density=st.density)
        if st.collision_penalty is not None:  # the stage's own crash extra (curriculum.py)
            cfg = cfg.replace(
                reward=dataclasses.replace(cfg.reward, collision_penalty=st.collision_penalty)
            )
        return self._make_sim(cfg)

    def slots(self, i: int) -> np.ndarray:
        """The agent slots world ``i``'s open episode flies."""
        return stage_slots(self.stages[self.ep_stage[i]].uavs, self.n, int(self.ep_idx[i]))

    def _reset_world(self, i: int) -> None:
        """Start world ``i``'s next episode at the current stage."""
        if self.ep_stage[i] != self.stage:
            self.sims[i].close()
            self.sims[i] = self._sim_for(self.stage)
            self.ep_stage[i] = self.stage
        o = self.sims[i].reset(self.seed_of(i))
        sl = self.slots(i)
        self.obs[i] = 0.0
        self.obs[i][sl] = o
        self.active[i] = False
        self.active[i][sl] = True

    def _explore(self, a: np.ndarray, sigma: float) -> np.ndarray:
        """Exploration noise: per-step Gaussian of spread ``sigma``."""
        if sigma <= 0:
            return a
        return a + sigma * self.rng.normal(0.0, 1.0, size=a.shape)

    def seed_of(self, i: int, episode: int | None = None) -> int:
        ep = int(self.ep_idx[i]) if episode is None else episode
        return episode_seed(self.cfg.seed, ep, self.envs[i], self.n_envs)

    def _empty(self, i: int) -> dict[str, list]:
        return {
            "obs": [self.obs[i].copy()],
            "act": [],
            "rew": [],
            "term": [],
            "active": [],
            "h": [],
            "c": [],
            "event": [],
        }

    def collect(self, vec_steps: int, sigma: float, actor_state: dict | None, stage: int = 0):
        """Step every world ``vec_steps`` times; episodes that start from now on are of
        curriculum stage ``stage``. Returns (episodes, per-episode stats, env_steps)."""
        Episode = self._episode
        clock = time.process_time
        t_start = clock()
        self.stage = stage
        self._load_actor(actor_state)
        cpu = self.cpu
        episodes, stats = [], []
        for _ in range(vec_steps):
            t0 = clock()
            a, h2, c2 = self._act()
            cpu["actor_s"] += clock() - t0
            a = self._explore(a, sigma)
            a = (np.clip(a, -1.0, 1.0) * self.active[..., None]).astype(np.float32)
            cpu["agent_steps"] += int(self.active.sum())
            for i, sim in enumerate(self.sims):
                sl = self.slots(i)
                t0 = clock()
                o2, r, ev, done = self._step_world(i, a[i], sl)
                cpu["step_s"] += clock() - t0
                b = self.bufs[i]
                b["act"].append(a[i])
                b["rew"].append(r.astype(np.float32))
                b["term"].append((ev == 1) | (ev == 2))
                b["active"].append(self.active[i].copy())
                b["event"].append(ev)
                if self.recurrent:
                    b["h"].append(self.h[i].copy())
                    b["c"].append(self.c[i].copy())
                    self.h[i], self.c[i] = h2[i], c2[i]
                b["obs"].append(o2)
                self.active[i] = ~done
                self.obs[i] = o2
                if not sim.all_done:
                    continue
                ep = Episode(
                    np.stack(b["obs"]),
                    np.stack(b["act"]),
                    np.stack(b["rew"]),
                    np.stack(b["term"]),
                    np.stack(b["active"]),
                    np.stack(b["h"]) if self.recurrent else None,
                    np.stack(b["c"]) if self.recurrent else None,
                )
                episodes.append(ep)
                cpu["episodes"] += 1
                stats.append(
                    {
                        "seed": self.seed_of(i),
                        "env": self.envs[i],
                        "length": len(b["act"]),
                        "return": float(ep.rew[:, sl].sum(0).mean()),
                        "outcome": np.stack(b["event"]).max(0)[sl],
                        "stage": int(self.ep_stage[i]),
                    }
                )
                self.ep_idx[i] += 1
                t0 = clock()
                self._reset_world(i)
                cpu["reset_s"] += clock() - t0
                self.h[i] = 0.0
                self.c[i] = 0.0
                self.bufs[i] = self._empty(i)
            self.env_steps += self.k
        cpu["collect_s"] += clock() - t_start
        return episodes, stats, self.env_steps

    def _step_world(self, i: int, a: np.ndarray, sl: np.ndarray):
        """Step world ``i`` with the slots' actions ``a`` (n, 2); results scattered to n slots."""
        o, r, ev, done = self.sims[i].step(a[sl])
        if sl.size == self.n:
            return o, r, ev, done
        o2, r2 = np.zeros((self.n, o.shape[1]), o.dtype), np.zeros(self.n, r.dtype)
        ev2, done2 = np.zeros(self.n, ev.dtype), np.ones(self.n, bool)
        o2[sl], r2[sl], ev2[sl], done2[sl] = o, r, ev, done
        return o2, r2, ev2, done2

    def state_dict(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "ep_stage": self.ep_stage.copy(),
            "envs": list(self.envs),
            "ep_idx": self.ep_idx.copy(),
            "obs": self.obs.copy(),
            "h": self.h.copy(),
            "c": self.c.copy(),
            "active": self.active.copy(),
            "env_steps": self.env_steps,
            "rng": self.rng.bit_generator.state,
            "bufs": [{k: [np.asarray(x) for x in v] for k, v in b.items()} for b in self.bufs],
        }

    def load_state_dict(self, d: dict[str, Any]) -> bool:
        """Restore: reset each world to its episode seed and replay the actions taken so far."""
        if list(d["envs"]) != self.envs:
            raise ValueError("resume: collector worlds are split differently (n_envs/n_workers)")
        self.ep_idx = np.asarray(d["ep_idx"]).copy()
        self.h, self.c = d["h"].copy(), d["c"].copy()
        self.active = d["active"].copy()
        self.env_steps = int(d["env_steps"])
        self.rng.bit_generator.state = d["rng"]
        self.bufs = [{k: list(v) for k, v in b.items()} for b in d["bufs"]]
        # each world replays its open episode at the stage it was started in
        self.stage = int(d.get("stage", 0))
        ep_stage = np.asarray(d.get("ep_stage", np.zeros(self.k, np.int64)))
        for i in range(self.k):
            self.stage, keep = int(ep_stage[i]), self.stage
            self._reset_world(i)
            self.stage = keep
            sl = self.slots(i)
            o = self.obs[i]
            for a in self.bufs[i]["act"]:
                o, *_ = self._step_world(i, np.asarray(a), sl)
            self.obs[i] = o
        self.active = d["active"].copy()
        return bool(np.array_equal(self.obs, d["obs"]))

    def close(self) -> None:
        for s in self.sims:
            s.close()
        self.sims = []


def _worker(conn, args) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # pybullet prints a line per world on the C stdout; keep the trainer's terminal clean
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    import torch

    from .malloc import retain_freed_memory

    torch.set_num_threads(1)
    retain_freed_memory()
    core = None
    try:
        core = CollectorCore(*args)
        conn.send(("ok", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                break
            try:
                conn.send(("ok", getattr(core, cmd)(*arg)))
            except Exception as e:  # noqa: BLE001 - shipped back to the driver
                conn.send(("error", f"{type(e).__name__}: {e}"))
    except Exception as e:  # noqa: BLE001
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        if core is not None:
            core.close()
        conn.close()


class Collector:
    """K worlds over ``n_workers`` processes (0 = in this process, no overlap with learning).

    ``start(vec_steps, sigma, actors)`` ships a snapshot of the actors and returns at once;
    ``wait()`` gathers (episodes, stats) in world order. Between the two the trainer learns.
    ``actor``: the workers' actor implementation (:data:`ACTOR_BACKENDS`, numpy by default).
    """

    def __init__(self, cfg, sim_config, actor: str = "numpy"):
        if actor not in ACTOR_BACKENDS:
            raise ValueError(f"collector actor {actor!r}: expected one of {ACTOR_BACKENDS}")
        self.n_envs = cfg.n_envs
        self.n_workers = cfg.n_workers
        self.env_steps = 0
        nw = max(1, cfg.n_workers)
        bounds = np.linspace(0, cfg.n_envs, nw + 1).astype(int)
        splits = [list(range(int(a), int(b))) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        self._local: CollectorCore | None = None
        self._conns: list = []
        self._procs: list = []
        self._pending: tuple | None = None
        if cfg.n_workers == 0:
            self._local = CollectorCore(cfg.to_dict(), sim_config, splits[0], cfg.n_envs, 0, actor)
            return
        if getattr(cfg, "ray", False):  # the same workers as Ray actors (ray_collect.py)
            from .ray_collect import RayConn, init_ray

            ray = init_ray(cfg.ray_address)
            for w, envs in enumerate(splits):
                args = (cfg.to_dict(), sim_config, envs, cfg.n_envs, w, actor)
                self._conns.append(RayConn(ray, args))
            for c in self._conns:
                self._recv(c)
            return
        ctx = mp.get_context("forkserver" if os.name == "posix" else "spawn")
        for w, envs in enumerate(splits):
            parent, child = ctx.Pipe()
            args = (cfg.to_dict(), sim_config, envs, cfg.n_envs, w, actor)
            p = ctx.Process(target=_worker, args=(child, args), daemon=True, name=f"collector-{w}")
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        for c in self._conns:
            self._recv(c)

    @staticmethod
    def _recv(conn):
        try:
            status, res = conn.recv()
        except EOFError:
            raise RuntimeError("collector worker died") from None
        if status != "ok":
            raise RuntimeError(f"collector worker failed: {res}")
        return res

    def _call_all(self, cmd: str, args: list[tuple]) -> list:
        if self._local is not None:
            return [getattr(self._local, cmd)(*args[0])]
        for c, a in zip(self._conns, args, strict=True):
            c.send((cmd, a))
        return [self._recv(c) for c in self._conns]

    def start(self, vec_steps: int, sigma: float, actors, stage: int = 0) -> None:
        # numpy arrays: the workers' actor reads them as they are (and pickles them cheaply)
        state = {k: v.detach().cpu().numpy().copy() for k, v in actors.state_dict().items()}
        if self._local is not None:
            self._pending = ("local", self._local.collect(vec_steps, sigma, state, stage))
            return
        for c in self._conns:
            c.send(("collect", (vec_steps, sigma, state, stage)))
        self._pending = ("remote", None)

    def wait(self) -> tuple[list, list[dict]]:
        kind, res = self._pending
        self._pending = None
        results = [res] if kind == "local" else [self._recv(c) for c in self._conns]
        episodes, stats = [], []
        for eps, st, _ in results:
            episodes.extend(eps)
            stats.extend(st)
        self.env_steps = sum(r[2] for r in results)
        return episodes, stats

    def state_dict(self) -> list[dict]:
        return self._call_all("state_dict", [()] * max(1, len(self._conns)))

    def counters(self) -> dict[str, float]:
        """The workers' :meth:`CollectorCore.counters`, summed (diagnostics, not checkpointed)."""
        out: dict[str, float] = {}
        for c in self._call_all("counters", [()] * max(1, len(self._conns))):
            for k, v in c.items():
                out[k] = out.get(k, 0) + v
        return out

    def load_state_dict(self, states: list[dict]) -> None:
        if len(states) != max(1, len(self._conns)):
            raise ValueError("resume: the checkpoint was made with a different n_workers")
        ok = self._call_all("load_state_dict", [(s,) for s in states])
        if not all(ok):
            raise ValueError("resume: the restored worlds do not reproduce the saved observations")
        self.env_steps = sum(int(s["env_steps"]) for s in states)

    def close(self) -> None:
        if self._local is not None:
            self._local.close()
            self._local = None
        for c in self._conns:
            try:
                c.send(("close", ()))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
        self._conns, self._procs = [], []
