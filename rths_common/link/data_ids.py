"""The E2E profile 2 DataIDList of a DBC message, and cantools' profile-2 CRC with the data ID of a
payload's alive counter (the list is indexed by the counter, the low nibble of byte 1)."""
from __future__ import annotations

from typing import Any

from cantools.autosar import apply_profile2_crc, check_profile2_crc

__all__ = ["_data_ids", "apply_e2e", "check_e2e"]


def _data_ids(msg: Any) -> tuple[int, ...] | None:
    """The message's E2E profile 2 DataIDList: 16 data IDs indexed by the alive counter, from the DBC
    attribute ``E2E_DataIDList`` ("16,17,..."); None if it has none."""
    try:
        listed = msg.dbc.attributes.get("E2E_DataIDList")
    except AttributeError:
        return None
    if listed is None or not str(listed.value).strip():
        return None
    try:
        ids = tuple(int(v, 0) for v in str(listed.value).replace(" ", "").split(","))
    except ValueError:
        raise ValueError(f"E2E_DataIDList {listed.value!r} is not a comma-separated list of integers") from None
    if len(ids) != 16 or not all(0 <= i <= 255 for i in ids):
        raise ValueError(f"expected an E2E_DataIDList of 16 data IDs in 0..255, got {listed.value!r}")
    return ids


def apply_e2e(payload: bytes | bytearray, data_ids: tuple[int, ...]) -> bytearray:
    """cantools' ``apply_profile2_crc`` with the data ID the DataIDList gives for the payload's counter."""
    out = apply_profile2_crc(bytes(payload), data_ids[payload[1] & 0x0F])
    if out is None:  # cantools: fewer than 2 bytes (profile 2 needs the CRC and the counter byte)
        raise ValueError(f"expected a payload of at least 2 bytes for E2E profile 2, got {len(payload)}")
    return out


def check_e2e(payload: bytes | bytearray, data_ids: tuple[int, ...]) -> bool:
    """cantools' ``check_profile2_crc`` with the data ID of the payload's counter."""
    return bool(check_profile2_crc(bytes(payload), data_ids[payload[1] & 0x0F]))
