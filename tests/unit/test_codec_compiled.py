"""The codec compiled from the DBC is cantools, only faster: for every message, the same bytes (CRC
included) for every value cantools accepts, a refusal where cantools raises, the same decoded values bit
for bit and of the same type, and the same frame class for every frame. The E2E CRC table is checked
against ``cantools.autosar``. Besides our DBC, a second one with odd layouts (signed 1-bit and 7-bit
fields, negative scale, offsets, a DBC range wider than the raw bits, value tables outside the range,
gaps) exercises the compiler's generality, and messages it must leave to cantools (big-endian,
float, multiplexed, 4-byte, no E2E signals) the fallback."""
from __future__ import annotations

import math
import random

import can
import cantools
import pytest
from cantools.autosar import apply_profile2_crc, check_profile2_crc, compute_profile2_crc
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rths_common.link import codec
from rths_common.link.codec import E2E_COUNTER, E2E_CRC, Link, default_dbc_path
from rths_common.link.compiled import CompiledMessage, raw_range
from rths_common.link.e2e_table import profile2_crc8

SETTINGS = settings(max_examples=300, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
SEQUENCES = settings(SETTINGS, max_examples=100)  # each example is up to 40 frames

ODD_MESSAGES = '''
BO_ 512 ODD_Scaled: 8 RIG
 SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" RTHS
 SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" RTHS
 SG_ odd_a : 12|7@1- (0.5,-3) [-40|40] "" RTHS
 SG_ odd_b : 19|1@1- (1,0) [-1|0] "" RTHS
 SG_ odd_c : 20|13@1+ (-0.25,100) [-1948|100] "" RTHS
 SG_ odd_d : 33|31@1+ (3,-7) [-7|6442450938] "" RTHS

BO_ 513 ODD_Choices: 8 RIG
 SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" RTHS
 SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" RTHS
 SG_ odd_mode : 12|4@1+ (1,0) [0|3] "" RTHS
 SG_ odd_gap : 24|16@1+ (0.01,0) [0|100] "" RTHS
 SG_ odd_x : 40|24@1- (0.001,0.5) [-8000|8000] "" RTHS

BO_ 514 ODD_BigEndian: 8 RIG
 SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" RTHS
 SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" RTHS
 SG_ be_sig : 23|16@0+ (0.5,0) [0|30000] "" RTHS

BO_ 515 ODD_Float: 8 RIG
 SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" RTHS
 SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" RTHS
 SG_ fl_sig : 16|32@1- (1,0) [-1000000|1000000] "" RTHS

BO_ 516 ODD_Short: 4 RIG
 SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" RTHS
 SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" RTHS
 SG_ short_sig : 16|16@1+ (1,0) [0|65535] "" RTHS

BO_ 517 ODD_Mux: 8 RIG
 SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" RTHS
 SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" RTHS
 SG_ mux M : 12|4@1+ (1,0) [0|1] "" RTHS
 SG_ m0_sig m0 : 16|16@1+ (1,0) [0|65535] "" RTHS
 SG_ m1_sig m1 : 16|16@1- (1,0) [-32768|32767] "" RTHS

BO_ 518 ODD_NoE2E: 8 RIG
 SG_ plain_sig : 0|16@1+ (1,0) [0|65535] "" RTHS
'''
ODD_ATTRIBUTES = '''
BA_ "E2E_DataIDList" BO_ 512 "128,133,138,143,148,153,158,163,168,173,178,183,188,193,198,203";
BA_ "E2E_DataIDList" BO_ 513 "144,149,154,159,164,169,174,179,184,189,194,199,204,209,214,219";
BA_ "E2E_DataIDList" BO_ 514 "160,165,170,175,180,185,190,195,200,205,210,215,220,225,230,235";
BA_ "E2E_DataIDList" BO_ 515 "176,181,186,191,196,201,206,211,216,221,226,231,236,241,246,251";
BA_ "E2E_DataIDList" BO_ 516 "192,197,202,207,212,217,222,227,232,237,242,247,252,1,6,11";
BA_ "E2E_DataIDList" BO_ 517 "208,213,218,223,228,233,238,243,248,253,2,7,12,17,22,27";
VAL_ 513 odd_mode 0 "A" 1 "B" 7 "C" 20 "TOO_BIG" ;
SIG_VALTYPE_ 515 fl_sig : 1;
'''
FALLBACK = ("ODD_BigEndian", "ODD_Float", "ODD_Short", "ODD_Mux", "ODD_NoE2E")


def _odd_db():
    text = default_dbc_path().read_text()
    at = text.index("\nCM_ ")
    return cantools.database.load_string(text[:at] + ODD_MESSAGES + text[at:] + ODD_ATTRIBUTES,
                                         database_format="dbc", strict=True)


DB = codec.load_database()
ODD = _odd_db()
LINK_ODD = Link("RTHS", ODD)
COMPILED = [(DB, m) for m in DB.messages] + [(ODD, m) for m in ODD.messages
                                              if m.name.startswith("ODD_") and m.name not in FALLBACK]
IDS = [m.name for _, m in COMPILED]


def _user_signals(msg):
    return [s for s in msg.signals if s.name not in (E2E_CRC, E2E_COUNTER)]


def _compiled(db, msg, rx_ranges=()) -> CompiledMessage:
    return CompiledMessage(msg, codec._data_ids(msg) or 0, list(rx_ranges), E2E_CRC, E2E_COUNTER)


def _reference_encode(msg, values, counter):
    """What the link sent before the compiler: cantools strict encoding, then the profile-2 CRC."""
    data = dict(values)
    data[E2E_CRC] = 0
    data[E2E_COUNTER] = counter
    return bytes(codec.apply_e2e(msg.encode(data, strict=True, padding=False), codec._data_ids(msg) or (0,) * 16))


def _bits(values: dict) -> list:
    """Values with their type and exact bits (float.hex tells -0.0 from 0.0)."""
    return [(k, type(v), v.hex() if isinstance(v, float) else v) for k, v in values.items()]


# ------------------------------------------------------------------------------------ E2E CRC table
def test_every_dbc_data_id_gets_a_crc_equal_to_cantools():
    ids = sorted({i for m in ODD.messages if codec._data_ids(m) for i in codec._data_ids(m)} | {0, 255})
    assert {0x10, 0x20, 0x30, 0x40, 0x50, 0x60, 0x80} <= set(ids)
    rng = random.Random(11)
    for data_id in ids:
        crc = profile2_crc8(data_id)
        for _ in range(200):
            payload = bytes(rng.randrange(256) for _ in range(8))
            assert crc(payload) == compute_profile2_crc(payload, data_id), (data_id, payload.hex())


def test_each_message_of_ours_takes_the_data_id_of_its_counter_from_its_data_id_list():
    rng = random.Random(12)
    for msg in DB.messages:
        ids = codec._data_ids(msg)
        assert len(ids) == 16 and len(set(ids)) == 16  # a DataIDList, not one ID repeated
        crc = profile2_crc8(ids)
        for _ in range(400):
            payload = bytes(rng.randrange(256) for _ in range(8))
            assert crc(payload) == compute_profile2_crc(payload, ids[payload[1] & 0x0F]), (msg.name, payload.hex())
    every = [i for m in DB.messages for i in codec._data_ids(m)]
    assert len(set(every)) == len(every)  # no data ID shared by two messages or two counters


@given(payload=st.binary(min_size=8, max_size=8), data_id=st.integers(0, 255))
@SETTINGS
def test_crc_table_equals_cantools_for_random_payloads(payload, data_id):
    assert profile2_crc8(data_id)(payload) == compute_profile2_crc(payload, data_id)
    msg = DB.get_message_by_name("RIG_Feedback")
    comp = CompiledMessage(msg, data_id, [], E2E_CRC, E2E_COUNTER)
    assert comp.crc_ok(payload) == check_profile2_crc(payload, data_id)
    fixed = apply_profile2_crc(payload, data_id)
    assert comp.crc_ok(fixed) and check_profile2_crc(fixed, data_id)


# --------------------------------------------------------------------------------- which messages
def test_our_messages_are_compiled_and_the_others_fall_back():
    assert Link("RTHS", DB).fallback_reasons == {} and Link("RIG", DB).fallback_reasons == {}
    reasons = LINK_ODD.fallback_reasons
    assert set(reasons) == set(FALLBACK)
    assert "big_endian" in reasons["ODD_BigEndian"] and "float" in reasons["ODD_Float"]
    assert "multiplexed" in reasons["ODD_Mux"] and "length 4" in reasons["ODD_Short"]
    assert "no E2E signal" in reasons["ODD_NoE2E"]
    assert set(Link("RTHS", DB, compiled=False).fallback_reasons) == {m.name for m in DB.messages}


# ---------------------------------------------------------------------------------------- encoding
def _in_range(sig):
    """Physical values inside the DBC range, many on a raw step or exactly half-way between two."""
    lo, hi = float(sig.minimum), float(sig.maximum)
    rmin, rmax = raw_range(sig)
    scale, offset = sig.conversion.scale, sig.conversion.offset
    on_grid = st.integers(rmin, rmax).map(lambda r: r * scale + offset)
    ties = st.integers(rmin, rmax - 1).map(lambda r: (r + 0.5) * scale + offset)
    choices = [st.sampled_from(sorted(sig.choices))] if sig.choices else []
    ints = [st.integers(math.ceil(lo), math.floor(hi))] if scale == 1 else []
    return st.one_of(st.floats(lo, hi), st.sampled_from([lo, hi, sig.minimum, sig.maximum]),
                     on_grid.filter(lambda v: lo <= v <= hi), ties.filter(lambda v: lo <= v <= hi),
                     *choices, *ints)


def _anything(sig):
    """In range, just outside it (within and beyond cantools' 1e-6 LSB tolerance), far outside, NaN,
    infinities, booleans, choice names, None."""
    lo, hi, span = float(sig.minimum), float(sig.maximum), float(sig.maximum) - float(sig.minimum)
    eps = abs(sig.conversion.scale) * 1e-6
    near = [lo - eps * k for k in (0.5, 1, 2)] + [hi + eps * k for k in (0.5, 1, 2)]
    names = [st.sampled_from([str(v) for v in sig.choices.values()])] if sig.choices else []
    return st.one_of(_in_range(sig), st.sampled_from(near), st.floats(lo - 3 * span, hi + 3 * span),
                     st.floats(allow_nan=True, allow_infinity=True), st.integers(-2 ** 70, 2 ** 70),
                     st.booleans(), *names, st.none())


@pytest.mark.parametrize("db,msg", COMPILED, ids=IDS)
def test_in_range_values_encode_to_the_bytes_cantools_gives(db, msg):
    comp = _compiled(db, msg)
    sigs = _user_signals(msg)

    @given(values=st.fixed_dictionaries({s.name: _in_range(s) for s in sigs}), counter=st.integers(0, 15))
    @SETTINGS
    def check(values, counter):
        try:
            want = _reference_encode(msg, values, counter)
        except (cantools.database.EncodeError, OverflowError):
            assume(False)  # in the DBC range but not in the raw bits (the odd DBC): the next test
        got = comp.encode(values, counter)
        assert got is not None, values
        assert bytes(got) == want, (values, counter, bytes(got).hex(), want.hex())

    check()


@pytest.mark.parametrize("db,msg", COMPILED, ids=IDS)
def test_any_value_is_refused_exactly_where_cantools_raises(db, msg):
    """Accepted -> the same bytes; cantools raises -> refused (the link then raises cantools' error);
    a number cantools accepts is never left to cantools."""
    comp = _compiled(db, msg)
    ctrl, ref = Link("RTHS", db), Link("RTHS", db, compiled=False)

    @given(values=st.fixed_dictionaries({s.name: _anything(s) for s in _user_signals(msg)}),
           counter=st.one_of(st.integers(0, 15), st.sampled_from([-1, 16, 3.0, 7.5, math.nan])))
    @SETTINGS
    def check(values, counter):
        try:
            want, error = _reference_encode(msg, values, counter), None
        except Exception as err:  # noqa: BLE001 - whatever cantools raises is the reference
            want, error = None, type(err)
        got = comp.encode(values, counter)
        if error is not None:
            assert got is None, (values, counter, error)
        elif got is not None:
            assert bytes(got) == want, (values, counter)
        else:  # only non-numbers (choice names, ...) may be left to cantools
            assert not all(isinstance(v, (int, float)) for v in [counter, *values.values()]), values
        for link in (ctrl, ref):
            if error is None:
                assert bytes(link.encode(msg.name, values, counter=counter).data) == want
            else:
                with pytest.raises(error):
                    link.encode(msg.name, values, counter=counter)

    check()


def test_irregular_inputs_give_what_cantools_gives():
    ctrl, ref = Link("RTHS", DB), Link("RTHS", DB, compiled=False)
    msg = DB.get_message_by_name("RTHS_Command")
    cases = [{"command_mode": "ACTIVE", "valve_cmd_v": 1.0, "cycle_count": 3},       # a choice name
             {"command_mode": 1, "valve_cmd_v": 1.0, "cycle_count": 3, E2E_COUNTER: 9},  # overridden
             {"command_mode": 1, "valve_cmd_v": 1.0, "cycle_count": 3, "extra_v": 0.0},  # unknown
             {"command_mode": 1, "valve_cmd_v": 1.0},                                   # missing
             {"command_mode": 1, "valve_cmd_v": None, "cycle_count": 3}]                # None
    for values in cases:
        outcomes = []
        for link in (ctrl, ref):
            try:
                outcomes.append(bytes(link.encode(msg.name, values, counter=5).data))
            except Exception as err:  # noqa: BLE001
                outcomes.append(type(err))
        assert outcomes[0] == outcomes[1], values
    assert isinstance(outcomes[0], type) and issubclass(outcomes[0], cantools.database.EncodeError)


def test_refused_values_raise_cantools_errors_naming_signal_value_and_range():
    link = Link("RTHS", DB)
    with pytest.raises(cantools.database.EncodeError) as err:
        link.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": 10.5, "cycle_count": 0,
                                     "session_id": 0})
    assert "valve_cmd_v = 10.5" in str(err.value) and "[-10, 10]" in str(err.value)
    with pytest.raises(ValueError, match=r"valve_cmd_v = nan"):
        link.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": math.nan, "cycle_count": 0,
                                     "session_id": 0})
    with pytest.raises(cantools.database.EncodeError, match=r"e2e_counter = 16 .*\[0, 15\]"):
        link.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": 0.0, "cycle_count": 0,
                                     "session_id": 0}, counter=16)
    # inside the DBC range [-40, 40] but beyond the 7 signed bits: raw (35 + 3) / 0.5 = 76 > 63
    with pytest.raises(OverflowError, match=r"odd_a = 35.0 is raw 76, .*\[-64, 63\]"):
        LINK_ODD.encode("ODD_Scaled", {"odd_a": 35.0, "odd_b": 0, "odd_c": 0.0, "odd_d": 2})


# ---------------------------------------------------------------------------------------- decoding
@pytest.mark.parametrize("db,msg", COMPILED, ids=IDS)
def test_decoded_values_equal_cantools_bit_for_bit(db, msg):
    comp = _compiled(db, msg)  # no receiver ranges: every payload decodes

    @given(payload=st.binary(min_size=8, max_size=8))
    @SETTINGS
    def check(payload):
        want = msg.decode(payload, decode_choices=False, scaling=True)
        for data in (payload, bytearray(payload)):
            assert _bits(comp.decode(data)) == _bits(want)

    check()


def _frames(db):
    """Random frames: our IDs and others, right and wrong lengths, fixed or random CRCs, counters that
    step, repeat and jump, odd flags, and time steps that sometimes exceed the resync time."""
    msgs = db.messages
    frame = st.tuples(st.integers(0, len(msgs) + 1), st.binary(min_size=0, max_size=8),
                      st.binary(min_size=8, max_size=8), st.integers(0, 9), st.integers(0, 15),
                      st.sampled_from([0, 1_000_000, 1_000_000, 700_000_000]))
    return st.lists(frame, min_size=1, max_size=40)


def _make(db, pick, short, payload, how, counter):
    msgs = db.messages
    if pick >= len(msgs):
        return can.Message(arbitration_id=0x7FF if pick == len(msgs) else 0x111, data=payload,
                           is_extended_id=pick > len(msgs))
    msg = msgs[pick]
    data = bytearray(short if how == 0 else payload[:msg.length])
    if how >= 3 and len(data) >= 2:  # a good CRC: the decode and the counter checks see this frame
        data[1] = (data[1] & 0xF0) | counter
        data = codec.apply_e2e(bytes(data), codec._data_ids(msg) or (0,) * 16)
    return can.Message(arbitration_id=msg.frame_id, data=bytes(data), is_extended_id=False,
                       is_remote_frame=how == 2 and counter == 0)


@pytest.mark.parametrize("node", ["RTHS", "RIG"])
@pytest.mark.parametrize("which", ["ours", "odd"])
def test_every_frame_gets_the_class_and_values_cantools_gives(node, which):
    db = DB if which == "ours" else ODD

    @given(frames=_frames(db))
    @SEQUENCES
    def check(frames):
        fast, ref = Link(node, db), Link(node, db, compiled=False)
        now = 0
        for pick, short, payload, how, counter, dt in frames:
            now += dt
            frame = _make(db, pick, short, payload, how, counter)
            a, b = fast.classify(frame, now), ref.classify(frame, now)
            assert (a.kind, a.name, a.counter, a.lost) == (b.kind, b.name, b.counter, b.lost)
            assert (a.values is None) == (b.values is None)
            if a.values is not None:
                assert _bits(a.values) == _bits(b.values)
        assert fast.stats.as_dict() == ref.stats.as_dict()

    check()


def test_a_value_in_range_but_not_in_the_value_table_is_out_of_range():
    """odd_mode: range [0, 3], table {0, 1, 7, 20}: 2 is refused on receipt, 1 accepted (our DBC's
    tables cover their whole ranges, so only the odd DBC can tell)."""
    msg = ODD.get_message_by_name("ODD_Choices")
    for mode, kind in ((2, codec.OUT_OF_RANGE), (1, codec.VALID)):
        raw = bytearray(8)
        raw[1] = mode << 4
        data = codec.apply_e2e(bytes(raw), codec._data_ids(msg))
        frame = can.Message(arbitration_id=msg.frame_id, data=bytes(data), is_extended_id=False)
        for link in (Link("RTHS", ODD), Link("RTHS", ODD, compiled=False)):
            assert link.classify(frame, 0).kind == kind, (mode, link.fallback_reasons.get(msg.name))
