"""The runtime's states and the transitions allowed between them (one table, checked).

::

    WAIT_LINK -> PREFLIGHT -> SET_MODE -> ARMING -> CLIMB -> POLICY -> ARRIVED [-> LANDING ->
    LANDED]
                                        (ArduPilot: ARMING -> TAKEOFF -> POLICY)
    CLIMB/POLICY/ARRIVED <-> HOLD (bad inputs or policy output)   any <-> LINK_LOST (no HEARTBEAT)
    POLICY/HOLD/ARRIVED -> STANDBY (the autopilot left OFFBOARD/GUIDED or disarmed: a pilot took
                                    over, a geofence breach, or a failsafe without --reengage)
    POLICY/HOLD/ARRIVED -> REENGAGE -> HOLD (--reengage: the autopilot left OFFBOARD/GUIDED after a
                                    pose or HEARTBEAT gap, its setpoint-loss failsafe; stream
                                    setpoints, ask for the mode again)
    WAIT_LINK/SET_MODE/ARMING/TAKEOFF -> FAILED (set-up refused or timed out)

A transition to the same state with a new reason is always allowed (it is logged). A
transition outside :data:`TRANSITIONS` is a bug in the runtime and raises.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable

log = logging.getLogger("mardpg.fly")


class State(enum.Enum):
    WAIT_LINK = "WAIT_LINK"
    PREFLIGHT = "PREFLIGHT"
    SET_MODE = "SET_MODE"
    ARMING = "ARMING"
    CLIMB = "CLIMB"
    TAKEOFF = "TAKEOFF"
    POLICY = "POLICY"
    HOLD = "HOLD"
    ARRIVED = "ARRIVED"
    LANDING = "LANDING"
    LANDED = "LANDED"
    LINK_LOST = "LINK_LOST"
    STANDBY = "STANDBY"
    REENGAGE = "REENGAGE"
    FAILED = "FAILED"

    def __str__(self) -> str:
        return self.value


S = State
# states in which the runtime flies the vehicle in OFFBOARD/GUIDED after set-up
FLYING = frozenset({S.POLICY, S.HOLD, S.ARRIVED})
# states a link loss can interrupt, and that LINK_LOST returns to when the HEARTBEAT is back
_LINKED = frozenset(
    {
        S.PREFLIGHT,
        S.SET_MODE,
        S.ARMING,
        S.CLIMB,
        S.TAKEOFF,
        S.POLICY,
        S.HOLD,
        S.ARRIVED,
        S.LANDING,
        S.STANDBY,
        S.REENGAGE,
    }
)

TRANSITIONS: dict[State, frozenset[State]] = {
    S.WAIT_LINK: frozenset({S.PREFLIGHT, S.FAILED}),
    S.PREFLIGHT: frozenset({S.SET_MODE, S.LINK_LOST}),
    S.SET_MODE: frozenset({S.ARMING, S.FAILED, S.LINK_LOST}),
    S.ARMING: frozenset({S.CLIMB, S.TAKEOFF, S.FAILED, S.LINK_LOST}),
    S.CLIMB: frozenset({S.POLICY, S.HOLD, S.LINK_LOST}),
    S.TAKEOFF: frozenset({S.POLICY, S.FAILED, S.LINK_LOST}),
    S.POLICY: frozenset({S.HOLD, S.ARRIVED, S.STANDBY, S.REENGAGE, S.LINK_LOST}),
    S.HOLD: frozenset({S.POLICY, S.CLIMB, S.ARRIVED, S.STANDBY, S.REENGAGE, S.LINK_LOST}),
    S.ARRIVED: frozenset({S.HOLD, S.LANDING, S.STANDBY, S.REENGAGE, S.LINK_LOST}),
    S.LANDING: frozenset({S.LANDED, S.LINK_LOST}),
    S.LANDED: frozenset(),
    S.LINK_LOST: _LINKED - {S.CLIMB, S.POLICY, S.ARRIVED},  # flying states resume through HOLD
    S.STANDBY: frozenset({S.HOLD, S.LINK_LOST}),
    S.REENGAGE: frozenset({S.HOLD, S.STANDBY, S.LINK_LOST}),
    S.FAILED: frozenset(),
}
TERMINAL = frozenset(s for s, nxt in TRANSITIONS.items() if not nxt)
_WARN = frozenset({S.HOLD, S.LINK_LOST, S.FAILED, S.STANDBY})


class IllegalTransition(RuntimeError):
    """A transition :data:`TRANSITIONS` does not allow (a bug in the runtime)."""


class StateMachine:
    """The current state, why it was entered and when; :meth:`to` checks the table and logs.

    ``on_transition(t_s, old, new, reason)`` is called for every change (the flight log).
    """

    def __init__(
        self, t0: float, on_transition: Callable[[float, str, str, str], None] | None = None
    ):
        self.t0 = t0
        self.state = S.WAIT_LINK
        self.reason = ""
        self.since = t0
        self.on_transition = on_transition

    def to(self, new: State, reason: str, now: float) -> None:
        old = self.state
        if new is old and reason == self.reason:
            return
        if new is not old and new not in TRANSITIONS[old]:
            raise IllegalTransition(
                f"state {old} -> {new} is not a transition of the runtime ({reason})"
            )
        t = now - self.t0
        line = f"t={t:7.2f}s state {old} -> {new}" + (f": {reason}" if reason else "")
        (log.warning if new in _WARN else log.info)(line)
        if self.on_transition is not None:
            self.on_transition(t, old.value, new.value, reason)
        self.state, self.reason, self.since = new, reason, now

    def age(self, now: float) -> float:
        return now - self.since
