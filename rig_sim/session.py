"""The rig's session gate: which command and control frames it obeys (rules in rths_common.link.session).

:class:`RigSession` looks at every intact ``RTHS_Command`` and ``RTHS_Control`` before the link
classifies it (:meth:`rths_common.link.codec.Link.peek`): a refused frame is counted under its reason
and goes no further, so it neither drives the valve nor disturbs the alive-counter state of the owning
session's stream. A frame that is not intact (CRC, length, range) is left to the link, which counts it
as the E2E error it is (and the rig's command-error budget acts on it as before).

What passes:

* OFF (nobody owns the rig): commands of session 0 (null heartbeats, ``rths ping``); ARM with a session
  nonce, the rig's protocol version and its current challenge; RESET_FAULTS with the challenge;
* ARMED, RUNNING, FAULT (the owner is kept until RESET_FAULTS): the owner's commands, each 1..``max_gap``
  ticks ahead of the last one taken, and the owner's controls;
* RESET_FAULTS, in any state, from anyone who echoes the current challenge (never without it): it
  only ever brings a faulted rig to OFF (valve at null), and a rig whose controller died must be
  recoverable without restarting it.
"""
from __future__ import annotations

import logging
from typing import Any

from rig_sim.states import OFF
from rths_common.link.session import (
    FOREIGN_SESSION,
    NO_SESSION,
    REFUSAL_CODE,
    REFUSALS,
    STALE_CHALLENGE,
    STALE_TICK,
    TICK_JUMP,
    VERSION_MISMATCH,
    new_nonce,
    protocol_version,
    tick_delta,
)
from rths_common.link.values import ControlRequest

log = logging.getLogger(__name__)

_ARM, _RESET = int(ControlRequest.ARM), int(ControlRequest.RESET_FAULTS)


class RigSession:
    """Owner, challenge and freshness of one rig.

    Parameters
    ----------
    link:
        The rig's :class:`rths_common.link.codec.Link` (its DBC gives the protocol version).
    max_gap:
        The stall bound in ticks: the largest forward jump of ``cycle_count`` taken within a session,
        beyond the periods that passed on the rig's own clock since the last command it took (when the
        whole machine stops, rig and controller alike, the controller's tick comes back further ahead
        than the rig saw time pass; a longer silence has tripped the rig's watchdog already).
    period_ns:
        The controller period.
    """

    def __init__(self, link: Any, max_gap: int, period_ns: int):
        self.link = link
        self.version = protocol_version(link.db)
        self.max_gap = max(1, int(max_gap))
        self.period_ns = max(1, int(period_ns))
        self._last_ns = 0
        self.owner = 0
        self.challenge = new_nonce()
        self.last_tick: int | None = None
        self.refusals = {name: 0 for name in REFUSALS}
        self.last_refusal = 0
        self.news = True  # RIG_Session should go out (set on every change, cleared when sent)
        self._command_id = link.frame_id("RTHS_Command")
        self._peek_command = link.peeker("RTHS_Command", ("session_id", "cycle_count"))

    def admit(self, frame: Any, state: int, now_ns: int) -> bool:
        """Whether ``frame`` goes on to the link and the node (False: refused and counted)."""
        if frame.arbitration_id == self._command_id:  # every cycle: no dict on the way
            cmd = self._peek_command(frame)
            return True if cmd is None else self._command(int(cmd[0]), int(cmd[1]), now_ns)
        seen = self.link.peek(frame)
        if seen is None:
            return True  # not ours to judge: the link classifies and counts it
        name, v = seen
        if name == "RTHS_Command":
            return self._command(int(v["session_id"]), int(v["cycle_count"]), now_ns)
        if name == "RTHS_Control":
            return self._control(int(v["control_request"]), int(v["session_id"]), int(v["protocol_version"]),
                                 int(v["challenge_echo"]), state)
        return True

    def _command(self, session: int, tick: int, now_ns: int) -> bool:
        if self.owner == 0:
            return session == 0 or self._refuse(NO_SESSION)
        if session != self.owner:
            return self._refuse(FOREIGN_SESSION)
        if self.last_tick is not None:
            ahead = tick_delta(tick, self.last_tick)
            if ahead <= 0:
                return self._refuse(STALE_TICK)
            if ahead > self.max_gap + max(0, now_ns - self._last_ns) // self.period_ns:
                return self._refuse(TICK_JUMP)
        self.last_tick = tick
        self._last_ns = now_ns
        return True

    def _control(self, request: int, session: int, version: int, challenge: int, state: int) -> bool:
        if request == _RESET:  # from anyone with the current challenge (see the module docstring)
            return challenge == self.challenge or self._refuse(STALE_CHALLENGE)
        if self.owner != 0:
            return session == self.owner or self._refuse(FOREIGN_SESSION)
        if request != _ARM or session == 0 or state != OFF:
            return self._refuse(NO_SESSION)
        if version != self.version:
            log.warning("ARM refused: protocol version 0x%04x, this rig speaks 0x%04x (the DBC files differ)",
                        version, self.version)
            return self._refuse(VERSION_MISMATCH)
        if challenge != self.challenge:
            return self._refuse(STALE_CHALLENGE)
        return True

    def bind(self, session: int) -> None:
        """The node armed for ``session``: it owns the rig from now on (a fresh challenge)."""
        self.owner = session
        self.last_tick = None
        self.challenge = new_nonce(self.challenge)
        self.news = True
        log.info("rig owned by session 0x%04x", session)

    def release(self) -> None:
        """The rig is back in OFF: nobody owns it (a fresh challenge)."""
        if self.owner != 0:
            self.owner = 0
            self.last_tick = None
            self.challenge = new_nonce(self.challenge)
            self.news = True

    def _refuse(self, reason: str) -> bool:
        self.refusals[reason] += 1
        code = REFUSAL_CODE[reason]
        if code != self.last_refusal:
            self.last_refusal = code
            self.news = True
        return False

    def values(self) -> dict[str, int]:
        """The signals of ``RIG_Session``."""
        return {"session_id": self.owner, "protocol_version": self.version, "challenge": self.challenge,
                "last_refusal": self.last_refusal}
