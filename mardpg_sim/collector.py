"""Batched collectors: step K worlds at once, in-process (:class:`VecSim`) or across processes
(:class:`ProcVecSim`), with the same array API and auto-reset.

Seeds: world k's j-th episode uses a seed drawn from ``SeedSequence([seed, k, j])``,
reduced below :data:`mardpg_sim.evaluation.EVAL_SEED_BASE` so training worlds never repeat
the held-out evaluation worlds; a run is reproducible whatever the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from .core import MultiUAVSim, SimConfig
from .evaluation import EVAL_SEED_BASE


def episode_seed(seed: int, env_index: int, episode: int) -> int:
    """World seed of episode ``episode`` of world ``env_index``; always < EVAL_SEED_BASE."""
    state = np.random.SeedSequence([seed, env_index, episode]).generate_state(1)[0]
    return int(state) % EVAL_SEED_BASE


class VecSim:
    """K independent worlds in this process.

    reset() -> obs (K, n, obs_dim)
    step(action (K, n, 2)) -> (obs, reward (K, n), event (K, n), done (K, n),
                               active_before (K, n), episode_done (K,), final_obs)
    A world whose agents are all done is reset at once; its ``obs`` row is then
    the first observation of the next episode (``done``/``event`` describe the
    step that ended the old one) and ``final_obs`` (K, n, obs_dim) holds the last
    observation of every world before any reset (what a time-limit bootstrap needs).
    """

    def __init__(self, config: SimConfig, n_envs: int, seed: int, env_offset: int = 0):
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        self.config = config
        self.n_envs = n_envs
        self.seed = seed
        self.env_offset = env_offset
        self.sims = [MultiUAVSim(config) for _ in range(n_envs)]
        self.episodes = np.zeros(n_envs, dtype=np.int64)
        self.n_uavs = config.uavs

    def _reset_one(self, k: int) -> np.ndarray:
        s = episode_seed(self.seed, self.env_offset + k, int(self.episodes[k]))
        self.episodes[k] += 1
        return self.sims[k].reset(s)

    def reset(self) -> np.ndarray:
        return np.stack([self._reset_one(k) for k in range(self.n_envs)])

    def step(self, action: np.ndarray):
        K, n = self.n_envs, self.n_uavs
        obs = np.empty((K, n, self.config.spec.obs_dim), dtype=np.float32)
        rew = np.empty((K, n))
        ev = np.empty((K, n), dtype=np.int8)
        done = np.empty((K, n), dtype=bool)
        act_before = np.empty((K, n), dtype=bool)
        ep_done = np.zeros(K, dtype=bool)
        for k, sim in enumerate(self.sims):
            act_before[k] = sim.active
            obs[k], rew[k], ev[k], done[k] = sim.step(action[k])
        final_obs = obs.copy()
        for k, sim in enumerate(self.sims):
            if sim.all_done:
                ep_done[k] = True
                obs[k] = self._reset_one(k)
        return obs, rew, ev, done, act_before, ep_done, final_obs

    def close(self) -> None:
        for s in self.sims:
            s.close()


def _worker(conn, config: SimConfig, n_envs: int, seed: int, env_offset: int) -> None:
    vec = VecSim(config, n_envs, seed, env_offset)
    try:
        while True:
            cmd, data = conn.recv()
            if cmd == "reset":
                conn.send(vec.reset())
            elif cmd == "step":
                conn.send(vec.step(data))
            elif cmd == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        vec.close()
        conn.close()


class ProcVecSim:
    """Same API as :class:`VecSim`, worlds split across ``n_workers`` processes.

    ``step_async``/``step_wait`` let a learner update while the workers simulate.
    """

    def __init__(self, config: SimConfig, n_envs: int, seed: int, n_workers: int = 2):
        if not 1 <= n_workers <= n_envs:
            raise ValueError(f"n_workers must be in [1, n_envs={n_envs}], got {n_workers}")
        ctx = mp.get_context("spawn")
        split = np.array_split(np.arange(n_envs), n_workers)
        self.n_envs, self.n_uavs, self.config = n_envs, config.uavs, config
        self._slices = [(int(s[0]), int(s[-1]) + 1) for s in split]
        self._conns, self._procs = [], []
        for lo, hi in self._slices:
            a, b = ctx.Pipe()
            pr = ctx.Process(target=_worker, args=(b, config, hi - lo, seed, lo), daemon=True)
            pr.start()
            b.close()
            self._conns.append(a)
            self._procs.append(pr)

    def reset(self) -> np.ndarray:
        for c in self._conns:
            c.send(("reset", None))
        return np.concatenate([c.recv() for c in self._conns])

    def step_async(self, action: np.ndarray) -> None:
        for c, (lo, hi) in zip(self._conns, self._slices):
            c.send(("step", np.asarray(action[lo:hi])))

    def step_wait(self):
        parts = [c.recv() for c in self._conns]
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(parts[0])))

    def step(self, action: np.ndarray):
        self.step_async(action)
        return self.step_wait()

    def close(self) -> None:
        for c in self._conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
