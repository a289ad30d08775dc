"""The loop's per-cycle I/O fast paths give what the general paths give: the feedback frame read without
a Received object or a values dict (same loop state, safety window, counters and frame records for good
and bad frames alike), the command encoded without a dict (same frames), and the telemetry row taken from
the diagnostics by key."""
from __future__ import annotations

import itertools
import math

import can
import numpy as np
import pytest
from hypothesis import given

from controller.commands.demo import scenario_path
from controller.commands.runner import _diagnostic_keys
from controller.config.testdef import load_test
from controller.runtime import loop as loopmod
from controller.runtime import safety as sf
from controller.runtime.loop import ArrayTarget, ControlLoop
from controller.runtime.telemetry import RunFolder, read_telemetry
from rths_common.link.codec import Link
from tests.unit.test_codec_compiled import DB, SEQUENCES, _frames, _make

CHANNEL = itertools.count()


@pytest.fixture
def clock(monkeypatch):
    """A settable perf_counter_ns for the loop: both loops of a test see the same instants."""
    now = [10_000_000_000]
    monkeypatch.setattr(loopmod.time, "perf_counter_ns", lambda: now[0])
    return now


def _loop(path, bus=None) -> ControlLoop:
    cfg = load_test(scenario_path("hybrid_vrths_elcentro.toml"))  # the demo's OSI case: 12 comp columns
    law_keys, comp_keys = _diagnostic_keys(cfg)
    run = RunFolder(path, [f"law_{k}" for k in law_keys] + [f"comp_{k}" for k in comp_keys], 1000)
    bus = bus or can.Bus(interface="virtual", channel=f"loop-io-{next(CHANNEL)}")
    return ControlLoop(bus, Link("RTHS"), cfg, ArrayTarget(np.zeros(100)), run)


def _general(loop: ControlLoop) -> ControlLoop:
    """The same loop with every feedback frame through Link.classify (the reader always declines)."""
    loop._read_feedback = lambda frame, now_ns: None
    return loop


def _state(loop: ControlLoop) -> tuple:
    s = loop.safety
    return (loop.fb_disp_m.hex(), loop.fb_force_n.hex(), loop.fb_ns, loop.fb_counter_echo, loop.fb_new,
            loop.rig_state, loop.rig_first_fault, loop.rig_status_ns, dict(loop.hydraulics),
            list(s._window), s._win_bad, s._win_pos, s._win_n, loop.link.stats.as_dict(),
            [{k: v for k, v in e.items()} for e in loop._events])


def _frame_records(loop: ControlLoop) -> bytes:
    f = loop.run.frames
    return f.buf[: f.n].tobytes()


def test_feedback_frames_leave_the_loop_as_the_general_path_leaves_it(tmp_path, clock):
    """Random sequences of our frames (good, bad CRC, repeated, jumping and resynced counters, wrong
    lengths, values out of range), foreign IDs and odd flags, fed to both loops at the same instants."""
    runs = itertools.count()

    @given(frames=_frames(DB))
    @SEQUENCES
    def check(frames):
        k = next(runs)
        fast, general = _loop(tmp_path / f"f{k}"), _general(_loop(tmp_path / f"g{k}"))
        for pick, short, payload, how, counter, dt in frames:
            clock[0] += dt
            frame = _make(DB, pick, short, payload, how, counter)
            fast._take(frame)
            general._take(frame)
            assert _state(fast) == _state(general), frame
        assert _frame_records(fast) == _frame_records(general)
        for loop in (fast, general):
            loop.bus.shutdown()
            loop.run.close()

    check()


def test_bad_feedback_frames_are_counted_in_the_safety_window(tmp_path, clock):
    rig = Link("RIG")
    loop = _loop(tmp_path / "run")
    good = rig.encode("RIG_Feedback", {"command_counter_echo": 3, "disp_m": 0.002, "force_n": -15.5})
    bad_crc = can.Message(arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 1]) + good.data[1:],
                          is_extended_id=False)
    loop._take(good)
    assert (loop.fb_disp_m, loop.fb_force_n, loop.fb_counter_echo, loop.fb_new) == (0.002, -15.5, 3, True)
    loop.fb_new = False
    clock[0] += 1_000_000
    loop._take(good)      # the same alive counter again: stale
    loop._take(bad_crc)
    assert loop.fb_new is False and loop.safety._win_bad == 2 and loop.safety._win_n == 3
    assert loop.link.stats.per_message["RIG_Feedback"] == {**dict.fromkeys(loop.link.stats.classes, 0),
                                                           "valid": 1, "counter_repeat": 1, "crc_error": 1}
    loop.bus.shutdown()
    loop.run.close()


def test_the_command_goes_out_as_the_general_encoder_sends_it(tmp_path, clock):
    chan = f"loop-io-{next(CHANNEL)}"
    fast = _loop(tmp_path / "f", can.Bus(interface="virtual", channel=chan))
    general = _loop(tmp_path / "g", can.Bus(interface="virtual", channel=chan + "-g"))
    heard = can.Bus(interface="virtual", channel=chan)
    sent = []
    for k, (valve, active) in enumerate([(0.0, False), (3.3, True), (-12.0, True), (10.0, True),
                                         (-1e-9, False), (9.99999, True)] * 4):
        fast.cycle = general.cycle = k * 400_000_000  # the clock tick wraps at 16 bits
        fast._missed_ticks = general._missed_ticks = k
        clock[0] += 1_000_000
        fast._cycle_io(valve, active)
        general._send("RTHS_Command", {"command_mode": 1 if active else 0,
                                       "valve_cmd_v": max(-10.0, min(10.0, valve)),
                                       "cycle_count": (general.cycle + general._missed_ticks) % 65536,
                                       "session_id": 0})
        sent.append(heard.recv(timeout=1.0))
        assert fast._cmd_counter == general._cmd_counter == sent[-1].data[1] & 0x0F
    ref = Link("RTHS")
    assert [bytes(m.data) for m in sent] == [bytes(ref.encode("RTHS_Command", {
        "command_mode": 1 if a else 0, "valve_cmd_v": max(-10.0, min(10.0, v)),
        "cycle_count": (k * 400_000_000 + k) % 65536, "session_id": 0}, counter=k % 16).data)
        for k, (v, a) in enumerate([(0.0, False), (3.3, True), (-12.0, True), (10.0, True), (-1e-9, False),
                                    (9.99999, True)] * 4)]
    assert all(m.arbitration_id == 0x110 and not m.is_extended_id and m.dlc == 8 for m in sent)
    assert _frame_records(fast) == _frame_records(general)
    assert fast.link.stats.as_dict() == general.link.stats.as_dict()
    for bus in (fast.bus, general.bus, heard):
        bus.shutdown()
    fast.run.close()
    general.run.close()


def test_a_refused_command_raises_what_the_general_encoder_raises(tmp_path):
    loop = _loop(tmp_path / "run")
    with pytest.raises(ValueError, match="valve_cmd_v = nan"):
        loop._put(loop._encode_command(1, math.nan, 0, 0), True)
    loop.bus.shutdown()
    loop.run.close()


def test_each_diagnostic_lands_in_its_own_column(tmp_path):
    loop = _loop(tmp_path / "run")
    for k in range(40):  # OSI and the law move off their initial values
        target = 0.002 * math.sin(0.3 * k)
        command = loop.comp.step(target, 0.9 * target)
        loop.law.step(command, 0.9 * target, 100.0)
        loop._record(sf.RUNNING, target, command, 0.9 * target, 100.0, 1.5, 1e-3, True, 1_000_000, 20_000,
                     0)
    law, comp = loop.law.diagnostics(), loop.comp.diagnostics()
    loop.run.close()
    row = read_telemetry(tmp_path / "run")[-1]
    assert len({v for v in comp.values()}) > 6  # the columns can tell a swap
    for key, value in law.items():
        assert row[f"law_{key}"] == value, key
    for key, value in comp.items():
        assert row[f"comp_{key}"] == value, key
    loop.bus.shutdown()


@pytest.mark.parametrize("keys", [(), ("a",), ("b", "a"), ("c", "a", "b")])
def test_diagnostic_values_come_in_key_order(keys):
    d = {"a": 1.0, "b": 2.0, "c": 3.0}
    assert loopmod._values_getter(keys)(d) == tuple(d[k] for k in keys)
