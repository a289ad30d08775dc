"""E2E by the specification, readable by third-party tools (issue 14 item 3): AUTOSAR E2E profile 2 with
a 16-entry DataIDList per message, checked against the AUTOSAR CRC-8H2F check values and independent
profile-2 vectors; the shipped ARXML is generated from the DBC, cantools loads it with its E2E
properties, and cantools' own ``check_profile2_crc`` verifies every frame of a real run's log."""
from __future__ import annotations

import can
import cantools
import crccheck
import pytest
from cantools.autosar import check_profile2_crc, compute_profile2_crc

import rths_dbc
from controller.commands.runner import run_test
from controller.config.testdef import load_test
from rths_common.link import bus as busmod
from rths_common.link.arxml import arxml_from_dbc
from rths_common.link.codec import _data_ids, load_database
from rths_common.link.e2e_table import profile2_crc8
from tests.conftest import REPO

DB = load_database()
SINE = REPO / "tests" / "files" / "sine_1hz_10mm.toml"

# AUTOSAR SWS CRC Library, Crc_CalculateCRC8H2F check values (polynomial 0x2F, start and final XOR 0xFF)
CRC8H2F_CHECKS = [(b"\x00\x00\x00\x00", 0x12), (b"\xF2\x01\x83", 0xC2), (b"\x0F\xAA\x00\x55", 0xC6),
                  (b"\x00\xFF\x55\x11", 0x77), (b"\x33\x22\x55\xAA\xBB\xCC\xDD\xEE\xFF", 0x11),
                  (b"\x92\x6B\x55", 0x33), (b"\xFF\xFF\xFF\xFF", 0x6C), (b"123456789", 0xDF)]
# Profile 2 frames (8 bytes, CRC in byte 0) with their DataIDList, as an independent implementation's
# tests give them (autosar-e2e, test_p02.py): zeros / ids 0; 00..07 with ids 0..15 (counters 2 and 1);
# then the counters 1..15, 0 of a zero payload with ids 1..16
P02_VECTORS = [(bytes(16), bytes.fromhex("4501000000000000")),
               (bytes(range(16)), bytes.fromhex("bc02020304050607")),
               (bytes(range(16)), bytes.fromhex("6101020304050607"))] + [
    (bytes(range(1, 17)), bytes([crc, c, 0, 0, 0, 0, 0, 0]))
    for c, crc in zip([*range(1, 16), 0], [0x1B, 0x98, 0x31, 0x0D, 0x18, 0x9B, 0x65, 0x08, 0x1D, 0x9E, 0x37, 0x0B,
                                           0x1E, 0x9D, 0xCD, 0x0E])]


@pytest.mark.parametrize("data, crc", CRC8H2F_CHECKS)
def test_the_crc_is_crc8h2f_by_the_autosar_check_values(data, crc):
    assert crccheck.crc.Crc8Autosar().calc(data) == crc  # what cantools.autosar computes with


@pytest.mark.parametrize("ids, frame", P02_VECTORS)
def test_profile2_vectors_with_a_data_id_list(ids, frame):
    assert compute_profile2_crc(frame, ids[frame[1] & 0x0F]) == frame[0]  # cantools, per counter
    assert profile2_crc8(tuple(ids))(frame) == frame[0]                 # our compiled table
    wrong = bytearray(frame)
    wrong[1] ^= 0x01  # the next counter: another data ID from the list, another CRC
    assert profile2_crc8(tuple(ids))(bytes(wrong)) != frame[0]


def _arxml_db():
    return cantools.database.load_file(str(rths_dbc.arxml_path()), database_format="arxml", strict=True)


def test_the_shipped_arxml_is_generated_from_the_dbc():
    assert rths_dbc.arxml_path().read_text() == arxml_from_dbc(DB), \
        "dbc/rths.arxml is out of date: regenerate with `python tools/dbc_to_arxml.py`"


def test_cantools_loads_the_arxml_with_the_dbcs_layout_and_e2e():
    ar = _arxml_db()
    assert sorted(m.frame_id for m in ar.messages) == sorted(m.frame_id for m in DB.messages)
    for msg in DB.messages:
        got = ar.get_message_by_frame_id(msg.frame_id)
        assert (got.name, got.length, got.is_extended_frame) == (msg.name, msg.length, msg.is_extended_frame)
        assert got.autosar.e2e.category == "PROFILE_02"
        assert list(got.autosar.e2e.data_ids) == list(_data_ids(msg)) and got.autosar.e2e.payload_length == 8
        assert [s.name for s in got.signals] == [s.name for s in msg.signals]
        for ref in msg.signals:
            sig = got.get_signal_by_name(ref.name)
            assert (sig.start, sig.length, sig.byte_order, sig.is_signed, sig.scale, sig.offset, sig.unit or "") \
                == (ref.start, ref.length, ref.byte_order, ref.is_signed, ref.scale, ref.offset, ref.unit or "")
            # ARXML holds the limits as raw integers: equal to the DBC's within half an LSB
            half = 0.5 * ref.scale
            assert abs(sig.minimum - ref.minimum) <= half and abs(sig.maximum - ref.maximum) <= half


def test_cantools_check_profile2_crc_verifies_every_frame_of_a_real_run(tmp_path):
    cfg = load_test(SINE, {"test.clock": "lockstep", "output.report": False, "output.can_log": "blf",
                           "target.duration_s": 2.0})
    spec = busmod.BusSpec("rigsim", "default", None, "test", extra=(("rate_hz", 1000.0),))
    path, metrics = run_test(cfg, bus_spec=spec, out_dir=tmp_path, base_dir=SINE.parent)
    assert metrics["final_state"] == "DONE"
    ar = _arxml_db()
    by_id = {m.frame_id: m for m in ar.messages}
    with can.BLFReader(str(path / "can.blf")) as reader:
        frames = list(reader)
    seen = {m.name: 0 for m in ar.messages}
    for frame in frames:
        msg = by_id[frame.arbitration_id]
        assert check_profile2_crc(bytes(frame.data), msg) is True, (msg.name, bytes(frame.data).hex())
        seen[msg.name] += 1
    assert all(seen.values()), seen  # every message of the protocol was in the log
    assert len(frames) > 2 * 2000
    bad = bytearray(frames[-1].data)
    bad[3] ^= 0x04
    assert check_profile2_crc(bytes(bad), by_id[frames[-1].arbitration_id]) is False
    # what the issue found: from the DBC alone, cantools cannot check our E2E at all
    assert compute_profile2_crc(bytes(frames[-1].data), DB.get_message_by_frame_id(frames[-1].arbitration_id)) is None
