"""Safety stays on while stopping (issue 14 item 6): the abort hold runs the safety checks every cycle and
any violation cuts to valve null at once (no further active command)."""
from __future__ import annotations

import math

import pytest

from controller.runtime import safety as sf
from controller.runtime.rig_values import RIG_FAULT
from tests.unit.test_loop_io import _loop


class FakeRig:
    """Stands in for the bus in ``_cycle_io``: records each command, answers with the next sample."""

    def __init__(self, loop, samples):
        self.loop = loop
        self.samples = iter(samples)  # (disp_m, force_n) per active command, then the last one forever
        self.sent: list[tuple[float, bool]] = []
        self.last = (0.001, 100.0)

    def __call__(self, valve_v, active, echo_timeout_s=None):
        self.sent.append((valve_v, active))
        self.last = next(self.samples, self.last)
        self.loop.fb_disp_m, self.loop.fb_force_n = self.last
        self.loop.fb_new = True
        self.loop.fb_ns = 0


def _aborting(tmp_path, samples, reason="tracking_error"):
    loop = _loop(tmp_path / "run")
    loop.lockstep = True               # no clock waits: the test gives the rig's answers
    rig = FakeRig(loop, samples)
    loop._cycle_io = rig
    loop._send = lambda name, values: None
    loop.fb_disp_m, loop.fb_force_n, loop.fb_ns, loop.fb_new = 0.001, 100.0, 0, True
    loop._abort(sf.Verdict(sf.STOP, reason, "test"))
    return loop, rig


def _active(rig):
    return [v for v, active in rig.sent if active]


def test_a_quiet_hold_runs_its_whole_time_under_control(tmp_path, monkeypatch):
    monkeypatch.setattr("time.perf_counter_ns", lambda: 0)  # the abort's 'rig alive' check
    loop, rig = _aborting(tmp_path, [])
    assert len(_active(rig)) == round(loop.cfg.safety.hold_s * loop.cfg.test.rate_hz)
    assert not [e for e in loop._events if e["kind"] == "hold_cut"]
    loop.run.close()
    loop.bus.shutdown()


@pytest.mark.parametrize("sample, reason", [
    ((0.001, 31e3), "force_limit"),          # over max_force_n 30 kN
    ((0.0815, 100.0), "displacement_limit"),  # over max_disp_m 80 mm
    ((math.nan, 100.0), "non_finite"),
    ((0.030, 100.0), "tracking_error"),       # 29 mm away from the position held
])
def test_a_violation_during_the_hold_cuts_to_valve_null_at_once(tmp_path, monkeypatch, sample, reason):
    monkeypatch.setattr("time.perf_counter_ns", lambda: 0)
    loop, rig = _aborting(tmp_path, [(0.001, 100.0)] * 3 + [sample], reason="interrupted")
    # 4 active commands were answered; the 4th answer violates; no 5th active command goes out
    assert len(_active(rig)) == 4
    assert all(not active for _, active in rig.sent[4:]) and len(rig.sent) > 4  # then the release, null
    cut = [e for e in loop._events if e["kind"] == "hold_cut"]
    assert [e["reason"] for e in cut] == [reason]
    loop.run.close()
    loop.bus.shutdown()


def test_a_rig_fault_during_the_hold_cuts_at_once(tmp_path, monkeypatch):
    monkeypatch.setattr("time.perf_counter_ns", lambda: 0)
    loop = _loop(tmp_path / "run")
    loop.lockstep = True
    rig = FakeRig(loop, [])

    def faulting(valve_v, active, echo_timeout_s=None):
        rig(valve_v, active, echo_timeout_s)
        if len(rig.sent) == 2:
            loop.rig_state, loop.rig_first_fault = RIG_FAULT, 3

    loop._cycle_io = faulting
    loop._send = lambda name, values: None
    loop.fb_disp_m, loop.fb_force_n, loop.fb_ns, loop.fb_new = 0.001, 100.0, 0, True
    loop._abort(sf.Verdict(sf.STOP, "force_limit", "test"))
    assert len(_active(rig)) == 2
    assert [e["reason"] for e in loop._events if e["kind"] == "hold_cut"] == ["rig_fault"]
    loop.run.close()
    loop.bus.shutdown()
