"""Looking at a frame without classifying it: what the rig's session gate does before the link counts a
frame (:mod:`rig_sim.session`). A mixin of :class:`rths_common.link.codec.Link` (it uses the link's
message tables), kept apart because it is one job and changes no state.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import can

from rths_common.link.data_ids import check_e2e


class PeekMixin:
    """:meth:`peek` and :meth:`peeker` (mixed into Link)."""

    if TYPE_CHECKING:  # what this mixin uses of Link (set there)
        _by_id: dict[int, Any]
        _by_name: dict[str, Any]

    def peek(self, frame: can.Message) -> tuple[str, dict[str, float]] | None:
        """Name and values of an intact frame that another node sent (right ID, length and CRC, values
        in range), without counting it or touching the sequence state; ``None`` for any other frame.

        The rig's session gate (:mod:`rig_sim.session`) looks at a command before :meth:`classify`
        does, so that a frame it refuses leaves no trace in the alive-counter state of the session's
        own stream; what it passes on is then classified (and counted) as usual."""
        try:
            if frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id or frame.is_fd:
                return None
            info = self._by_id.get(frame.arbitration_id)
            data = frame.data
            if info is None or info.own or len(data) != info.length or frame.dlc != info.length:
                return None
            comp = info.compiled
            if comp is not None:
                values = comp.decode(data) if comp.crc_ok(data) else None
            elif check_e2e(data, info.data_ids):
                values = info.msg.decode(bytes(data), decode_choices=False, scaling=True)
                if any(not lo <= values[n] <= hi or (ch is not None and int(values[n]) not in ch)
                       for n, lo, hi, ch in info.ranges):
                    values = None
            else:
                values = None
        except Exception:  # noqa: BLE001 - classify() decides (and counts) what raises
            return None
        return None if values is None else (info.name, values)

    def peeker(self, name: str, signals: tuple[str, ...]) -> Callable[[can.Message], tuple | None]:
        """``peek(frame)``: :meth:`peek` specialised for message ``name``: the values of ``signals`` as
        a tuple for an intact frame of that message, else ``None`` (nothing counted, nothing changed);
        for the message checked on every command, without a dict on the way."""
        info = self._by_name[name]
        signals = tuple(signals)
        comp = info.compiled
        if comp is None or info.own:
            def peek_general(frame: can.Message) -> tuple | None:
                seen = self.peek(frame)
                return None if seen is None or seen[0] != name else tuple(seen[1][s] for s in signals)

            return peek_general
        decode = comp.tuple_decoder(signals)
        frame_id, length = info.frame_id, info.length

        def peek(frame: can.Message) -> tuple | None:
            if frame.arbitration_id != frame_id or frame.is_error_frame or frame.is_remote_frame \
                    or frame.is_extended_id or frame.is_fd:
                return None
            data = frame.data
            if len(data) != length or frame.dlc != length:
                return None
            try:
                values = decode(data)  # False: CRC error, None: out of range
            except Exception:  # noqa: BLE001 - classify() decides (and counts) what raises
                return None
            return values if values.__class__ is tuple else None

        return peek
