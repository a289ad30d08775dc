"""E2E protection and frame classification: every error is detected, every frame is counted once,
and no frame, whatever its ID, length or bytes, raises."""
from __future__ import annotations

import random
from pathlib import Path

import can
import pytest

from rths_common.errors import DbcError
from rths_common.link import codec
from rths_common.link.codec import Link, load_database

RIG_FRAMES = ("RIG_Feedback", "RIG_Status", "RIG_Hydraulics", "RIG_Session")
VALUES = {
    "RIG_Feedback": {"command_counter_echo": 3, "disp_m": 0.0123, "force_n": -1234.5},
    "RIG_Status": {"rig_state": 2, "first_fault": 0, "fault_watchdog": 0, "fault_stroke": 0,
                   "fault_force": 0, "fault_supply": 0, "fault_command_e2e": 0, "fault_sensor": 0,
                   "fault_stop_request": 0, "fault_internal": 0, "rx_error_count": 5, "rig_time_s": 12.5},
    "RIG_Hydraulics": {"p_a_pa": 10.5e6, "p_b_pa": 10.4e6, "supply_pa": 21e6, "valve_current_a": 1e-3},
    "RIG_Session": {"session_id": 0x1234, "protocol_version": 0xBEEF, "challenge": 7, "last_refusal": 2},
    "RTHS_Command": {"command_mode": 1, "valve_cmd_v": -2.5, "cycle_count": 99, "session_id": 0x1234},
    "RTHS_Control": {"control_request": 1, "session_id": 0x1234, "protocol_version": 0xBEEF,
                     "challenge_echo": 7},
}


def _pair(db):
    return Link("RTHS", db), Link("RIG", db)


@pytest.mark.parametrize("name", list(VALUES))
def test_single_corrupted_byte_detected_at_every_position(db, name):
    ctrl, rig = _pair(db)
    sender, receiver = (rig, ctrl) if name in RIG_FRAMES else (ctrl, rig)
    rng = random.Random(1)
    for pos in range(8):
        for mask in (0x01, 0x80, 0xFF, rng.randrange(1, 256)):
            frame = sender.encode(name, VALUES[name])
            data = bytearray(frame.data)
            data[pos] ^= mask
            bad = can.Message(arbitration_id=frame.arbitration_id, data=bytes(data), is_extended_id=False)
            got = receiver.classify(bad, 0)
            # CRC-8 detects every error burst of up to 8 bits, so every single-byte change
            assert got.kind == codec.CRC_ERROR, (pos, mask, got)
    assert receiver.stats.classes[codec.CRC_ERROR] == 32


def test_counter_repeat_and_jump(db):
    ctrl, rig = _pair(db)
    frames = [rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]) for _ in range(10)]
    t = 0
    kinds = []
    for i in (0, 1, 1, 2, 5, 6):  # a repeat of 1, then 3 and 4 lost
        t += 1_000_000
        kinds.append(ctrl.classify(frames[i], t).kind)
    assert kinds == [codec.VALID, codec.VALID, codec.COUNTER_REPEAT, codec.VALID, codec.COUNTER_JUMP,
                     codec.VALID]
    assert ctrl.stats.lost_frames == 2
    assert ctrl.stats.classes[codec.COUNTER_REPEAT] == 1


def test_counter_wraps_modulo_16(db):
    ctrl, rig = _pair(db)
    kinds = {ctrl.classify(rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]), k * 1000).kind
             for k in range(40)}
    assert kinds == {codec.VALID}


def test_stale_sender_resyncs(db):
    """After a silence longer than resync_after_s any counter is accepted (a restarted peer)."""
    ctrl, rig = _pair(db)
    ctrl.classify(rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]), 0)
    for _ in range(5):
        rig.encode("RIG_Feedback", VALUES["RIG_Feedback"])
    got = ctrl.classify(rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]), 2_000_000_000)
    assert got.kind == codec.VALID


def test_unknown_ids_wrong_length_and_own_frames(db):
    ctrl, rig = _pair(db)
    assert ctrl.classify(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False), 0).kind \
        == codec.UNKNOWN_ID
    assert ctrl.classify(can.Message(arbitration_id=0x120, data=bytes(8), is_extended_id=True), 0).kind \
        == codec.UNKNOWN_ID
    good = rig.encode("RIG_Feedback", VALUES["RIG_Feedback"])
    short = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:6]), is_extended_id=False)
    assert ctrl.classify(short, 0).kind == codec.WRONG_LENGTH
    own = ctrl.encode("RTHS_Command", VALUES["RTHS_Command"])
    assert ctrl.classify(own, 0).kind == codec.NOT_FOR_US
    assert ctrl.stats.classes[codec.UNKNOWN_ID] == 2
    assert ctrl.stats.classes[codec.WRONG_LENGTH] == 1


def test_out_of_range_value_detected(db):
    """A frame with a valid CRC whose value lies outside the DBC range (raw int16 -32768 = -10.0003 V)
    or outside a value table is classified out_of_range and not used."""
    from cantools.autosar import apply_profile2_crc

    ctrl, rig = _pair(db)
    msg = db.get_message_by_name("RTHS_Command")
    data = bytearray(msg.encode({"e2e_crc": 0, "e2e_counter": 0, "command_mode": 1, "valve_cmd_v": 0,
                                 "cycle_count": 0, "session_id": 0}))
    data[2], data[3] = 0x00, 0x80  # valve_cmd_v raw = -32768
    data = apply_profile2_crc(bytes(data), codec._data_ids(msg)[0])  # counter 0
    got = rig.classify(can.Message(arbitration_id=0x110, data=bytes(data), is_extended_id=False), 0)
    assert got.kind == codec.OUT_OF_RANGE and not got.usable
    status = db.get_message_by_name("RIG_Status")
    data = bytearray(status.encode({**VALUES["RIG_Status"], "e2e_crc": 0, "e2e_counter": 0}))
    data[1] = (data[1] & 0x0F) | (9 << 4)  # rig_state = 9: not in the value table
    data = apply_profile2_crc(bytes(data), codec._data_ids(status)[0])
    assert ctrl.classify(can.Message(arbitration_id=0x130, data=bytes(data), is_extended_id=False), 0).kind \
        == codec.OUT_OF_RANGE


def test_random_frames_never_raise_and_land_in_exactly_one_class(db):
    ctrl, rig = _pair(db)
    rng = random.Random(2024)
    ids = [m.frame_id for m in db.messages]
    n = 10_000
    for i in range(n):
        arb = rng.choice(ids) if rng.random() < 0.6 else rng.randrange(0, 0x800)
        length = rng.choice([8, 8, 8, rng.randrange(0, 9)])
        frame = can.Message(arbitration_id=arb, data=bytes(rng.randrange(256) for _ in range(length)),
                            is_extended_id=rng.random() < 0.05, is_remote_frame=rng.random() < 0.02)
        for link in (ctrl, rig):
            got = link.classify(frame, i * 1000)
            assert got.kind in codec.FRAME_CLASSES
    for link in (ctrl, rig):
        assert link.stats.received_total == n
        assert sum(link.stats.classes.values()) == n


def test_dbc_errors_name_the_file(tmp_path: Path):
    with pytest.raises(DbcError, match="not found"):
        load_database(tmp_path / "missing.dbc")
    broken = tmp_path / "broken.dbc"
    broken.write_text('VERSION ""\nBO_ 272 RTHS_Command: 8 RTHS\n SG_ x : 0|8@1+ (1,0) [0|') 
    with pytest.raises(DbcError, match="broken.dbc"):
        load_database(broken)
    partial = tmp_path / "partial.dbc"
    text = codec.default_dbc_path().read_text()
    partial.write_text(text.replace("BO_ 288 RIG_Feedback", "BO_ 289 RIG_Feedbak"))
    with pytest.raises(DbcError, match="RIG_Feedback is missing"):
        load_database(partial)


def test_age_of_the_newest_usable_frame(db):
    """age_s is what the loop's feedback-age detector reads: inf before any frame, the time since the
    newest usable one after, unchanged by a frame that is not usable (here a bad CRC)."""
    ctrl, rig = _pair(db)
    assert ctrl.age_s("RIG_Feedback", 10**9) == float("inf")
    ctrl.classify(rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]), 5_000_000)
    assert ctrl.age_s("RIG_Feedback", 7_500_000) == pytest.approx(2.5e-3, rel=1e-12)
    bad = rig.encode("RIG_Feedback", VALUES["RIG_Feedback"])
    data = bytearray(bad.data)
    data[0] ^= 0xFF
    got = ctrl.classify(can.Message(arbitration_id=bad.arbitration_id, data=bytes(data), is_extended_id=False),
                        6_000_000)
    assert got.kind == codec.CRC_ERROR
    assert ctrl.age_s("RIG_Feedback", 7_500_000) == pytest.approx(2.5e-3, rel=1e-12)
    assert ctrl.age_s("RIG_Status", 7_500_000) == float("inf")


@pytest.mark.parametrize("which", ["RIG_Feedback", None])
def test_resync_forgets_the_counter_of_one_message_or_all(db, which):
    """After resync a repeated counter is accepted as valid (the peer restarted), and the age is unknown."""
    ctrl, rig = _pair(db)
    frame = rig.encode("RIG_Feedback", VALUES["RIG_Feedback"])
    status = rig.encode("RIG_Status", VALUES["RIG_Status"])
    assert ctrl.classify(frame, 1_000_000).kind == codec.VALID
    assert ctrl.classify(status, 1_000_000).kind == codec.VALID
    assert ctrl.classify(frame, 2_000_000).kind == codec.COUNTER_REPEAT
    ctrl.resync(which)
    assert ctrl.age_s("RIG_Feedback", 3_000_000) == float("inf")
    assert ctrl.classify(frame, 3_000_000).kind == codec.VALID
    status_kind = ctrl.classify(status, 3_000_000).kind
    assert status_kind == (codec.VALID if which is None else codec.COUNTER_REPEAT)


def test_the_cycle_reader_counts_consecutive_frames_valid_and_a_gap_as_lost(db):
    """Link.reader (the per-cycle fast path of classify): counters 0, 1, 2 are valid; 2 -> 5 is a jump
    with two frames lost; the values of a jump are still used."""
    ctrl, rig = _pair(db)
    read = ctrl.reader("RIG_Feedback", ("disp_m", "force_n"))
    frames = [rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]) for _ in range(6)]
    got = [read(frames[i], (k + 1) * 1_000_000) for k, i in enumerate((0, 1, 2, 5))]
    assert all(isinstance(g, tuple) and g[0] == pytest.approx(0.0123, abs=1e-6) for g in got)
    assert ctrl.stats.classes[codec.VALID] == 3
    assert ctrl.stats.classes[codec.COUNTER_JUMP] == 1
    assert ctrl.stats.lost_frames == 2


def test_a_received_frame_carries_its_counter_and_no_loss(db):
    ctrl, rig = _pair(db)
    for k in range(3):
        got = ctrl.classify(rig.encode("RIG_Feedback", VALUES["RIG_Feedback"]), (k + 1) * 1_000_000)
        assert (got.kind, got.counter, got.lost) == (codec.VALID, k, 0)


@pytest.mark.parametrize("path", ["classify", "reader"])
def test_a_sender_silent_for_exactly_resync_after_s_is_not_yet_stale(db, path):
    """resync_after_s (0.5 s) is the longest silence after which the counter still counts: a repeat after
    exactly 0.5 s is a repeat, after 0.5 s + 1 ns any counter is accepted. classify and the cycle reader
    draw that line at the same place."""
    ctrl, rig = _pair(db)
    frame = rig.encode("RIG_Feedback", VALUES["RIG_Feedback"])
    if path == "classify":
        def kind(t):
            return ctrl.classify(frame, t).kind
    else:
        read = ctrl.reader("RIG_Feedback", ("disp_m",))

        def kind(t):
            got = read(frame, t)
            return codec.VALID if isinstance(got, tuple) else got
    assert kind(0) == codec.VALID
    assert kind(500_000_000) == codec.COUNTER_REPEAT
    assert kind(1_000_000_001) == codec.VALID


def test_last_tx_counter_is_the_counter_of_the_frame_sent_last():
    """What the rig's frozen-counter fault repeats (rig_sim/frames_out.py): the alive counter in the
    frame of that message sent last, through the wrap at 16."""
    link = Link("RTHS")
    for _ in range(20):
        frame = link.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": 0.0, "cycle_count": 1,
                                             "session_id": 1})
        assert link.last_tx_counter("RTHS_Command") == frame.data[1] & 0x0F
