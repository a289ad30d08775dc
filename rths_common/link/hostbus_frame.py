"""The host bus's frame on the socket: one fixed little-endian record per CAN frame (docs/hostbus.md).

======  =====  ==========================================================================================
offset  bytes  field
======  =====  ==========================================================================================
0       2      magic ``b"HB"``
2       1      version, 1
3       1      flags: bit 0 extended id, 1 remote, 2 error frame, 3 CAN FD, 4 bitrate switch, 5 ESI
4       4      arbitration id (11 bits, or 29 with the extended or error flag)
8       1      data length in bytes: 0..8, with FD also 12, 16, 20, 24, 32, 48, 64
9       3      reserved, zero
12      4      sender id (random per bus instance: tells a member its own frames)
16      8      sender's ``time.time()`` when sent (float64): the frame's timestamp
24      n      exactly ``length`` data bytes (none for a remote frame)
======  =====  ==========================================================================================

Anything else (a record of another size, another magic or version, unknown flags, a non-zero reserved
byte, a length the header does not allow, an identifier out of range) is malformed: :func:`decode`
names the reason and never raises.
"""
from __future__ import annotations

import inspect
import struct
import time

import can

MAGIC = b"HB"
VERSION = 1
HEADER = struct.Struct("<2sBBIB3xId")
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_FD, FLAG_BRS, FLAG_ESI = (1 << i for i in range(6))
KNOWN_FLAGS = 0x3F
CLASSIC_LENGTHS = frozenset(range(9))
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
MAX_RECORD = HEADER.size + 64
_ID_LIMIT_WIDE = 1 << 29
_ID_LIMIT_STD = 1 << 11
# one packer per data length: a single pack call pads or cuts the data to the length
_PACKERS = {n: struct.Struct(HEADER.format + f"{n}s") for n in FD_LENGTHS}
_unpack_header = HEADER.unpack_from
_HDR = HEADER.size

# reasons a record is malformed (the keys of HostBusStats.malformed)
REASONS = ("size", "magic", "version", "flags", "length", "id")


def encode(msg: can.Message, sender_id: int, *, fd_allowed: bool) -> bytes:
    """The record of ``msg``. A frame no CAN controller could send is a :class:`can.CanOperationError`."""
    if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd):
        # a classic data frame with a standard ID (every frame of the protocol): no flags to work out
        n = msg.dlc
        can_id = msg.arbitration_id
        if n in CLASSIC_LENGTHS and 0 <= can_id < _ID_LIMIT_STD:
            try:
                return _PACKERS[n].pack(MAGIC, VERSION, 0, can_id, n, sender_id, time.time(), msg.data)
            except struct.error:
                pass  # data held as a list of ints or another buffer type: the general path below
    n = msg.dlc
    flags = (FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0) \
        | (FLAG_ERROR if msg.is_error_frame else 0)
    if msg.is_fd:
        if not fd_allowed:
            raise can.CanOperationError("hostbus: a CAN FD frame on a bus opened without fd=True")
        if msg.is_remote_frame:
            raise can.CanOperationError("hostbus: CAN FD has no remote frames")
        if n not in FD_LENGTHS:
            raise can.CanOperationError(f"hostbus: expected a CAN FD length in {sorted(FD_LENGTHS)}, "
                                        f"got dlc {n}")
        flags |= FLAG_FD | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator
                                                                      else 0)
    elif n not in CLASSIC_LENGTHS:
        raise can.CanOperationError(f"hostbus: expected a classic CAN dlc 0..8, got {n}")
    can_id = msg.arbitration_id
    if not 0 <= can_id < (_ID_LIMIT_WIDE if flags & (FLAG_EXTENDED | FLAG_ERROR) else _ID_LIMIT_STD):
        raise can.CanOperationError(f"hostbus: arbitration id 0x{can_id:X} out of range for a "
                                    f"{'29' if msg.is_extended_id else '11'}-bit identifier")
    packer = _PACKERS[0 if msg.is_remote_frame else n]  # a remote frame: its length, no data bytes
    try:
        return packer.pack(MAGIC, VERSION, flags, can_id, n, sender_id, time.time(), msg.data)
    except struct.error:  # data held as a list of ints or another buffer type
        return packer.pack(MAGIC, VERSION, flags, can_id, n, sender_id, time.time(), bytes(msg.data))


def diagnose(buf: bytearray, size: int) -> str | None:
    """Why the record in ``buf[:size]`` is malformed (one of :data:`REASONS`), or None if it is valid.
    The rules of the format, in full; :func:`decode` takes a shortcut built from them."""
    if size < _HDR or size > MAX_RECORD:
        return "size"
    magic, version, flags, can_id, n, _, _ = _unpack_header(buf)
    if magic != MAGIC:
        return "magic"
    if version != VERSION:
        return "version"
    is_fd = flags & FLAG_FD
    remote = flags & FLAG_REMOTE
    if flags & ~KNOWN_FLAGS or (is_fd and remote) or (flags & (FLAG_BRS | FLAG_ESI) and not is_fd) \
            or buf[9] or buf[10] or buf[11]:
        return "flags"
    if n not in (FD_LENGTHS if is_fd else CLASSIC_LENGTHS) or size != _HDR + (0 if remote else n):
        return "length"
    if can_id >= (_ID_LIMIT_WIDE if flags & (FLAG_EXTENDED | FLAG_ERROR) else _ID_LIMIT_STD):
        return "id"
    return None


# The shortcut: bytes 0-3 (magic, version, flags) and 8-11 (length, reserved) of every valid header, as
# one integer, mapped to what follows from them. Built by asking diagnose(), so both agree by construction.
_WORDS = struct.Struct("<IIIId")  # bytes 0-3, arbitration id, bytes 8-11, sender, timestamp


def _shortcut_table() -> dict[int, tuple]:
    table = {}
    probe = bytearray(MAX_RECORD)
    for flags in range(KNOWN_FLAGS + 1):
        for n in range(65):
            size = _HDR + (0 if flags & FLAG_REMOTE else n)
            HEADER.pack_into(probe, 0, MAGIC, VERSION, flags, 0, n, 0, 0.0)
            if diagnose(probe, size) is None:
                w0, _, w2, _, _ = _WORDS.unpack_from(probe)
                limit = _ID_LIMIT_WIDE if flags & (FLAG_EXTENDED | FLAG_ERROR) else _ID_LIMIT_STD
                table[w0 | w2 << 32] = (size, limit, n, bool(flags & FLAG_EXTENDED),
                                        bool(flags & FLAG_REMOTE), bool(flags & FLAG_ERROR),
                                        bool(flags & FLAG_FD), bool(flags & FLAG_BRS), bool(flags & FLAG_ESI))
    return table


_VALID_HEADERS = _shortcut_table()
_unpack_words = _WORDS.unpack_from


def decode(buf: bytearray, size: int, channel: str, own_id: int) -> can.Message | str:
    """The frame in ``buf[:size]``, or the reason (one of :data:`REASONS`) it is malformed."""
    if size < _HDR or size > MAX_RECORD:
        return "size"
    w0, can_id, w2, sender, ts = _unpack_words(buf)
    entry = _VALID_HEADERS.get(w0 | w2 << 32)
    if entry is None or size != entry[0] or can_id >= entry[1]:
        return diagnose(buf, size) or "length"  # pragma: no branch - diagnose names every miss
    _, _, n, ext, remote, err, fd, brs, esi = entry
    if _POSITIONAL:  # positional arguments: a third of the time of keywords (docs/hostbus.md)
        return _Message(ts, can_id, ext, remote, err, channel, n, buf[_HDR:size], fd, sender != own_id,
                        brs, esi)
    return _Message(timestamp=ts, arbitration_id=can_id, is_extended_id=ext, is_remote_frame=remote,  # pragma: no cover
                    is_error_frame=err, channel=channel, dlc=n, data=buf[_HDR:size], is_fd=fd,
                    is_rx=sender != own_id, bitrate_switch=brs, error_state_indicator=esi)


_Message = can.Message
MESSAGE_ARGS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
# python-can's documented parameter order; should a release change it, keywords are used instead
_POSITIONAL = tuple(inspect.signature(can.Message).parameters)[:len(MESSAGE_ARGS)] == MESSAGE_ARGS
