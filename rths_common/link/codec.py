"""The wire protocol: DBC codec, AUTOSAR E2E profile 2 protection, frame classification, freshness.

Both processes import this module; ``dbc/rths.dbc`` (installed as ``rths_dbc``) is the only place a frame
layout lives. Encoding is strict (cantools checks every value against the DBC range). Receiving never
raises: every frame lands in exactly one class of :data:`FRAME_CLASSES` and is counted.

E2E profile 2 is defined by ``cantools.autosar`` (CRC-8H2F over bytes 1..7 plus the data ID that the
message's 16-entry DataIDList, the DBC attribute ``E2E_DataIDList``, gives for the alive counter:
:mod:`rths_common.link.data_ids`). The alive counter is the 4-bit signal ``e2e_counter`` in the low
nibble of byte 1, the CRC the signal ``e2e_crc`` in byte 0. :meth:`Link.peek` looks at a frame without
classifying it (:mod:`rths_common.link.peek`).

Per message, :class:`Link` compiles a codec from the DBC once (:mod:`rths_common.link.compiled`: shifts,
masks and a CRC table, bit-exact to cantools and tested against it); a message it cannot compile
(big-endian, multiplexed, float signals, not 8 bytes) goes through cantools itself.
"""
from __future__ import annotations

import inspect
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import can
import cantools

from rths_common.errors import DbcError
from rths_common.link.compiled import CompiledMessage, describe_bad_value, unsupported_reason
from rths_common.link.data_ids import _data_ids, apply_e2e, check_e2e  # noqa: F401 - re-exported
from rths_common.link.peek import PeekMixin

log = logging.getLogger(__name__)

# Every received frame is put in exactly one of these classes (the order is the order of the checks).
VALID = "valid"
COUNTER_JUMP = "counter_jump"      # intact and fresh, but frames were lost before it (data is usable)
COUNTER_REPEAT = "counter_repeat"  # same alive counter as the last one: stale, data not used
CRC_ERROR = "crc_error"
WRONG_LENGTH = "wrong_length"
UNKNOWN_ID = "unknown_id"          # also remote, error, extended-ID and FD frames: we define none of them
OUT_OF_RANGE = "out_of_range"      # decodes, but a value is outside its DBC min/max or value table
NOT_FOR_US = "not_for_us"          # a frame of our protocol sent by our own node (echo / other controller)
FRAME_CLASSES = (VALID, COUNTER_JUMP, COUNTER_REPEAT, CRC_ERROR, WRONG_LENGTH, UNKNOWN_ID, OUT_OF_RANGE,
                 NOT_FOR_US)
USABLE = frozenset((VALID, COUNTER_JUMP))

E2E_CRC = "e2e_crc"
E2E_COUNTER = "e2e_counter"
COUNTER_MODULO = 16

# The protocol this program speaks: message name -> signals it must define.
REQUIRED = {
    "RTHS_Control": ("control_request", "session_id", "protocol_version", "challenge_echo"),
    "RTHS_Command": ("command_mode", "valve_cmd_v", "cycle_count", "session_id"),
    "RIG_Feedback": ("command_counter_echo", "disp_m", "force_n"),
    "RIG_Status": ("rig_state", "first_fault", "rx_error_count", "rig_time_s"),
    "RIG_Hydraulics": ("p_a_pa", "p_b_pa", "supply_pa", "valve_current_a"),
    "RIG_Session": ("session_id", "protocol_version", "challenge", "last_refusal"),
}
SENDER = {"RTHS_Control": "RTHS", "RTHS_Command": "RTHS", "RIG_Feedback": "RIG", "RIG_Status": "RIG",
          "RIG_Hydraulics": "RIG", "RIG_Session": "RIG"}


def default_dbc_path() -> Path:
    """The DBC shipped with the package."""
    import rths_dbc

    return rths_dbc.dbc_path()


def load_database(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load and check the protocol DBC (cantools strict mode). Errors name the file and the problem."""
    path = Path(path) if path is not None else default_dbc_path()
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except FileNotFoundError as err:
        raise DbcError(f"{path}: DBC file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise DbcError(f"{path}: cannot read DBC file: {err}") from err
    except Exception as err:  # cantools raises ParseError, Error, ValueError ... for broken files
        raise DbcError(f"{path}: not a valid DBC file: {err}") from err
    for name, signals in REQUIRED.items():
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise DbcError(f"{path}: message {name} is missing (this program needs "
                           f"{', '.join(REQUIRED)})") from None
        have = {s.name for s in msg.signals}
        missing = [s for s in (E2E_CRC, E2E_COUNTER, *signals) if s not in have]
        if missing:
            raise DbcError(f"{path}: message {name} lacks signal(s) {', '.join(missing)}")
        if msg.length != 8:
            raise DbcError(f"{path}: message {name} must be 8 bytes, is {msg.length}")
        try:
            ids = _data_ids(msg)
        except ValueError as err:
            raise DbcError(f"{path}: message {name}: {err}") from None
        if ids is None:
            raise DbcError(f"{path}: message {name} has no E2E_DataIDList attribute")
    return db


_Message = can.Message
# python-can's documented parameter order, as far as the frames of this module need it: positional
# arguments cost a third less than keywords; should a release change the order, keywords are used
_POSITIONAL = tuple(inspect.signature(can.Message).parameters)[:8] == (
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
    "data")


def _new_message(frame_id: int, data: bytearray) -> can.Message:
    """The frame :meth:`Link.encode` returns: a standard-ID data frame."""
    if _POSITIONAL:
        return _Message(0.0, frame_id, False, False, False, None, None, data)
    return _Message(arbitration_id=frame_id, data=data, is_extended_id=False)  # pragma: no cover


@dataclass(slots=True)
class Received:
    """The outcome of classifying one frame: its class, message name (if known) and decoded values."""

    kind: str
    name: str | None = None
    values: dict[str, float] | None = None
    counter: int | None = None
    lost: int = 0  # frames missing before this one (counter jumps)

    @property
    def usable(self) -> bool:
        return self.kind in USABLE


@dataclass(slots=True)
class _MsgInfo:
    msg: Any
    data_ids: tuple[int, ...]
    ranges: list[tuple[str, float, float, frozenset[int] | None]]
    own: bool  # sent by this node: classified not_for_us on receipt
    # cantools' name/frame_id/length are properties: read once, not per frame
    name: str = ""
    frame_id: int = 0
    length: int = 0
    compiled: CompiledMessage | None = None  # None: cantools encodes and decodes this message
    tx_counter: int = 0
    rx_counter: int | None = None
    rx_newest_ns: int | None = None


@dataclass
class LinkStats:
    """Counters per frame class, per message, and lost frames (from counter jumps)."""

    classes: dict[str, int] = field(default_factory=lambda: {k: 0 for k in FRAME_CLASSES})
    per_message: dict[str, dict[str, int]] = field(default_factory=dict)
    lost_frames: int = 0
    sent: dict[str, int] = field(default_factory=dict)
    received_total: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"received_total": self.received_total, "sent": dict(self.sent),
                "classes": dict(self.classes), "lost_frames": self.lost_frames,
                "per_message": {k: dict(v) for k, v in self.per_message.items()}}

    @property
    def errors(self) -> dict[str, int]:
        """Every class except the good ones: what a user reads as "error counters"."""
        return {k: v for k, v in self.classes.items() if k != VALID}


class Link(PeekMixin):
    """Encode outgoing and classify incoming frames for one node (``"RTHS"`` or ``"RIG"``).

    Parameters
    ----------
    node:
        This endpoint's DBC node name; frames sent by this node are classified ``not_for_us`` on receipt.
    db:
        A database from :func:`load_database` (loaded once, shared).
    resync_after_s:
        A message whose newest valid frame is older than this accepts any counter on its next frame
        (a restarted sender must not look like a counter jump forever).
    compiled:
        Use the codec compiled from the DBC where it can (default). ``False`` runs every message through
        cantools: the reference the compiled codec is tested and benchmarked against.
    """

    def __init__(self, node: str, db: cantools.database.can.Database | None = None, *,
                 resync_after_s: float = 0.5, compiled: bool = True):
        if node not in ("RTHS", "RIG"):
            raise ValueError(f"expected node 'RTHS' or 'RIG', got {node!r}")
        self.node = node
        self.db = db if db is not None else load_database()
        self.resync_after_ns = int(resync_after_s * 1e9)
        self._by_id: dict[int, _MsgInfo] = {}
        self._by_name: dict[str, _MsgInfo] = {}
        #: messages that go through cantools instead of the compiled codec, and why
        self.fallback_reasons: dict[str, str] = {}
        for msg in self.db.messages:
            try:
                data_ids = _data_ids(msg)
            except ValueError:
                data_ids = None  # load_database refuses such a file; a database built otherwise: 0
            ranges = []
            for sig in msg.signals:
                if sig.name in (E2E_CRC, E2E_COUNTER):
                    continue
                # half an LSB of slack: a DBC bound that is not an exact multiple of the scale
                # (10 V at 10/32767 V/LSB) must not reject its own quantized value
                slack = 0.5 * abs(float(sig.scale))
                lo = -math.inf if sig.minimum is None else float(sig.minimum) - slack
                hi = math.inf if sig.maximum is None else float(sig.maximum) + slack
                choices = frozenset(int(k) for k in sig.choices) if sig.choices else None
                ranges.append((sig.name, lo, hi, choices))
            info = _MsgInfo(msg, data_ids if data_ids is not None else (0,) * 16, ranges, SENDER.get(msg.name) == node,
                            msg.name, msg.frame_id, msg.length)
            reason = (unsupported_reason(msg, E2E_CRC, E2E_COUNTER) if compiled
                      else "compiled codec switched off")
            if reason is None:
                info.compiled = CompiledMessage(msg, info.data_ids, ranges, E2E_CRC, E2E_COUNTER)
            else:
                self.fallback_reasons[msg.name] = reason
                log.debug("message %s is encoded and decoded by cantools: %s", msg.name, reason)
            self._by_id[msg.frame_id] = info
            self._by_name[msg.name] = info
        self.reset_stats()

    def reset_stats(self) -> None:
        """Zero every counter (sequence state and freshness are kept)."""
        self.stats = LinkStats()
        for name in self._by_name:
            self.stats.per_message[name] = {k: 0 for k in FRAME_CLASSES}
            self.stats.sent[name] = 0

    # ------------------------------------------------------------------ sending
    def encode(self, name: str, values: Mapping[str, float], *, counter: int | None = None) -> can.Message:
        """A protected frame of message ``name``: next alive counter, strict encoding, profile-2 CRC.

        ``counter`` forces the alive counter without advancing it (fault injection: a frozen counter).
        Raises what cantools' strict encoding raises (``cantools.database.EncodeError`` for a value outside
        the DBC range or a missing or unknown signal, ``OverflowError`` for one outside the signal's raw
        bits, ``ValueError`` for NaN), its message naming the signal, the value and the range: sending an
        out-of-range value is a programming error on our side, never silently clipped.
        """
        info = self._by_name[name]
        if counter is None:
            counter = info.tx_counter
            info.tx_counter = (counter + 1) % COUNTER_MODULO
        comp = info.compiled
        protected = comp.encode(values, counter) if comp is not None else None
        if protected is None:  # not compiled, or refused: cantools decides (and raises)
            protected = self._encode_cantools(info, values, counter)
        self.stats.sent[name] += 1
        return _new_message(info.frame_id, protected)

    @staticmethod
    def _encode_cantools(info: _MsgInfo, values: Mapping[str, float], counter: int) -> bytearray:
        data = dict(values)
        data[E2E_CRC] = 0
        data[E2E_COUNTER] = counter
        try:
            payload = info.msg.encode(data, strict=True, padding=False)
        except (cantools.database.EncodeError, OverflowError, ValueError) as err:
            detail = describe_bad_value(info.msg, data)
            if detail is not None:  # same exception, a message that names signal, value and range
                err.args = (f"message {info.msg.name}: {detail} ({err})",)
            raise
        return apply_e2e(payload, info.data_ids)

    def encoder(self, name: str, signals: tuple[str, ...]) -> Callable[..., can.Message]:
        """``encode(*values)``: :meth:`encode` of message ``name`` with the values of ``signals`` given
        in that order (each signal but the E2E ones exactly once), without a dict on the way: for a
        message sent every cycle. Same frame, counter, statistics and errors as :meth:`encode`."""
        info = self._by_name[name]
        signals = tuple(signals)
        expected = [s.name for s in info.msg.signals if s.name not in (E2E_CRC, E2E_COUNTER)]
        if sorted(signals) != sorted(expected):
            raise ValueError(f"message {name}: expected each of {', '.join(expected)} once, got "
                             f"{', '.join(signals) or 'none'}")
        fast = info.compiled.positional_encoder(signals) if info.compiled is not None else None
        frame_id = info.frame_id
        positional = _POSITIONAL

        def encode(*values: Any) -> can.Message:
            counter = info.tx_counter
            info.tx_counter = (counter + 1) % COUNTER_MODULO
            protected = fast(counter, *values) if fast is not None else None
            if protected is None:  # not compiled, or refused: cantools decides (and raises)
                protected = self._encode_cantools(info, dict(zip(signals, values)), counter)
            self.stats.sent[name] += 1
            if positional:  # _new_message, inline: this runs every cycle
                return _Message(0.0, frame_id, False, False, False, None, None, protected)
            return _new_message(frame_id, protected)  # pragma: no cover

        return encode

    def frame_id(self, name: str) -> int:
        return self._by_name[name].frame_id

    def last_tx_counter(self, name: str) -> int:
        """The alive counter of the frame of ``name`` sent last."""
        return (self._by_name[name].tx_counter - 1) % COUNTER_MODULO

    # ---------------------------------------------------------------- receiving
    def classify(self, frame: can.Message, now_ns: int) -> Received:
        """Classify one received frame (never raises) and update counters and freshness."""
        try:
            result = self._classify(frame, now_ns)
        except Exception:  # noqa: BLE001 - a frame must never crash the process
            result = Received(OUT_OF_RANGE)
        self._count(result)
        return result

    def _count(self, result: Received) -> None:
        stats = self.stats
        stats.received_total += 1
        stats.classes[result.kind] += 1
        if result.name is not None:
            stats.per_message[result.name][result.kind] += 1
        if result.lost:
            stats.lost_frames += result.lost

    def _classify(self, frame: can.Message, now_ns: int) -> Received:
        if frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id or frame.is_fd:
            return Received(UNKNOWN_ID)
        info = self._by_id.get(frame.arbitration_id)
        if info is None:
            return Received(UNKNOWN_ID)
        name = info.name
        if info.own:
            return Received(NOT_FOR_US, name)
        data = frame.data
        if len(data) != info.length or frame.dlc != info.length:
            return Received(WRONG_LENGTH, name)
        comp = info.compiled
        if comp is not None:
            if not comp.crc_ok(data):
                return Received(CRC_ERROR, name)
            values = comp.decode(data)
            if values is None:
                return Received(OUT_OF_RANGE, name)
        else:
            data = bytes(data)
            if not check_e2e(data, info.data_ids):
                return Received(CRC_ERROR, name)
            values = info.msg.decode(data, decode_choices=False, scaling=True)
            for sig_name, lo, hi, choices in info.ranges:
                v = values[sig_name]
                if not lo <= v <= hi or (choices is not None and int(v) not in choices):
                    return Received(OUT_OF_RANGE, name)
        counter = data[1] & 0x0F
        last = info.rx_counter
        newest = info.rx_newest_ns
        stale = newest is None or now_ns - newest > self.resync_after_ns
        lost = 0
        kind = VALID
        if last is not None and not stale:
            delta = (counter - last) % COUNTER_MODULO
            if delta == 0:
                return Received(COUNTER_REPEAT, name, None, counter)
            if delta != 1:
                kind = COUNTER_JUMP
                lost = delta - 1
        info.rx_counter = counter
        info.rx_newest_ns = now_ns
        return Received(kind, name, values, counter, lost)

    def reader(self, name: str, signals: tuple[str, ...]) -> Callable[[can.Message, int], tuple | str | None]:
        """``read(frame, now_ns)``: :meth:`classify` specialised for message ``name``, for the message
        received every cycle. For a data frame with that message's standard ID it does what
        :meth:`classify` does (the same class, counters and sequence state) and returns the values of
        ``signals`` as a tuple if the frame is usable, else its class; for any other frame (another
        ID, a remote, error, extended or FD frame, or one whose bytes raise on the way) it changes
        nothing and returns ``None``: the caller classifies that one with :meth:`classify`."""
        info = self._by_name[name]
        signals = tuple(signals)
        frame_id, length = info.frame_id, info.length
        comp = info.compiled
        if comp is None or info.own:  # cantools' decoder, or never ours: the general path
            def read_general(frame: can.Message, now_ns: int) -> tuple | str | None:
                if frame.arbitration_id != frame_id or frame.is_error_frame or frame.is_remote_frame \
                        or frame.is_extended_id or frame.is_fd:
                    return None
                try:
                    rx = self._classify(frame, now_ns)
                except Exception:  # noqa: BLE001 - classify() decides (and counts) what raises
                    return None
                self._count(rx)
                if rx.kind not in USABLE:
                    return rx.kind
                return tuple(rx.values[s] for s in signals)

            return read_general
        decode = comp.tuple_decoder(signals)

        def read(frame: can.Message, now_ns: int) -> tuple | str | None:
            if frame.arbitration_id != frame_id or frame.is_error_frame or frame.is_remote_frame \
                    or frame.is_extended_id or frame.is_fd:
                return None
            try:  # the checks of _classify, in its order; nothing is changed before they are done
                data = frame.data
                if len(data) != length or frame.dlc != length:
                    kind = WRONG_LENGTH
                else:
                    values = decode(data)  # the CRC first (False), then the ranges (None)
                    if values.__class__ is tuple:
                        kind = VALID
                        counter = data[1] & 0x0F
                    else:
                        kind = OUT_OF_RANGE if values is None else CRC_ERROR
            except Exception:  # noqa: BLE001 - classify() decides (and counts) what raises
                return None
            stats = self.stats
            if kind is VALID:
                last = info.rx_counter
                newest = info.rx_newest_ns
                if last is not None and newest is not None and now_ns - newest <= self.resync_after_ns:
                    delta = (counter - last) % COUNTER_MODULO
                    if delta == 0:
                        kind = COUNTER_REPEAT
                    elif delta != 1:
                        kind = COUNTER_JUMP
                        stats.lost_frames += delta - 1
                if kind is not COUNTER_REPEAT:
                    info.rx_counter = counter
                    info.rx_newest_ns = now_ns
            stats.received_total += 1
            stats.classes[kind] += 1
            stats.per_message[name][kind] += 1
            return values if kind is VALID or kind is COUNTER_JUMP else kind

        return read

    # ---------------------------------------------------------------- freshness
    def age_s(self, name: str, now_ns: int) -> float:
        """Age of the newest usable frame of ``name``; ``inf`` if none has arrived."""
        newest = self._by_name[name].rx_newest_ns
        return math.inf if newest is None else (now_ns - newest) * 1e-9

    def resync(self, name: str | None = None) -> None:
        """Forget the receive counter (of one message or all), e.g. after the peer restarted."""
        for info in ([self._by_name[name]] if name else self._by_name.values()):
            info.rx_counter = None
            info.rx_newest_ns = None
