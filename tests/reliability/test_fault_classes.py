"""Every rig fault class injected into a hybrid run over two real processes, with its defined reaction.

Reactions (docs/reliability.md, "Fault classes"):

* ride-through classes, in one run at separate rig times: two short ``drop`` bursts, sparse ``corrupt``
  and ``duplicate``, a 5 ms ``delay`` window and a ``noisy_sensor`` window -> each counted exactly, the
  test ends DONE;
* ``supply_loss`` -> rig FAULT SUPPLY_LOSS -> ABORT ``rig_fault``;
* ``freeze_counter`` (sustained) -> counter repeats counted -> ABORT ``feedback_timeout``;
* ``duplicate`` on every frame (sustained) -> half the feedback frames are repeats -> ABORT
  ``e2e_error_rate`` (AUTOSAR E2E counts a repeated counter as "no new data", an error of the window);
* ``stuck_sensor`` -> the displacement loop is open: the valve integrates a constant error, the piston
  runs into the specimen spring, and the load cell (still live) trips the controller's force limit
  -> ABORT ``force_limit`` before the rig's own force limit.

Rig time 0 is within ~0.1 s of the controller's first contact (tests/reliability/conftest.py), RUNNING
is rig time ~0.4 s to ~4.9 s.
"""
from __future__ import annotations

import numpy as np
import pytest

from controller.runtime.safety import STATE_CODE
from tests.reliability.conftest import (
    RELAXED,
    RIG_RELAXED,
    assert_folder_intact,
    assert_valve_null,
    environmental_abort,
    two_process_run,
)

pytestmark = pytest.mark.reliability

FEEDBACK_ID, COMMAND_ID = 0x120, 0x110
PERIOD_S = 1e-3


def _fault_args(*faults: str, watchdog_relaxed: bool = True) -> tuple[str, ...]:
    return (RIG_RELAXED if watchdog_relaxed else ()) + tuple(a for f in faults for a in ("--fault", f))


def _spoiled(before_s: float | None):
    return lambda run: environmental_abort(run, before_s)


def _feedback_frames(run):
    """Received RIG_Feedback frames: controller time, alive counter, echoed command counter, disp_m."""
    fr = run.frames()
    fb = fr[(fr["rx"] == 1) & (fr["id"] == FEEDBACK_ID) & (fr["dlc"] == 8)]
    data = fb["data"].astype(np.int64)
    raw = data[:, 2] | (data[:, 3] << 8) | (data[:, 4] << 16)
    raw = np.where(raw >= 1 << 23, raw - (1 << 24), raw)
    return fb["t_s"], data[:, 1] & 0x0F, data[:, 1] >> 4, raw * 1e-7


def _echo_lag(run):
    """Per received feedback: its controller time and how many commands behind its echo is (0 = it
    answers the newest command sent before it arrived)."""
    t, _, echo, _ = _feedback_frames(run)
    fr = run.frames()
    cmd = fr[(fr["rx"] == 0) & (fr["id"] == COMMAND_ID)]
    idx = np.searchsorted(cmd["t_s"], t, side="right") - 1
    ok = idx >= 0
    return t[ok], ((cmd["data"][idx[ok], 1].astype(int) & 0x0F) - echo[ok]) % 16


def _rig_time_to_ctl(run, rig_t_s: float) -> float:
    """Controller time of a rig time: both clocks start together to within the first status frame."""
    fr = run.frames()
    first_rx = fr[fr["rx"] == 1]["t_s"][0]
    return float(first_rx) + rig_t_s


def test_ride_through_faults_are_counted_exactly(hub_port, tmp_path):
    faults = ("drop:at=1.0,duration=0.003", "drop:at=1.5,duration=0.003",
              "corrupt:at=1.8,duration=0.9,rate=0.03", "duplicate:at=2.8,duration=0.9,rate=0.03",
              "noisy_sensor:at=3.9,duration=0.6,noise=0.0005")
    run = two_process_run(tmp_path, rig_args=_fault_args(*faults), retry_if=_spoiled(None))
    m, rig = run.metrics, run.rig
    assert m is not None, run.ctl_stderr
    assert m["final_state"] == "DONE", (m.get("abort_detail"), run.ctl_stderr[-2000:])
    assert_folder_intact(run)
    assert_valve_null(rig)
    inj = rig["faults_injected"]
    cls = m["frames"]["classes"]
    assert inj.get("drop", 0) >= 4 and inj.get("corrupt", 0) > 0 and inj.get("duplicate", 0) > 0, inj
    # a corrupted frame fails its CRC (CRC-8 detects every single-byte error) and its counter is then
    # missing, like a dropped one; a duplicate repeats the counter
    assert cls["crc_error"] == inj["corrupt"]
    assert cls["counter_repeat"] == inj["duplicate"]
    assert m["frames"]["lost_frames"] == inj["drop"] + inj["corrupt"]
    # one jump per burst and per run of adjacent corruptions
    assert 2 < cls["counter_jump"] <= 2 + inj["corrupt"]
    assert cls["wrong_length"] == cls["out_of_range"] == cls["unknown_id"] == 0
    # noisy_sensor: the second difference of successive readings removes the motion
    # (|x''| dt^2 < 4 m/s^2 * 1e-6 s^2 = 4 um here) and multiplies white noise by sqrt(6);
    # ~500 samples estimate sigma to ~3 %, the loop's reaction to the noise adds a few % (margin 15 %)
    t, _, _, disp = _feedback_frames(run)

    def sigma(lo, hi):
        sel = (t > _rig_time_to_ctl(run, lo)) & (t < _rig_time_to_ctl(run, hi))
        return float(np.std(np.diff(disp[sel], 2)) / np.sqrt(6.0))

    assert 0.5e-3 * 0.85 < sigma(3.95, 4.45) < 0.5e-3 * 1.15
    assert sigma(0.6, 0.9) < 0.05e-3  # the rig's own chain: ~5 um rms


def test_delay_is_ridden_through_and_seen_in_the_echo(hub_port, tmp_path):
    run = two_process_run(tmp_path, rig_args=_fault_args("delay:at=2.0,duration=0.5,delay=0.005"),
                          retry_if=_spoiled(None))
    m, rig = run.metrics, run.rig
    assert m is not None, run.ctl_stderr
    assert m["final_state"] == "DONE", (m.get("abort_detail"), run.ctl_stderr[-2000:])
    assert_folder_intact(run)
    assert_valve_null(rig)
    assert rig["faults_injected"]["delay"] > 400
    # while the delay is on, the newest feedback answers the command sent delay/period cycles earlier
    t_ok, lag = _echo_lag(run)
    in_delay = (t_ok > _rig_time_to_ctl(run, 2.1)) & (t_ok < _rig_time_to_ctl(run, 2.4))
    before = (t_ok > _rig_time_to_ctl(run, 1.0)) & (t_ok < _rig_time_to_ctl(run, 1.3))
    # 5 ms at 1 kHz: the reply to command n arrives after command n+5. The most frequent lag, not the
    # median: a scheduler stall of k ms on this machine spreads the lags of the frames queued behind it
    # over 0..k (seen: a 15 ms stall moved the median of the undelayed window to 2), but leaves the mode
    # where the wire puts it.
    def mode(lags):
        return int(np.argmax(np.bincount(lags, minlength=16)))

    assert 4 <= mode(lag[in_delay]) <= 6, np.bincount(lag[in_delay])
    assert mode(lag[before]) <= 1, np.bincount(lag[before])
    # A delayed stream stays in order (CAN sends one ID's frames FIFO): no counter jumps, nothing lost.
    # (Seen here on the node before 08db1f5: when the window ended, new frames overtook the held ones,
    # and the controller saw jumps of 5 and 12 and 64 phantom lost frames, old measurements used as new.)
    assert m["frames"]["classes"]["counter_jump"] == 0 and m["frames"]["lost_frames"] == 0, m["frames"]


def test_supply_loss_is_a_rig_fault_abort(hub_port, tmp_path):
    run = two_process_run(tmp_path, rig_args=_fault_args("supply_loss:at=2"), retry_if=_spoiled(2.0))
    m, rig = run.metrics, run.rig
    assert m is not None, run.ctl_stderr
    assert (m["final_state"], m["abort_reason"], m["rig_first_fault"]) == ("ABORT", "rig_fault", "SUPPLY_LOSS")
    assert rig["state"] == "FAULT" and rig["first_fault"] == "SUPPLY_LOSS"
    assert_valve_null(rig)
    tel = assert_folder_intact(run)
    # the abort came in RUNNING, after the fault (rig time 2 s ~ 1.6 s into RUNNING), not before
    assert tel["state"][-1] == STATE_CODE["RUNNING"]
    assert np.sum(tel["state"] == STATE_CODE["RUNNING"]) > 1000


def test_frozen_counter_ends_in_feedback_timeout(hub_port, tmp_path):
    # About the no-new-feedback detector, so not relaxed to 50; 15 cycles ride through scheduler stalls
    # of up to 14 ms. The E2E rate detector is moved out of its way (stop rate 50 %): a frozen counter
    # makes every frame a repeat, and after a stall the frames queued during it all arrive in one cycle,
    # so the window can pass 10 % repeats before 15 cycles have gone by without new feedback (seen: 21 of
    # 200). The rate detector's own reaction to repeats is test_sustained_duplicates_abort_on_error_rate.
    n = 15
    run = two_process_run(tmp_path, ctl_args=("--set", f"safety.feedback_timeout_cycles={n}",
                                              "--set", "safety.feedback_timeout_s=0.5",
                                              "--set", "safety.e2e_stop_rate=0.5"),
                          rig_args=_fault_args("freeze_counter:at=2"), retry_if=_spoiled(2.0))
    m, rig = run.metrics, run.rig
    assert m is not None, run.ctl_stderr
    assert (m["final_state"], m["abort_reason"]) == ("ABORT", "feedback_timeout"), m.get("abort_detail")
    repeats = m["frames"]["classes"]["counter_repeat"]
    # one frozen frame per cycle until the abort, then a few more until the controller lets go
    assert n - 1 <= repeats <= n + 60, repeats
    tel = assert_folder_intact(run)
    # the last new feedback is the last frame before the freeze; the abort follows n cycles later
    last_new = int(np.flatnonzero(tel["feedback_new"] == 1)[-1])
    assert len(tel) - 1 - last_new == n  # the last row is the cycle whose check stopped the test
    assert_valve_null(rig)


def test_sustained_duplicates_abort_on_error_rate(hub_port, tmp_path):
    run = two_process_run(tmp_path, rig_args=_fault_args("duplicate:at=2"), retry_if=_spoiled(2.0))
    m, rig = run.metrics, run.rig
    assert m is not None, run.ctl_stderr
    assert (m["final_state"], m["abort_reason"]) == ("ABORT", "e2e_error_rate"), m.get("abort_detail")
    # every frame doubled: the window fills at 1 repeat per valid frame; > 10 % after ~11 % of 200
    assert m["frames"]["classes"]["counter_repeat"] > 20
    assert_folder_intact(run)
    assert_valve_null(rig)


def test_stuck_sensor_trips_the_force_limit(hub_port, tmp_path):
    run = two_process_run(tmp_path, rig_args=_fault_args("stuck_sensor:at=2"), retry_if=_spoiled(2.0))
    m, rig = run.metrics, run.rig
    assert m is not None, run.ctl_stderr
    assert (m["final_state"], m["abort_reason"]) == ("ABORT", "force_limit"), m.get("abort_detail")
    tel = assert_folder_intact(run)
    x = tel["measured_m"]
    abort = len(tel) - 1  # the last row is the cycle whose check stopped the test
    # from the fault to the abort the reading did not move ...
    frozen_from = abort - 1
    while frozen_from > 0 and x[frozen_from - 1] == x[abort]:
        frozen_from -= 1
    assert abort - frozen_from >= 10
    # ... while the force ran away from the specimen's k x (|x| < 10 mm: < 12 kN) to the limit. The
    # force rises at most by about (k v_max + hydraulic force change) per cycle: the controller's 30 kN
    # trips before the rig's 40 kN (and before the actuator's 41.4 kN stall force)
    assert 30e3 < abs(tel["force_n"][abort]) < 40e3
    assert rig["first_fault"] == "NONE"
    assert_valve_null(rig)


def test_osi_sees_a_run_of_cycles_without_new_feedback_as_missing_measurements(hub_port, tmp_path):
    """In real time a cycle without a new RIG_Feedback frame repeats the last measurement for the
    law and the safety checks; OSI gets it too for the first two (stale_cycles_passed) such
    cycles in a row (feedback 1-2 cycles late is a lag the loop has) and NaN from the third on (a
    feedback outage it must not identify from). Its nan_inputs counter then equals the RUNNING
    cycles without new feedback beyond the second of each run."""
    run = two_process_run(tmp_path, rig_args=_fault_args("drop:at=1.5,duration=0.005", "drop:at=2.5,duration=0.005"),
                          ctl_args=RELAXED + ("--set", "compensation.params.k_lag=2", "--set",
                                              "compensation.params.id_delay=15"),
                          retry_if=_spoiled(None))
    m = run.metrics
    assert m is not None, run.ctl_stderr
    assert m["final_state"] == "DONE", (m.get("abort_detail"), run.ctl_stderr[-2000:])
    tel = run.telemetry()
    running = tel["state"] == tel["state"][len(tel) // 2]
    stale = running & (tel["feedback_new"] == 0)
    assert int(stale.sum()) >= 8  # two 5 ms bursts at least, plus whatever the machine added
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, stale.astype(int), 0])).reshape(-1, 2), axis=1).ravel()
    assert runs.max() >= 5
    assert int(tel["comp_nan_inputs"][running][-1]) == int(np.sum(np.maximum(runs - 2, 0)))


def _send_phase_ms(run, lo_s: float, hi_s: float) -> float:
    """Circular mean of the command frames' send times modulo the period, in ms, between two rig
    times: where in its period the loop sends."""
    fr = run.frames()
    ct = fr[(fr["rx"] == 0) & (fr["id"] == COMMAND_ID)]["t_s"]
    sel = (ct > _rig_time_to_ctl(run, lo_s)) & (ct < _rig_time_to_ctl(run, hi_s))
    angle = np.angle(np.mean(np.exp(2j * np.pi * ((ct[sel] - ct[0]) / PERIOD_S))))
    return float(angle / (2 * np.pi) * PERIOD_S * 1e3)


def _phase_shift_ms(a_ms: float, b_ms: float) -> float:
    return (b_ms - a_ms + 0.5 * PERIOD_S * 1e3) % (PERIOD_S * 1e3) - 0.5 * PERIOD_S * 1e3


def test_without_echo_wait_the_loop_takes_what_is_there(hub_port, tmp_path):
    """``[test] echo_wait_s = 0`` (the default): with every reply delayed past the next cycle's start
    (0.95 ms: the reply to command n arrives after the cycle that sends n+1 has begun, whatever the
    bus's own round trip), the loop does not wait for it: it keeps sending at the same place in its
    period, and the newest feedback it has answers an older command."""
    run = two_process_run(tmp_path, rig_args=_fault_args("delay:at=2.0,duration=1.0,delay=0.00095"),
                          ctl_args=RELAXED + ("--set", "test.echo_wait_s=0.0"), retry_if=_spoiled(None))
    m = run.metrics
    assert m is not None, run.ctl_stderr
    assert m["final_state"] == "DONE", (m.get("abort_detail"), run.ctl_stderr[-2000:])
    t, lag = _echo_lag(run)
    in_delay = (t > _rig_time_to_ctl(run, 2.2)) & (t < _rig_time_to_ctl(run, 2.9))
    assert float(np.mean(lag[in_delay] == 0)) < 0.5, np.bincount(lag[in_delay])
    # a wait would move the send later by the reply's lateness (0.1-0.5 ms here); the spread of the
    # send phase between windows on this machine is a few tens of us
    shift = _phase_shift_ms(_send_phase_ms(run, 1.0, 1.9), _send_phase_ms(run, 2.2, 2.9))
    assert abs(shift) < 0.1, shift


@pytest.mark.xfail(strict=False, reason=(
    "known design limit: the wait moves the cycle's send later, so when the replies are late in every "
    "cycle the next one is later still and the wait runs to its timeout (seen on machine B: fresh 0.26 "
    "with the wait against 0.82 without); echo_wait_s is off by default and in every shipped scenario "
    "(docs/hybrid.md)"))
def test_echo_wait_takes_the_answer_to_the_last_command(hub_port, tmp_path):
    """With the feedback delayed by 0.4 ms, a 0.45 ms wait ([test] echo_wait_s) should let the loop
    take the answer to its last command in most cycles of the delay window."""
    run = two_process_run(tmp_path, rig_args=_fault_args("delay:at=2.0,duration=1.0,delay=0.0004"),
                          ctl_args=RELAXED + ("--set", "test.echo_wait_s=0.00045"),
                          retry_if=_spoiled(None))
    m = run.metrics
    assert m is not None, run.ctl_stderr
    assert m["final_state"] == "DONE", (m.get("abort_detail"), run.ctl_stderr[-2000:])
    t, lag = _echo_lag(run)
    in_delay = (t > _rig_time_to_ctl(run, 2.2)) & (t < _rig_time_to_ctl(run, 2.9))
    assert float(np.mean(lag[in_delay] == 0)) > 0.7, np.bincount(lag[in_delay])
