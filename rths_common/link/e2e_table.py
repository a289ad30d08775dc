"""AUTOSAR E2E profile 2 CRC of 8-byte frames by table look-up, with ``cantools.autosar`` as the definition.

``cantools.autosar.compute_profile2_crc`` (crccheck's CRC-8/AUTOSAR over bytes 1..7 and the data ID, in
pure Python) costs ~10 µs per frame here; a 1 kHz loop computes it twice per cycle. A CRC without
reflection is affine over GF(2) in its input bits, so for a fixed length

    crc(d1..d7, id) = crc(0..0, id) ^ L1(d1) ^ ... ^ L7(d7)

with each ``Li`` linear in byte ``di``. Profile 2 takes the data ID from a 16-entry DataIDList indexed
by the alive counter, the low nibble of byte 1: ``id = ids[d1 & 0xF]``; the ID's own contribution
``crc(0..0, id) ^ crc(0..0, 0)`` is then a function of ``d1`` alone and folds into ``L1``, so a frame
still costs seven look-ups. The tables ``Li[b] = crc(b at byte i, 0) ^ crc(0, 0)`` and the base
``crc(0, id)`` are probed from the library itself (every one of the 7 x 256 entries, once per process, ~20
ms); no polynomial is written here. tests/unit/test_codec_compiled.py checks the result bit for bit
against ``compute_profile2_crc`` / ``check_profile2_crc`` for every data ID of the DBC and random payloads.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

from cantools.autosar import compute_profile2_crc

FRAME_BYTES = 8  # profile 2 as used here: CRC in byte 0 over bytes 1..7 (+ data ID)


@functools.cache
def _position_tables() -> tuple[tuple[int, ...], ...]:
    """``tables[i - 1][b]``: the CRC contribution of value ``b`` in byte ``i`` (1..7)."""
    zero = bytes(FRAME_BYTES)
    c0 = compute_profile2_crc(zero, 0)
    tables = []
    buf = bytearray(FRAME_BYTES)
    for pos in range(1, FRAME_BYTES):
        row = []
        for b in range(256):
            buf[pos] = b
            row.append(compute_profile2_crc(bytes(buf), 0) ^ c0)
        buf[pos] = 0
        tables.append(tuple(row))
    return tuple(tables)


def data_id_list(data_ids: int | Sequence[int]) -> tuple[int, ...]:
    """The 16-entry DataIDList (one data ID: the same for every counter value), checked."""
    ids = (data_ids,) * 16 if isinstance(data_ids, int) else tuple(int(i) for i in data_ids)
    if len(ids) != 16 or not all(0 <= i <= 255 for i in ids):
        raise ValueError(f"expected an E2E DataIDList of 16 data IDs in 0..255, got {data_ids!r}")
    return ids


def profile2_tables(data_ids: int | Sequence[int]) -> tuple[int, tuple[tuple[int, ...], ...]]:
    """``(base, tables)``: the CRC of an 8-byte payload is ``base ^ tables[0][payload[1]] ^ ... ^
    tables[6][payload[7]]`` (what :func:`profile2_crc8` computes; code generated from a DBC inlines it),
    with ``data_ids`` the DataIDList (or one data ID for every counter)."""
    ids = data_id_list(data_ids)
    zero = bytes(FRAME_BYTES)
    c0 = compute_profile2_crc(zero, 0)
    tables = _position_tables()
    t1 = tuple(tables[0][b] ^ compute_profile2_crc(zero, ids[b & 0x0F]) ^ c0 for b in range(256))
    return c0, (t1, *tables[1:])


def profile2_crc8(data_ids: int | Sequence[int]) -> Callable[[bytes | bytearray], int]:
    """A function ``crc(payload) -> int`` equal to ``compute_profile2_crc(payload, ids[payload[1] & 0xF])``
    for 8-byte payloads (byte 0, the CRC's own place, is ignored as the library ignores it)."""
    base, (t1, t2, t3, t4, t5, t6, t7) = profile2_tables(data_ids)

    def crc(payload: bytes | bytearray) -> int:
        return (base ^ t1[payload[1]] ^ t2[payload[2]] ^ t3[payload[3]] ^ t4[payload[4]]
                ^ t5[payload[5]] ^ t6[payload[6]] ^ t7[payload[7]])

    return crc
