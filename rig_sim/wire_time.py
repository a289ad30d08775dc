"""The rig node's wire: emulated CAN wire time and the bus-load accounting.

vcan and the hub carry a frame in no time; a real bus carries one frame at a time, each for its
worst-case length (:func:`rths_common.link.wire.frame_bits`, 135 bits for 8 bytes: 135 µs at 1 Mbit/s).
:class:`EmulatedWire` holds each frame the node sends until the wire has carried it (real time only: in
lockstep the rig's time is the controller's, and a wire time would only shift it). :class:`BusLoadMeter`
counts the bits of every frame sent and received, in total and per whole second of the node's time
base, for ``bus_load`` and ``bus_load_peak_1s`` in the node's report.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Iterator

import can

from rths_common.link.wire import frame_bits

__all__ = ["EmulatedWire", "BusLoadMeter"]

_NS = 1_000_000_000
_FRAME_BITS = tuple(frame_bits(n) for n in range(65))  # by data length (classical and FD lengths)


class EmulatedWire:
    """Frames on an emulated wire of ``bitrate`` bit/s: one at a time, each for its frame time."""

    def __init__(self, bitrate: int) -> None:
        self.bitrate = bitrate
        self._free_ns = 0                                    # when the wire is free again
        self._frames: deque[tuple[int, can.Message]] = deque()  # (end of transmission, frame)

    def __bool__(self) -> bool:
        return bool(self._frames)

    def put(self, msg: can.Message, due_ns: int) -> None:
        """``msg`` starts when it is due and the wire is free; it is received one frame time later."""
        start = max(due_ns, self._free_ns)
        self._free_ns = start + frame_bits(len(msg.data)) * _NS // self.bitrate
        self._frames.append((self._free_ns, msg))

    def next_done_ns(self) -> int | None:
        """When the frame on the wire now has been carried (None: the wire is idle)."""
        return self._frames[0][0] if self._frames else None

    def done(self, now_ns: int) -> Iterator[can.Message]:
        """The frames carried by ``now_ns``, in order (taken off the wire)."""
        while self._frames and self._frames[0][0] <= now_ns:
            yield self._frames.popleft()[1]

    def drain(self) -> list[can.Message]:
        """Every frame still on the wire (shutdown: they go out at once)."""
        out = [msg for _, msg in self._frames]
        self._frames.clear()
        return out


class BusLoadMeter:
    """Wire bits of the frames counted, in total and per whole second (windows aligned to time 0)."""

    def __init__(self, history_s: int = 3600) -> None:
        self.bits_total = 0
        self._win_index = 0
        self._win_bits = 0
        self._peak_bits: int | None = None
        self._history: deque[int] = deque(maxlen=history_s)

    def count(self, dlc: int, t_ns: int) -> None:
        """One frame of ``dlc`` bytes at ``t_ns`` since the start of the node's time base."""
        bits = _FRAME_BITS[dlc] if 0 <= dlc <= 64 else frame_bits(dlc)
        self.bits_total += bits
        index = t_ns // _NS
        if index != self._win_index:  # a window is complete
            self._peak_bits = max(self._peak_bits or 0, self._win_bits)
            self._history.append(self._win_bits)
            self._win_index = index
            self._win_bits = 0
        self._win_bits += bits

    def loads(self, span_s: float, bitrate: int) -> tuple[float | None, float | None, list[float]]:
        """(load over ``span_s``, highest load of a whole second, the load of each whole second), as
        fractions of ``bitrate``; None where there is nothing to say (no time, no whole second)."""
        load = self.bits_total / span_s / bitrate if span_s > 0 else None
        peak = self._peak_bits / bitrate if self._peak_bits else None
        return load, peak, [bits / bitrate for bits in self._history]
