"""Sessions on the wire: who may drive the rig, which protocol both sides speak, and command freshness.

The rules both programs follow (the rig enforces them in :mod:`rig_sim.session`, the controller keeps
to them in :mod:`controller.runtime.session`; docs/protocol.md "Sessions"):

* a **session** is one controller run. Its nonce (``session_id``, 1..65535, random per run) goes into
  ``RTHS_Control`` and every ``RTHS_Command`` from the ARM on; ``session_id = 0`` is "no session": the
  null heartbeats (and ``rths ping``) before arming, which the rig answers only while nobody owns it;
* **ARM** carries the nonce, the sender's :func:`protocol_version` and the rig's current ``challenge``
  (from ``RIG_Session``). The rig takes it only in OFF, with its own protocol version and its current
  challenge; it then belongs to that session until it is back in OFF. The challenge is drawn anew
  whenever a session begins or ends, so an ARM from a recorded log (an old challenge) is refused;
* **freshness**: within a session each command's ``cycle_count`` (16 bits, modulo :data:`TICK_MODULO`)
  is 1..``max_gap`` ticks ahead of the last one the rig took: one per command, more after a stall.
  A repeat or a tick behind is stale (a replayed or injected frame), a jump beyond the stall bound is
  not a stall the rig could have ridden through; both are refused at the first frame;
* every refusal is counted under one of :data:`REFUSALS` and the last one is named in ``RIG_Session``.

The protocol version is a hash of the DBC's *message layout*, not of the file's bytes: every property
that decides what a frame's bits mean (IDs, lengths, each signal's position, width, byte order, sign,
scale, offset, range, value table, E2E data IDs) goes in, comments, attribute order, whitespace and
cycle-time attributes do not. Two files that a tool re-saved (or whose comments differ) speak the same
protocol and must interoperate; a scale changed on one side (``disp_m`` x 10) must not.
"""
from __future__ import annotations

import hashlib
import json
import secrets
from typing import Any

__all__ = ["TICK_MODULO", "REFUSALS", "protocol_version", "layout_description", "new_nonce", "tick_delta"]

TICK_MODULO = 1 << 16  # RTHS_Command.cycle_count is 16 bits (tests/unit/test_session.py checks the DBC)

# Refusal reasons, in the order of the DBC value table of RIG_Session.last_refusal (0 is NONE).
FOREIGN_SESSION = "foreign_session"    # a session other than the owner's (or none while owned)
STALE_TICK = "stale_tick"              # within the session: a repeated tick or one behind the last
TICK_JUMP = "tick_jump"                # within the session: ahead by more than the stall bound
STALE_CHALLENGE = "stale_challenge"    # ARM or RESET_FAULTS without the rig's current challenge
VERSION_MISMATCH = "version_mismatch"  # ARM from a controller whose DBC layout differs
NO_SESSION = "no_session"              # a frame of a session while the rig belongs to nobody
REFUSALS = (FOREIGN_SESSION, STALE_TICK, TICK_JUMP, STALE_CHALLENGE, VERSION_MISMATCH, NO_SESSION)
REFUSAL_CODE = {name: i + 1 for i, name in enumerate(REFUSALS)}
REFUSAL_NAME = {0: None, **{code: name for name, code in REFUSAL_CODE.items()}}


def layout_description(db: Any) -> list[Any]:
    """Everything of ``db`` (a cantools database) that decides what the bits of a frame mean."""
    from rths_common.link.codec import _data_ids

    out: list[Any] = []
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        sigs = []
        for s in sorted(msg.signals, key=lambda s: (s.start, s.name)):
            choices = sorted((int(k), str(v)) for k, v in (s.choices or {}).items())
            sigs.append([s.name, s.start, s.length, s.byte_order, bool(s.is_signed), repr(float(s.scale)),
                         repr(float(s.offset)), repr(s.minimum), repr(s.maximum), s.unit or "", choices])
        ids = _data_ids(msg)
        out.append([msg.name, msg.frame_id, bool(msg.is_extended_frame), msg.length, list(ids or ()), sigs])
    return out


def protocol_version(db: Any) -> int:
    """16 bits (1..65535) of the SHA-256 of :func:`layout_description`: the value ARM carries."""
    text = json.dumps(layout_description(db), separators=(",", ":"))
    word = int.from_bytes(hashlib.sha256(text.encode()).digest()[:2], "big")
    return word or 1  # 0 is kept for "unknown"


def new_nonce(avoid: int = 0) -> int:
    """A random 16-bit nonce, never 0 (no session) nor ``avoid`` (e.g. the challenge or owner seen)."""
    while True:
        n = secrets.randbelow(TICK_MODULO)
        if n not in (0, avoid):
            return n


def tick_delta(tick: int, last: int) -> int:
    """How far ``tick`` is ahead of ``last`` modulo 2**16, as -32768..32767 (<= 0: stale)."""
    d = (tick - last) % TICK_MODULO
    return d - TICK_MODULO if d >= TICK_MODULO // 2 else d
