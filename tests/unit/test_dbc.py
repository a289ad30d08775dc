"""The DBC is the single definition of the protocol: it must be complete, consistent and parseable by
two independent tools, and every message must survive a round trip through the link."""
from __future__ import annotations

import random
import re

import cantools
import pytest

from rths_common.link.codec import E2E_COUNTER, E2E_CRC, REQUIRED, VALID, Link, default_dbc_path

UNIT_OF_SUFFIX = {"_m": "m", "_n": "N", "_v": "V", "_pa": "Pa", "_a": "A", "_s": "s", "_m_per_s": "m/s",
                  "_hz": "Hz", "_pct": "%"}


def _suffix_unit(name: str) -> str | None:
    for suffix in sorted(UNIT_OF_SUFFIX, key=len, reverse=True):
        if name.endswith(suffix):
            return UNIT_OF_SUFFIX[suffix]
    return None


def test_loads_strict_and_defines_the_protocol(db):
    names = {m.name for m in db.messages}
    assert set(REQUIRED) <= names
    for msg in db.messages:
        assert msg.length == 8 and not msg.is_extended_frame
        assert {E2E_CRC, E2E_COUNTER} <= {s.name for s in msg.signals}
        crc = msg.get_signal_by_name(E2E_CRC)
        ctr = msg.get_signal_by_name(E2E_COUNTER)
        # AUTOSAR E2E profile 2 layout: CRC in byte 0, counter in the low nibble of byte 1
        assert (crc.start, crc.length) == (0, 8) and (ctr.start, ctr.length) == (8, 4)


def test_every_signal_has_range_and_unit_suffix(db):
    for msg in db.messages:
        for sig in msg.signals:
            assert sig.minimum is not None and sig.maximum is not None, f"{msg.name}.{sig.name}"
            assert sig.minimum < sig.maximum
            expected = _suffix_unit(sig.name)
            assert (sig.unit or None) == expected, (
                f"{msg.name}.{sig.name}: unit {sig.unit!r} does not match the name suffix")


def test_cycle_times_and_value_tables(db):
    periodic = [m for m in db.messages if m.name != "RTHS_Control"]
    for msg in periodic:
        assert msg.cycle_time and msg.cycle_time > 0, msg.name
    assert db.get_message_by_name("RTHS_Control").send_type == "Event"
    status = db.get_message_by_name("RIG_Status")
    assert {str(v) for v in status.get_signal_by_name("rig_state").choices.values()} >= {"OFF", "ARMED", "RUNNING",
                                                                            "FAULT"}
    assert str(status.get_signal_by_name("first_fault").choices[1]) == "WATCHDOG"
    fault_bits = [s for s in status.signals if s.name.startswith("fault_")]
    assert len(fault_bits) >= 6 and all(s.choices for s in fault_bits)
    assert str(db.get_message_by_name("RTHS_Command").get_signal_by_name("command_mode").choices[0]) == "NULL"


def test_canmatrix_reads_the_same_messages_and_signals(db):
    canmatrix_formats = pytest.importorskip("canmatrix.formats")
    cm = canmatrix_formats.loadp_flat(str(default_dbc_path()))
    frames = {f.name: f for f in cm.frames}
    assert set(frames) == {m.name for m in db.messages}
    for msg in db.messages:
        frame = frames[msg.name]
        assert frame.arbitration_id.id == msg.frame_id
        assert frame.size == msg.length
        theirs = {s.name: s for s in frame.signals}
        assert set(theirs) == {s.name for s in msg.signals}
        for sig in msg.signals:
            other = theirs[sig.name]
            assert other.size == sig.length
            assert other.is_signed == sig.is_signed
            assert float(other.factor) == pytest.approx(sig.scale, rel=1e-12)
            assert float(other.offset) == pytest.approx(sig.offset)
            assert float(other.min) == pytest.approx(sig.minimum)
            assert float(other.max) == pytest.approx(sig.maximum)
            assert (other.unit or "") == (sig.unit or "")


def _values_at(msg, pick) -> dict:
    out = {}
    for sig in msg.signals:
        if sig.name in (E2E_CRC, E2E_COUNTER):
            continue
        if sig.choices:
            keys = sorted(sig.choices)
            out[sig.name] = pick(keys[0], keys[-1], keys)
        else:
            out[sig.name] = pick(sig.minimum, sig.maximum, None)
    return out


def _quantize(sig, value):
    raw = round((value - sig.offset) / sig.scale)
    return raw * sig.scale + sig.offset


@pytest.mark.parametrize("where", ["min", "max", "random"])
def test_every_message_round_trips(db, where):
    rng = random.Random(7)
    tx, rx = Link("RTHS", db), Link("RIG", db)
    for msg in db.messages:
        for repeat in range(20 if where == "random" else 1):
            if where == "min":
                values = _values_at(msg, lambda lo, hi, keys: lo)
            elif where == "max":
                values = _values_at(msg, lambda lo, hi, keys: hi)
            else:
                values = _values_at(msg, lambda lo, hi, keys: rng.choice(keys) if keys else rng.uniform(lo, hi))
                for sig in msg.signals:  # integer-valued signals stay integers
                    if sig.name in values and sig.scale == 1 and not sig.choices:
                        values[sig.name] = int(values[sig.name])
            sender, receiver = (tx, rx) if msg.senders == ["RTHS"] else (rx, tx)
            frame = sender.encode(msg.name, values)
            got = receiver.classify(frame, now_ns=repeat)
            assert got.kind == VALID, (msg.name, values, got)
            for name, value in values.items():
                sig = msg.get_signal_by_name(name)
                # decoded equals the value quantized to the signal's resolution
                assert got.values[name] == pytest.approx(_quantize(sig, value), abs=sig.scale * 1e-6)


def test_out_of_range_value_refused_on_encode(db):
    link = Link("RTHS", db)
    with pytest.raises(cantools.database.EncodeError):
        link.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": 10.5, "cycle_count": 0,
                                     "session_id": 0})


def test_readme_protocol_table_matches_dbc(db):
    from rths_common.link.protocol_doc import protocol_table
    from tests.conftest import REPO

    readme = (REPO / "README.md").read_text()
    assert protocol_table(db) in readme, (
        "README protocol table is out of date: regenerate with `python tools/protocol_table.py`")
    assert re.search(r"## Protocol", readme)


def test_the_protocol_enums_are_the_dbc_value_tables():
    """The enums both programs use equal the DBC's VAL_ tables as a second parser reads them, and the
    plain-int constants of the controller (runtime/rig_values.py) and the rig node are those enums' values."""
    canmatrix_formats = pytest.importorskip("canmatrix.formats")
    from controller.runtime import rig_values as loop  # the controller's plain-int view
    from rig_sim import node, states
    from rths_common.link import values

    cm = canmatrix_formats.loadp_flat(str(default_dbc_path()))
    frames = {f.name: f for f in cm.frames}
    for name, (message, signal) in values.VALUE_TABLES.items():
        table = next(s for s in frames[message].signals if s.name == signal).values
        enum = getattr(values, name)
        assert {int(k): str(v) for k, v in table.items()} == {m.value: m.name for m in enum}, name
    rs, fl, req = values.RigState, values.Fault, values.ControlRequest
    assert (loop.RIG_OFF, loop.RIG_ARMED, loop.RIG_RUNNING, loop.RIG_FAULT) == (rs.OFF, rs.ARMED, rs.RUNNING, rs.FAULT)
    assert (states.OFF, states.ARMED, states.RUNNING, states.FAULT) == (rs.OFF, rs.ARMED, rs.RUNNING, rs.FAULT)
    assert (loop.REQ_ARM, loop.REQ_RUN, loop.REQ_HOLD, loop.REQ_STOP, loop.REQ_RESET) == \
        (node.REQ_ARM, node.REQ_RUN, node.REQ_HOLD, node.REQ_STOP, node.REQ_RESET) == \
        (req.ARM, req.RUN, req.HOLD, req.STOP, req.RESET_FAULTS)
    assert node.FAULT_NAMES == {f.value: f.name for f in fl}
    assert loop.FAULT_NAMES == {f.value: f.name for f in fl if f.value != 0}
    assert (states.F_WATCHDOG, states.F_STROKE, states.F_FORCE, states.F_SUPPLY, states.F_COMMAND_E2E,
            states.F_SENSOR, states.F_STOP, states.F_INTERNAL, states.F_LOCKSTEP) == tuple(range(1, 10))
    assert [fl(states.F_STROKE).name, fl(states.F_LOCKSTEP).name] == ["STROKE_LIMIT", "LOCKSTEP_TIMEOUT"]
    assert all(type(c) is int for c in (loop.RIG_FAULT, loop.REQ_STOP, states.F_WATCHDOG, node.REQ_RESET))


def _edited_dbc(tmp_path, old: str, new: str, name: str = "edited.dbc", count: int = 1):
    text = default_dbc_path().read_text()
    assert text.count(old) >= 1, old
    path = tmp_path / name
    path.write_text(text.replace(old, new, count))
    return path


def test_the_dbc_is_read_as_dbc_whatever_the_file_is_called(tmp_path):
    """A lab keeps its rig's DBC under any name (rig_v2.txt): the format is never guessed from it."""
    from rths_common.link.codec import load_database

    path = _edited_dbc(tmp_path, "BO_ ", "BO_ ", name="rig_v2.txt")
    assert load_database(path).get_message_by_name("RIG_Feedback").frame_id == 288


def test_overlapping_signals_are_refused(tmp_path):
    """cantools' strict mode is what refuses a layout where two signals share bits: control_request
    moved onto e2e_counter's bits would decode the counter as a request."""
    from rths_common.errors import DbcError
    from rths_common.link.codec import load_database

    path = _edited_dbc(tmp_path, " SG_ control_request : 12|4@1+", " SG_ control_request : 10|4@1+")
    with pytest.raises(DbcError, match="not a valid DBC file"):
        load_database(path)


def test_a_required_signal_missing_is_named(tmp_path):
    from rths_common.errors import DbcError
    from rths_common.link.codec import load_database

    path = _edited_dbc(tmp_path, "control_request", "control_req", count=-1)  # its comment and values too
    with pytest.raises(DbcError, match=r"message RTHS_Control lacks signal\(s\) control_request"):
        load_database(path)
