"""The controller's side of a session (rules in rths_common.link.session): its nonce, the rig's
``RIG_Session`` as last received, the fields of each control frame, and ticks that always advance.

A run draws one nonce. Commands carry ``session_id = 0`` (a heartbeat the rig answers while nobody owns
it) until the ARM is sent, the nonce from then on, and 0 again once STOP or RESET_FAULTS has been sent
(the rig is then nobody's). :meth:`check_before_arm` turns what ``RIG_Session`` says into the reason
this controller must not arm: another session owns the rig, or its protocol version differs.
"""
from __future__ import annotations

from typing import Any

from rths_common.link.codec import CRC_ERROR
from rths_common.link.session import REFUSAL_NAME, TICK_MODULO, new_nonce, protocol_version
from rths_common.link.values import ControlRequest

_ARM, _STOP, _RESET = int(ControlRequest.ARM), int(ControlRequest.STOP), int(ControlRequest.RESET_FAULTS)


class ControllerSession:
    """One run's session.

    Parameters
    ----------
    db:
        The controller's cantools database (its layout gives :attr:`version`).
    """

    def __init__(self, db: Any):
        self.version = protocol_version(db)
        self.nonce = new_nonce()
        self.tag = 0                  # session_id of the commands sent now
        self.seen = False             # a RIG_Session has arrived
        self.rig_owner = 0
        self.rig_version = 0
        self.rig_challenge = 0
        self.rig_refusal: str | None = None
        self._tick_base = 0
        self._last_tick = -1

    def note(self, values: dict[str, float]) -> None:
        """A usable ``RIG_Session`` arrived."""
        self.seen = True
        self.rig_owner = int(values["session_id"])
        self.rig_version = int(values["protocol_version"])
        self.rig_challenge = int(values["challenge"])
        self.rig_refusal = REFUSAL_NAME.get(int(values["last_refusal"]))

    @property
    def owned_by_other(self) -> bool:
        return self.seen and self.rig_owner not in (0, self.nonce)

    def check_before_arm(self, rig_state_name: str) -> tuple[str, str] | None:
        """``(reason, detail)`` if this controller must not arm the rig, else ``None``."""
        if self.owned_by_other:
            return ("rig_owned", f"rig owned by session 0x{self.rig_owner:04x} (rig state {rig_state_name}): "
                                 f"another controller is running a test on it (this one is 0x{self.nonce:04x})")
        if self.seen and self.rig_version != self.version:
            return ("protocol_mismatch", f"protocol version mismatch: this controller speaks 0x{self.version:04x}, "
                                         f"the rig 0x{self.rig_version:04x} (their DBC files differ in layout)")
        return None

    def control(self, request: int) -> dict[str, int]:
        """The signals of an ``RTHS_Control`` with ``request``; ARM starts the session's tag, STOP and
        RESET_FAULTS end it."""
        if request == _ARM:
            self.tag = self.nonce
        values = {"control_request": request, "session_id": self.nonce, "protocol_version": self.version,
                  "challenge_echo": self.rig_challenge}
        if request in (_STOP, _RESET):
            self.tag = 0
        return values

    def tick(self, clock_tick: int) -> int:
        """The command's ``cycle_count`` for the loop's clock tick (executed cycles + skipped deadlines).

        Heartbeats and the abort hold repeat the loop's tick; the wire's advances by one per command
        all the same (a repeat is stale to the rig), and by the skipped deadlines over a stall."""
        tick = clock_tick + self._tick_base
        if tick <= self._last_tick:
            self._tick_base += self._last_tick + 1 - tick
            tick = self._last_tick + 1
        self._last_tick = tick
        return tick % TICK_MODULO


def crc_hint(link: Any) -> str:
    """What to add to "the rig did not answer" when its frames arrive but fail their E2E CRC (a rig
    with another DBC or other E2E data IDs answers, and every answer is refused)."""
    bad = sum(link.stats.per_message[m][CRC_ERROR] for m in ("RIG_Feedback", "RIG_Status", "RIG_Session"))
    return (f" ({bad} frames from the rig arrived but failed their E2E CRC: does it use another DBC or "
            f"other E2E data IDs than this program?)") if bad else ""
