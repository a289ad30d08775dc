"""Test helpers for the session rules (rths_common.link.session) on the controller side of a test."""
from __future__ import annotations

from collections.abc import Iterable

import can

from controller.runtime.session import ControllerSession
from rths_common.link.codec import Link


def note_rig_session(session: ControllerSession, link: Link, frames: Iterable[can.Message]) -> bool:
    """Feed the newest intact ``RIG_Session`` among ``frames`` to ``session`` (without counting any
    frame in ``link``); whether there was one."""
    newest = None
    for msg in frames:
        seen = link.peek(msg)
        if seen is not None and seen[0] == "RIG_Session":
            newest = seen[1]
    if newest is not None:
        session.note(newest)
    return newest is not None


class Peer:
    """The controller's side of a session for tests that drive a rig frame by frame: its link, its
    :class:`ControllerSession` (nonce, tag, the challenge seen) and ticks that advance by one."""

    def __init__(self, link: Link | None = None):
        self.link = link if link is not None else Link("RTHS")
        self.session = ControllerSession(self.link.db)
        self.k = 0

    def see(self, frames: Iterable[can.Message]) -> bool:
        return note_rig_session(self.session, self.link, frames)

    def control(self, request: int) -> can.Message:
        return self.link.encode("RTHS_Control", self.session.control(request))

    def command(self, volts: float = 0.0, mode: int = 1, tick: int | None = None) -> can.Message:
        """The next command (``tick`` forces its cycle_count; the session's own sequence goes on)."""
        t = self.session.tick(self.k)
        self.k += 1
        return self.link.encode("RTHS_Command", {"command_mode": mode, "valve_cmd_v": volts,
                                                 "cycle_count": t if tick is None else tick,
                                                 "session_id": self.session.tag})
