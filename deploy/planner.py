"""memplan on the aircraft: the sensed-memory planner, alone or as a learned policy's shield.

Behind the same interface as :class:`deploy.policy.OnnxPolicy` (``spec``, ``recurrent``,
``metadata``, ``reset_n``, ``step``) plus ``needs_pose = True``: the runtime then passes each
step's local position and goal (world frame x east, y north, z up, m; from
``LOCAL_POSITION_NED``) with the observation. numpy only, like the rest of ``deploy/``.

* ``mardpg fly --model memplan``: :class:`~mardpg_core.planner.MemoryPlannerPolicy`
  flies the UAV from its own rangefinder readings, position, goal and the geofence.
* ``mardpg fly --model onnx_models/mardpg --shield``: the ONNX actor proposes, memplan checks the
  proposal against its remembered hits and flies its own choice where the proposal fails.

The memory is world-frame ray hits: it is kept over a HOLD (an obstacle stays where it was
while the autopilot's position estimate is continuous) and cleared only when the runtime
starts over for a different team size.
"""

from __future__ import annotations

import numpy as np

from mardpg_core.frames import ned_to_sim
from mardpg_core.planner import SHIELD_PLANNER, MemoryPlannerPolicy
from mardpg_core.spec import DEFAULT_SPEC

PLANNER_NAMES = ("memplan",)


def parse_geofence(text: str | None):
    """``N0,E0,D0,N1,E1,D1`` (two opposite corners of a box in the local NED frame, m) -> the
    box in the world frame as (lo (3,), hi (3,)), or None for ``None``/``''``."""
    if not text:
        return None
    try:
        vals = np.array([float(x) for x in str(text).split(",")])
    except ValueError:
        vals = np.zeros(0)
    if vals.shape != (6,) or not np.all(np.isfinite(vals)):
        raise ValueError(
            f"--geofence must be six finite numbers N0,E0,D0,N1,E1,D1 in m, got {text!r}"
        )
    a, b = ned_to_sim(vals[:3]), ned_to_sim(vals[3:])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if np.any(hi - lo <= 0.0):
        raise ValueError(f"--geofence corners must span a box of positive size, got {text!r}")
    return lo, hi


class OnboardPlanner:
    """memplan for one UAV, or the safety shield of ``learned`` (an :class:`OnnxPolicy`)."""

    needs_pose = True

    def __init__(
        self,
        learned=None,
        geofence_m=None,
        arrival_radius_m: float = 2.0,
        range_sigma_m: float = 0.0,
    ) -> None:
        self.learned = learned
        self.spec = learned.spec if learned is not None else DEFAULT_SPEC
        settings = SHIELD_PLANNER if learned is not None else {}  # memplan alone: hits only
        self.planner = MemoryPlannerPolicy(self.spec, range_sigma_m=range_sigma_m, **settings)
        self.geofence = geofence_m
        self.arrival_radius_m = float(arrival_radius_m)
        self.recurrent = bool(learned.recurrent) if learned is not None else False
        base = dict(learned.metadata) if learned is not None else {"algo": "memplan"}
        base["planner"] = "memplan-shield" if learned is not None else "memplan"
        base["range_sigma_m"] = float(range_sigma_m)
        base["geofence_m"] = (
            None if geofence_m is None else [np.asarray(v).tolist() for v in geofence_m]
        )
        self.metadata = base
        self.vetoes = self.decisions = 0
        self._n = 0

    def reset_n(self, n: int) -> None:
        """Zero the learned policy's LSTM state; the hit memory survives unless ``n`` changes."""
        if self.learned is not None:
            self.learned.reset_n(n)
        if n != self._n:
            self.planner.reset_n(n)
            self._n = n

    def step(self, obs: np.ndarray, agent_ids: np.ndarray | None = None, *, pos_m, goal_m):
        """obs (m, obs_dim) of agents ``agent_ids`` at ``pos_m`` (m, 3) with goals ``goal_m``
        (m, 3) -> actions (m, 2)."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs must have shape (m, {self.spec.obs_dim}), got {obs.shape}")
        m = obs.shape[0]
        ids = np.arange(m) if agent_ids is None else np.asarray(agent_ids, dtype=np.int64)
        n = max(self._n, int(ids.max()) + 1 if ids.size else 0)
        if n != self._n:
            self.reset_n(n)
        full = np.zeros((n, self.spec.obs_dim), np.float32)
        pos = np.zeros((n, 3))
        goal = np.zeros((n, 3))
        full[ids], pos[ids], goal[ids] = obs, pos_m, goal_m
        active = np.zeros(n, dtype=bool)
        active[ids] = True
        mp, box, r = self.planner, self.geofence, self.arrival_radius_m
        if self.learned is None:
            return mp.plan(full, pos, goal, active, box, r)[ids].astype(np.float32)
        proposal = np.zeros((n, 2))
        proposal[ids] = self.learned.step(obs, ids)
        a, veto = mp.shield(proposal, full, pos, goal, active, box, r)
        self.vetoes += int(veto.sum())
        self.decisions += m
        return a[ids].astype(np.float32)


def check_model_args(model: str, shield: bool) -> None:
    """ValueError unless ``--model``/``--shield`` make sense together (fly, hil, the runtime)."""
    if shield and str(model) in PLANNER_NAMES:
        raise ValueError("--shield needs a learned --model (ONNX); memplan is the shield itself")


def load_runtime_policy(
    model: str,
    shield: bool = False,
    geofence_m=None,
    arrival_radius_m: float = 2.0,
    range_sigma_m: float = 0.0,
):
    """The runtime's policy for ``--model``: an :class:`OnnxPolicy`, memplan (``--model
    memplan``) or an ONNX policy under memplan's shield (``shield=True``; ``range_sigma_m``:
    the rangefinders' noise σ, so that the shield takes readings within 3σ of the maximum
    range as no return)."""
    from deploy.policy import OnnxPolicy

    check_model_args(model, shield)
    if str(model) in PLANNER_NAMES:
        return OnboardPlanner(None, geofence_m, arrival_radius_m, range_sigma_m)
    learned = OnnxPolicy(model)
    if not shield:
        return learned
    return OnboardPlanner(learned, geofence_m, arrival_radius_m, range_sigma_m)
