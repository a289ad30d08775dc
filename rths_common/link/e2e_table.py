"""AUTOSAR E2E profile 2 CRC of 8-byte frames by table look-up, with ``cantools.autosar`` as the definition.

``cantools.autosar.compute_profile2_crc`` (crccheck's CRC-8/AUTOSAR over bytes 1..7 and the data ID, in
pure Python) costs ~10 µs per frame here; a 1 kHz loop computes it twice per cycle. A CRC without
reflection is affine over GF(2) in its input bits, so for a fixed length

    crc(d1..d7, id) = crc(0..0, id) ^ L1(d1) ^ ... ^ L7(d7)

with each ``Li`` linear in byte ``di``. The tables ``Li[b] = crc(b at byte i, 0) ^ crc(0, 0)`` and the base
``crc(0, id)`` are probed from the library itself (every one of the 7 x 256 entries, once per process, ~20
ms); no polynomial is written here. tests/unit/test_codec_compiled.py checks the result bit for bit
against ``compute_profile2_crc`` / ``check_profile2_crc`` for every data ID of the DBC and random payloads.
"""
from __future__ import annotations

import functools
from typing import Callable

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


def profile2_tables(data_id: int) -> tuple[int, tuple[tuple[int, ...], ...]]:
    """``(base, tables)``: the CRC of an 8-byte payload is ``base ^ tables[0][payload[1]] ^ ... ^
    tables[6][payload[7]]`` (what :func:`profile2_crc8` computes; code generated from a DBC inlines it)."""
    if not 0 <= data_id <= 255:
        raise ValueError(f"expected an E2E data ID in 0..255, got {data_id}")
    return compute_profile2_crc(bytes(FRAME_BYTES), data_id), _position_tables()


def profile2_crc8(data_id: int) -> Callable[[bytes | bytearray], int]:
    """A function ``crc(payload) -> int`` equal to ``compute_profile2_crc(payload, data_id)`` for 8-byte
    payloads (byte 0, the CRC's own place, is ignored as the library ignores it)."""
    base, (t1, t2, t3, t4, t5, t6, t7) = profile2_tables(data_id)

    def crc(payload: bytes | bytearray) -> int:
        return (base ^ t1[payload[1]] ^ t2[payload[2]] ^ t3[payload[3]] ^ t4[payload[4]]
                ^ t5[payload[5]] ^ t6[payload[6]] ^ t7[payload[7]])

    return crc
