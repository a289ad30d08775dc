"""Sessions (issue 14): the rig obeys only the session that armed it, with fresh ticks, and only a
controller that speaks its protocol version; a replayed frame log neither arms nor moves it."""
from __future__ import annotations

import logging
from pathlib import Path

import cantools
import pytest

from controller.runtime.session import ControllerSession
from rig_sim import node as rn
from rths_common.link.codec import default_dbc_path, load_database
from rths_common.link.session import REFUSALS, TICK_MODULO, protocol_version, tick_delta
from rths_common.link.values import _from_value_tables
from tests.kits.wire_session import Peer
from tests.unit.test_rig_node import FakePlant, Harness

DB = load_database()


def _dbc_with(tmp_path: Path, old: str, new: str) -> Path:
    text = default_dbc_path().read_text()
    assert old in text
    path = tmp_path / "changed.dbc"
    path.write_text(text.replace(old, new))
    return path


# ------------------------------------------------------------------ protocol version
def test_protocol_version_ignores_comments_and_re_saving_but_not_a_layout_change(tmp_path):
    v = protocol_version(DB)
    assert 1 <= v <= 0xFFFF
    resaved = tmp_path / "resaved.dbc"
    resaved.write_text(DB.as_dbc_string())  # what a CAN tool's "save as" does: another file, same layout
    assert resaved.read_bytes() != default_dbc_path().read_bytes()
    assert protocol_version(load_database(resaved)) == v
    comment = _dbc_with(tmp_path, '"Rig clock since start."', '"The rig\'s clock."')
    assert protocol_version(load_database(comment)) == v
    # the case: disp_m scaled x 10 on one side
    scaled = _dbc_with(tmp_path, "SG_ disp_m : 16|24@1- (1E-007,0)", "SG_ disp_m : 16|24@1- (1E-006,0)")
    assert protocol_version(load_database(scaled)) != v
    moved = _dbc_with(tmp_path, '"48,49,50,51,', '"49,48,50,51,')  # two data IDs of RIG_Feedback swapped
    assert protocol_version(load_database(moved)) != v


def test_tick_width_and_refusal_names_are_the_dbcs():
    cmd = DB.get_message_by_name("RTHS_Command").get_signal_by_name("cycle_count")
    assert 1 << cmd.length == TICK_MODULO
    table = DB.get_message_by_name("RIG_Session").get_signal_by_name("last_refusal").choices
    assert [str(table[i]).lower() for i in range(1, len(REFUSALS) + 1)] == list(REFUSALS)
    assert str(table[0]) == "NONE" and "Refusal" not in _from_value_tables()  # names come from REFUSALS
    assert tick_delta(0, TICK_MODULO - 1) == 1 and tick_delta(5, 5) == 0 and tick_delta(4, 5) == -1


# ------------------------------------------------------------------ the rig's gate
def _armed(h: Harness, volts: float = 1.0) -> None:
    """The harness's own session arms, runs and drives the valve."""
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    assert h.node.state == rn.RUNNING and h.node.session.owner == h.session.nonce
    h.command(volts)


def _other(h: Harness) -> Peer:
    peer = Peer(h.ctrl)
    peer.see(m for _, m in h.bus.sent)
    return peer


def _send(h: Harness, msg) -> None:
    h.bus.inbox.append(msg)
    h.node.poll(0.0)


def test_arm_binds_the_rig_to_its_session_and_the_status_says_whose():
    h = Harness(plant=FakePlant())
    _armed(h)
    sess = [rx.values for _, rx in h.received("RIG_Session")]
    assert sess[-1]["session_id"] == h.session.nonce
    assert sess[-1]["protocol_version"] == protocol_version(DB)
    h.control(rn.REQ_HOLD)
    h.control(rn.REQ_STOP)              # the session ends with the rig back in OFF
    assert h.node.state == rn.OFF and h.node.session.owner == 0
    assert [rx.values for _, rx in h.received("RIG_Session")][-1]["session_id"] == 0


def test_a_second_controller_is_refused_and_moves_nothing():
    plant = FakePlant()
    h = Harness(plant=plant)
    _armed(h, volts=1.0)
    b = _other(h)
    valves = len(plant.valves)
    for req in (rn.REQ_ARM, rn.REQ_RUN, rn.REQ_HOLD, rn.REQ_STOP):
        _send(h, b.control(req))
        assert h.node.state == rn.RUNNING
    for _ in range(5):                  # its commands, with its nonce and (after its STOP) without
        _send(h, b.command(-5.0))
    _send(h, b.command(-5.0, tick=h.k))  # even with the owner's next tick
    h.idle(0.002)
    assert h.node.report.commands_valid == 1  # the owner's one command, nothing of b's
    assert h.node.valve_v == pytest.approx(1.0, abs=1e-3)
    assert all(v == pytest.approx(1.0, abs=1e-3) for v in plant.valves[valves:])
    refused = h.node.session.refusals
    assert refused["foreign_session"] == 4 + 6 and sum(refused.values()) == 10
    h.received()
    assert b.see(m for _, m in h.bus.sent) or b.session.seen
    reason, detail = b.session.check_before_arm("RUNNING")
    assert reason == "rig_owned" and f"rig owned by session 0x{h.session.nonce:04x}" in detail


def test_an_injected_or_replayed_command_is_refused_at_its_first_frame():
    h = Harness(plant=FakePlant())
    _armed(h, volts=1.0)
    own = h.session.tag
    for tick, reason in ((h.k - 1, "stale_tick"), (h.k - 2, "stale_tick"),
                         (h.k + h.node._max_gap, "tick_jump")):
        before = h.node.report.commands_valid
        _send(h, h.ctrl.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": -4.0,
                                                "cycle_count": tick % TICK_MODULO, "session_id": own}))
        assert h.node.report.commands_valid == before and h.node.session.refusals[reason] >= 1
        assert h.node.valve_v == pytest.approx(1.0, abs=1e-3)
    assert h.node.session.refusals["stale_tick"] == 2 and h.node.session.refusals["tick_jump"] == 1
    h.k += h.node._max_gap - 1          # a stall within the bound: taken
    h.command(2.0)
    assert h.node.valve_v == pytest.approx(2.0, abs=1e-3)
    # the whole machine stopped for 0.5 s: the tick comes back 500 periods + the bound ahead, taken
    # (the rig's watchdog has tripped meanwhile: it answers at null, as it would after any silence)
    h.clock.t_ns += 500 * 1_000_000
    h.k += 500 + h.node._max_gap - 1
    before = h.node.report.commands_valid
    h.command(2.0)
    assert h.node.report.commands_valid == before + 1 and h.node.session.refusals["tick_jump"] == 1
    # the refused frames left the link's alive-counter state alone: no counter error on the owner's stream
    assert h.node.link.stats.per_message["RTHS_Command"]["counter_repeat"] == 0


def test_arm_needs_the_current_challenge_and_a_replayed_log_never_arms_or_moves_the_rig():
    plant = FakePlant()
    h = Harness(plant=plant)
    log = []                            # every frame the controller sends during one session
    real_recv = h.bus.recv

    def recv(timeout=None):
        msg = real_recv(timeout)
        if msg is not None:
            log.append(msg)
        return msg

    h.bus.recv = recv
    _armed(h, volts=1.5)
    h.stream(0.02, volts=1.5)
    h.control(rn.REQ_HOLD)
    h.control(rn.REQ_STOP)
    h.bus.recv = real_recv
    assert h.node.state == rn.OFF
    valid = h.node.report.commands_valid
    plant.valves.clear()
    for msg in log:                     # the replay, onto the idle rig
        _send(h, msg)
        assert h.node.state == rn.OFF
    h.idle(0.01)
    assert set(plant.valves) == {0.0}
    assert h.node.report.commands_valid == valid
    refused = h.node.session.refusals
    n_cmd = sum(1 for m in log if m.arbitration_id == 0x110)
    assert refused["stale_challenge"] == 1          # the ARM: the challenge has changed since
    assert refused["no_session"] == n_cmd + 3       # every command, RUN, HOLD, STOP
    assert h.node.report.transitions[-1][1] == "OFF"


def test_version_mismatch_is_refused_at_arming_naming_both(tmp_path, caplog):
    other_db = load_database(_dbc_with(tmp_path, "SG_ disp_m : 16|24@1- (1E-007,0)",
                                       "SG_ disp_m : 16|24@1- (1E-006,0)"))
    h = Harness(plant=FakePlant())
    peer = Peer(type(h.ctrl)("RTHS", other_db))
    peer.see(m for _, m in h.bus.sent)
    caplog.set_level(logging.WARNING, logger="rig_sim.session")
    _send(h, peer.control(rn.REQ_ARM))
    assert h.node.state == rn.OFF and h.node.session.refusals["version_mismatch"] == 1
    theirs, ours = protocol_version(other_db), protocol_version(DB)
    assert f"0x{theirs:04x}" in caplog.text and f"0x{ours:04x}" in caplog.text
    status = [rx.values for _, rx in h.received("RIG_Session")][-1]
    assert status["last_refusal"] == 1 + REFUSALS.index("version_mismatch")
    # the controller sees the mismatch before it sends an ARM
    peer.session.note(status)
    reason, detail = peer.session.check_before_arm("OFF")
    assert reason == "protocol_mismatch" and f"0x{theirs:04x}" in detail and f"0x{ours:04x}" in detail


def test_a_faulted_rig_is_reset_by_whoever_echoes_the_challenge():
    h = Harness(plant=FakePlant(), watchdog_timeout_s=0.005)
    _armed(h)
    h.idle(0.02)                        # the owner went silent: watchdog FAULT, owner kept
    assert h.node.state == rn.FAULT and h.node.session.owner == h.session.nonce
    b = _other(h)
    b.session.rig_challenge ^= 1        # a stale challenge: refused
    _send(h, b.control(rn.REQ_RESET))
    assert h.node.state == rn.FAULT and h.node.session.refusals["stale_challenge"] == 1
    b.see(m for _, m in h.bus.sent)
    _send(h, b.control(rn.REQ_RESET))
    assert h.node.state == rn.OFF and h.node.session.owner == 0


def test_controller_ticks_advance_by_one_per_command_and_jump_over_a_stall():
    s = ControllerSession(DB)
    ticks = [s.tick(0) for _ in range(3)]            # heartbeats: the loop's tick repeats
    ticks += [s.tick(k) for k in (0, 1, 2)]          # the run's first cycles
    ticks += [s.tick(2 + 1 + 7)]                     # a stall of 7 skipped deadlines
    ticks += [s.tick(10), s.tick(10)]                # the abort hold repeats the loop's tick
    assert [b - a for a, b in zip(ticks, ticks[1:])] == [1, 1, 1, 1, 1, 8, 1, 1]
    assert s.tag == 0
    arm = s.control(rn.REQ_ARM)
    assert s.tag == s.nonce == arm["session_id"] and arm["protocol_version"] == s.version
    s.control(rn.REQ_STOP)
    assert s.tag == 0


def test_cantools_reads_the_session_fields():
    db = cantools.database.load_file(str(default_dbc_path()))  # the plain loader, not ours
    ctl = db.get_message_by_name("RTHS_Control")
    data = ctl.encode({"e2e_crc": 0, "e2e_counter": 0, "control_request": 1, "session_id": 0xABCD,
                       "protocol_version": 0x1234, "challenge_echo": 0x00FF})
    assert ctl.decode(data)["session_id"] == 0xABCD and data[2:4] == b"\xcd\xab"


def test_the_command_peeker_sees_what_peek_sees_and_counts_nothing():
    import random

    import can

    from rths_common.link.codec import Link

    ctrl, rig = Link("RTHS"), Link("RIG")
    peek = rig.peeker("RTHS_Command", ("session_id", "cycle_count"))
    rng = random.Random(5)
    good = ctrl.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": 2.0, "cycle_count": 77,
                                        "session_id": 0xBEEF})
    control = ctrl.encode("RTHS_Control", {"control_request": 1, "session_id": 1, "protocol_version": 2,
                                           "challenge_echo": 3})
    frames = [good, control]  # a control frame: intact, but another ID than the peeker's
    for _ in range(300):
        data = bytearray(good.data)
        data[rng.randrange(8)] ^= 1 << rng.randrange(8)
        frames.append(can.Message(arbitration_id=good.arbitration_id, data=bytes(data), is_extended_id=False))
    frames.append(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:7]), is_extended_id=False))
    before = rig.stats.as_dict()
    for f in frames:
        seen = rig.peek(f)
        want = None if seen is None or seen[0] != "RTHS_Command" else (seen[1]["session_id"], seen[1]["cycle_count"])
        assert peek(f) == want
    assert peek(good) == (0xBEEF, 77)
    assert rig.stats.as_dict() == before
