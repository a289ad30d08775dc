"""The per-cycle fast paths of the compiled codec (split from test_codec_compiled.py, whose tables and
helpers they share): a reader classifies and counts as ``Link.classify`` does, an encoder sends what
``Link.encode`` sends and raises what it raises, and the data-ID and range refusals."""
from __future__ import annotations

import can
import pytest
from cantools.autosar import apply_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from rths_common.link import codec
from rths_common.link.codec import E2E_COUNTER, E2E_CRC, Link
from tests.unit.test_codec_compiled import (
    DB,
    ODD,
    SEQUENCES,
    SETTINGS,
    _anything,
    _bits,
    _frames,
    _make,
)


# ------------------------------------------------------- the per-cycle fast paths: reader, encoder
def _rx_signals(msg):
    return tuple(reversed([s.name for s in msg.signals]))  # any order, the E2E signals included


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("which", ["ours", "odd"])
def test_a_reader_classifies_and_counts_as_classify_does(which, compiled):
    """Per message: the reader gives the values classify gives (as a tuple, bit for bit) for a usable
    frame, the class for another frame of that message, None for every other frame (which classify
    then takes); every count and the sequence state stay those of a link that only classifies."""
    db = DB if which == "ours" else ODD
    names = ("RIG_Feedback", "RIG_Status", "RTHS_Command") if which == "ours" else \
        ("ODD_Scaled", "ODD_Choices", "ODD_BigEndian")  # (RTHS_Command: our own; ODD_BigEndian: cantools)

    def check_message(name: str) -> None:  # a function per message: its check binds this name
        msg = db.get_message_by_name(name)
        signals = _rx_signals(msg)

        @given(frames=_frames(db))
        @SEQUENCES
        def check(frames):
            fast, ref = Link("RTHS", db, compiled=compiled), Link("RTHS", db, compiled=compiled)
            read = fast.reader(name, signals)
            now = 0
            for pick, short, payload, how, counter, dt in frames:
                now += dt
                frame = _make(db, pick, short, payload, how, counter)
                want = ref.classify(frame, now)
                got = read(frame, now)
                if got is None:  # not a data frame of this message (the bytes of _make never raise)
                    assert frame.arbitration_id != msg.frame_id or frame.is_remote_frame \
                        or frame.is_extended_id, (name, frame)
                    got_rx = fast.classify(frame, now)
                    assert (got_rx.kind, got_rx.name) == (want.kind, want.name)
                elif type(got) is tuple:
                    assert want.usable and want.name == name
                    assert _bits(dict(zip(signals, got))) == _bits({s: want.values[s] for s in signals})
                else:
                    assert got == want.kind and not want.usable and want.name == name
            assert fast.stats.as_dict() == ref.stats.as_dict()

        check()

    for name in names:
        check_message(name)


def test_a_reader_leaves_frames_whose_bytes_raise_to_classify():
    link, ref = Link("RTHS", DB), Link("RTHS", DB)
    read = link.reader("RIG_Feedback", ("disp_m",))
    frame = can.Message(arbitration_id=0x120, data=bytes(8), is_extended_id=False)
    frame.data = "eight ch"  # len 8, but no bytes: the CRC look-up raises
    assert read(frame, 0) is None
    assert link.stats.received_total == 0
    assert link.classify(frame, 0).kind == ref.classify(frame, 0).kind == codec.OUT_OF_RANGE
    assert link.stats.as_dict() == ref.stats.as_dict()


@pytest.mark.parametrize("db,name", [(DB, m.name) for m in DB.messages]
                         + [(ODD, m) for m in ("ODD_Scaled", "ODD_Choices", "ODD_BigEndian", "ODD_Float")])
def test_an_encoder_sends_what_encode_sends_and_raises_what_it_raises(db, name):
    msg = db.get_message_by_name(name)
    user = [s for s in msg.signals if s.name not in (E2E_CRC, E2E_COUNTER)]
    order = tuple(s.name for s in reversed(user))
    fast, ref = Link("RTHS", db), Link("RTHS", db)
    encode = fast.encoder(name, order)

    @given(values=st.fixed_dictionaries({s.name: _anything(s) for s in user}))
    @SETTINGS
    def check(values):
        try:
            want, error = ref.encode(name, values), None
        except Exception as err:  # noqa: BLE001 - whatever encode raises is the reference
            want, error = None, err
        if error is None:
            got = encode(*(values[s] for s in order))
            assert bytes(got.data) == bytes(want.data)
            assert (got.arbitration_id, got.is_extended_id, got.dlc, got.timestamp, got.channel,
                    got.is_rx, type(got.data)) == (want.arbitration_id, want.is_extended_id, want.dlc,
                                                   want.timestamp, want.channel, want.is_rx, type(want.data))
            assert not (got.is_error_frame or got.is_remote_frame or want.is_error_frame or want.is_remote_frame)
        else:
            with pytest.raises(type(error)) as err:
                encode(*(values[s] for s in order))
            assert str(err.value) == str(error)
        assert fast.stats.as_dict() == ref.stats.as_dict()
        assert fast.last_tx_counter(name) == ref.last_tx_counter(name)

    check()


@pytest.mark.parametrize("compiled", [True, False])
def test_an_encoder_needs_each_value_signal_once(compiled):
    link = Link("RTHS", DB, compiled=compiled)
    for bad in [("command_mode", "valve_cmd_v"), ("command_mode", "valve_cmd_v", "cycle_count", "cycle_count"),
                ("command_mode", "valve_cmd_v", "cycle_count", E2E_COUNTER)]:
        with pytest.raises(ValueError, match="expected each of command_mode, valve_cmd_v, cycle_count"):
            link.encoder("RTHS_Command", bad)


@pytest.mark.parametrize("data_ids", [-1, 256, [16] * 15, [16] * 15 + [256]])
def test_an_e2e_data_id_outside_one_byte_or_a_list_not_of_16_is_refused(data_ids):
    import re

    from rths_common.link.e2e_table import profile2_tables

    with pytest.raises(ValueError, match=re.escape(f"of 16 data IDs in 0..255, got {data_ids!r}")):
        profile2_tables(data_ids)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_value_above_the_dbc_maximum_is_out_of_range(compiled):
    """disp_m is [-0.5|0.5] m in the DBC but 24 bits of 0.1 µm wide (±0.84 m): +0.6 m with a valid CRC is
    out of range on both decoding paths (the range check's upper bound; test_link.py has a lower one)."""
    db = codec.load_database()
    ctrl = codec.Link("RTHS", db, compiled=compiled)
    msg = db.get_message_by_name("RIG_Feedback")
    data = bytearray(msg.encode({"e2e_crc": 0, "e2e_counter": 0, "command_counter_echo": 0, "disp_m": 0.0,
                                 "force_n": 0.0}))
    data[2:5] = (6_000_000).to_bytes(3, "little")
    frame = can.Message(arbitration_id=msg.frame_id, data=apply_profile2_crc(bytes(data), codec._data_ids(msg)[0]),
                        is_extended_id=False)  # the data ID of counter 0
    assert msg.decode(frame.data, decode_choices=False)["disp_m"] == pytest.approx(0.6)
    assert ctrl.classify(frame, 0).kind == codec.OUT_OF_RANGE


# ---------------------------------------------------------------- peek: looking without counting
def _flagged(frame: can.Message) -> list[can.Message]:
    """The same bytes as an extended-ID, FD, error or remote frame, and with a DLC that disagrees."""
    kw = dict(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False, check=False)
    return [can.Message(**{**kw, "is_extended_id": True}), can.Message(**kw, is_fd=True),
            can.Message(**kw, is_error_frame=True), can.Message(**kw, is_remote_frame=True),
            can.Message(**kw, dlc=max(0, len(frame.data) - 1))]


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("node", ["RTHS", "RIG"])
@pytest.mark.parametrize("which", ["ours", "odd"])
def test_peek_and_the_peekers_see_what_classify_would_use_and_count_nothing(which, node, compiled):
    """``Link.peek`` (what the rig's session gate looks at first) returns the name and values of exactly
    the frames ``classify`` finds intact (valid, after a resync), bit for bit, and None for every other
    frame, including our frames with a flag or DLC no node of ours sends; each message's ``peeker``
    returns those values as a tuple for its own message only. Neither counts or changes anything."""
    db = DB if which == "ours" else ODD

    @given(frames=_frames(db))
    @SEQUENCES
    def check(frames):
        link, ref = Link(node, db, compiled=compiled), Link(node, db, compiled=False)
        signals = {m.name: _rx_signals(m) for m in db.messages}
        peekers = {name: link.peeker(name, sig) for name, sig in signals.items()}
        before = link.stats.as_dict()
        for pick, short, payload, how, counter, _dt in frames:
            base = _make(db, pick, short, payload, how, counter)
            for frame in (base, *_flagged(base)):
                ref.resync()  # a first frame: an intact one is valid whatever came before
                want = ref.classify(frame, 0)
                seen = link.peek(frame)
                if want.kind == codec.VALID:
                    assert seen is not None and seen[0] == want.name, (want, frame)
                    assert _bits(seen[1]) == _bits(want.values)
                else:
                    assert seen is None, (want.kind, frame)
                for name, peek in peekers.items():
                    got = peek(frame)
                    if seen is None or seen[0] != name:
                        assert got is None, (name, frame)
                    else:
                        assert type(got) is tuple
                        assert _bits(dict(zip(signals[name], got))) == _bits({s: seen[1][s] for s in signals[name]})
        assert link.stats.as_dict() == before

    check()
