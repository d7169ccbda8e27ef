"""Per-link fault injection between a runtime and its (mock) autopilot.

A :class:`LinkFaults` sits on both directions of one UAV's MAVLink link inside the
HIL bridge: every message passes through :meth:`LinkFaults.submit` and comes out of
:meth:`LinkFaults.due` when (and if) the faulty link delivers it.

* packet loss: each message is dropped with probability ``drop`` (both directions);
* latency and jitter: each message is held ``delay_ms + U(0, jitter_ms)`` ms
  (one way, each direction: the round trip is twice that); jitter can reorder
  messages, as on a real radio link;
* link outage: every message whose send time falls inside
  ``[outage_at_s, outage_at_s + outage_s)`` of episode time is lost, both ways;
* sensor dropout: each DISTANCE_SENSOR message (autopilot -> runtime) is not
  delivered with probability ``sensor_dropout``.

The lock-step clock beacon (SYSTEM_TIME, see :mod:`hil.lockstep_runtime`) never
passes through here: it stands for the simulator's clock, not for radio traffic.
All randomness comes from the ``np.random.Generator`` passed in.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import numpy as np

UPLINK, DOWNLINK = "up", "down"  # up: runtime -> autopilot, down: autopilot -> runtime


@dataclass(frozen=True)
class FaultConfig:
    drop: float = 0.0
    """Probability that a message is lost, each direction."""
    delay_ms: float = 0.0
    """One-way latency added to every message, ms."""
    jitter_ms: float = 0.0
    """Extra one-way latency drawn from U(0, jitter_ms), ms."""
    outage_s: float = 0.0
    """Length of a total link outage, s (0 = none)."""
    outage_at_s: float = 3.0
    """Episode time at which the outage starts, s."""
    sensor_dropout: float = 0.0
    """Probability that one DISTANCE_SENSOR message is not delivered."""

    def __post_init__(self) -> None:
        for name in ("drop", "sensor_dropout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a probability in [0, 1], got {v!r}"
                )
        for name in ("delay_ms", "jitter_ms", "outage_s", "outage_at_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a finite number >= 0, got {v!r}"
                )

    @property
    def any(self) -> bool:
        return bool(
            self.drop or self.delay_ms or self.jitter_ms or self.outage_s or self.sensor_dropout
        )

    def as_dict(self) -> dict:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


class LinkFaults:
    """The faulty link of one UAV. ``now`` arguments are bridge-clock seconds (virtual in
    lock-step)."""

    def __init__(self, cfg: FaultConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        self.episode_t0: float | None = None  # outage window is relative to this
        self._queue: list[tuple[float, int, str, object]] = []
        self._seq = itertools.count()
        self.counts = {
            f"{d}_{k}": 0
            for d in (UPLINK, DOWNLINK)
            for k in ("sent", "dropped", "outage", "delivered")
        }
        self.counts["sensor_dropped"] = 0

    def in_outage(self, now: float) -> bool:
        c = self.cfg
        if c.outage_s <= 0 or self.episode_t0 is None:
            return False
        t = now - self.episode_t0
        return c.outage_at_s <= t < c.outage_at_s + c.outage_s

    def submit(self, direction: str, msg, now: float) -> None:
        """Hand ``msg`` to the link at ``now``; it is lost or becomes due later (see
        :meth:`due`)."""
        c = self.cfg
        self.counts[f"{direction}_sent"] += 1
        if self.in_outage(now):
            self.counts[f"{direction}_outage"] += 1
            return
        if c.drop > 0 and self.rng.random() < c.drop:
            self.counts[f"{direction}_dropped"] += 1
            return
        if (
            c.sensor_dropout > 0
            and direction == DOWNLINK
            and msg.get_type() == "DISTANCE_SENSOR"
            and self.rng.random() < c.sensor_dropout
        ):
            self.counts["sensor_dropped"] += 1
            return
        delay_s = c.delay_ms / 1e3
        if c.jitter_ms > 0:
            delay_s += self.rng.uniform(0.0, c.jitter_ms / 1e3)
        heapq.heappush(self._queue, (now + delay_s, next(self._seq), direction, msg))

    def due(self, now: float) -> list[tuple[str, object]]:
        """(direction, message) pairs whose delivery time has come, in delivery order."""
        out = []
        q = self._queue
        while q and q[0][0] <= now + 1e-9:
            _t, _s, d, m = heapq.heappop(q)
            self.counts[f"{d}_delivered"] += 1
            out.append((d, m))
        return out

    @property
    def pending(self) -> int:
        return len(self._queue)
