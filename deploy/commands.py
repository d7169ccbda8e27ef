"""COMMAND_LONG with retries, as ground stations send it, and the COMMAND_ACKs that end them.

A command goes out with ``confirmation`` 0 and is sent again every :data:`RETRY_S`
(``confirmation`` 1, 2, ...) until a COMMAND_ACK echoing its ``command`` and our
``target_system`` arrives or :data:`TRIES` sends are spent: MAVSDK's pattern (3 tries
0.5 s apart). One command of each id is in flight at a time (an ACK names the command,
not the request). :meth:`CommandSender.send_every` is for set-up steps whose effect the
HEARTBEAT confirms (mode, armed): it issues the command afresh every ``every_s`` while
the step is not confirmed, because the command, its ACK or the HEARTBEAT may be lost.
"""

from __future__ import annotations

import logging
import math

from deploy import mavlink_io as mio

log = logging.getLogger("mardpg.fly")

RETRY_S = 0.5  # COMMAND_LONG retransmission interval without a COMMAND_ACK (MAVSDK)
TRIES = 3


class CommandSender:
    """COMMAND_LONG to ``target_system``'s autopilot component over pymavlink's ``mav``."""

    def __init__(self, mav, target_system: int, target_component: int = mio.MAV_COMP_ID_AUTOPILOT1):
        self.mav = mav
        self.target_system = target_system
        self.target_component = target_component
        # cmd -> (time of the last send, sends so far, the 7 params)
        self.pending: dict[int, tuple[float, int, tuple[float, ...]]] = {}
        self.next_cmd_t: dict[int, float] = {}
        self.results: dict[int, int] = {}  # the last COMMAND_ACK result per command
        self.retries = 0

    def send(self, cmd: int, *params: float, now: float) -> None:
        """Send ``cmd`` (confirmation 0); :meth:`retry` sends it again until it is acknowledged."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self.pending[cmd] = (now, 1, p)
        self.mav.command_long_send(self.target_system, self.target_component, cmd, 0, *p)

    def send_every(self, cmd: int, *params: float, now: float, every_s: float = 1.0) -> None:
        """Send ``cmd`` unless it is still being retried or was issued less than ``every_s`` ago."""
        if cmd in self.pending or now < self.next_cmd_t.get(cmd, -math.inf):
            return
        self.next_cmd_t[cmd] = now + every_s
        self.send(cmd, *params, now=now)

    def retry(self, now: float) -> None:
        """Resend every command whose ACK is :data:`RETRY_S` late; give up after :data:`TRIES`."""
        for cmd, (t, tries, p) in list(self.pending.items()):
            if now - t >= RETRY_S - 1e-6:
                if tries >= TRIES:
                    del self.pending[cmd]
                    log.warning("command %d not acknowledged after %d tries", cmd, tries)
                    continue
                self.pending[cmd] = (now, tries + 1, p)
                self.retries += 1
                self.mav.command_long_send(
                    self.target_system, self.target_component, cmd, tries, *p
                )

    def on_ack(self, m, now: float) -> None:
        """A COMMAND_ACK: ours when it targets us (or everyone, 0)."""
        if getattr(m, "target_system", 0) not in (0, self.target_system):
            return
        self.results[m.command] = m.result
        if m.command in self.pending:
            del self.pending[m.command]
            if m.result != mio.MAV_RESULT_ACCEPTED:
                log.warning("command %d answered with result %d", m.command, m.result)

    def in_flight(self, cmd: int) -> bool:
        return cmd in self.pending
