"""The safety monitor's detectors (controller.runtime.safety.SafetyMonitor), each at its limit.

Every limit is checked on both sides of its boundary, with the comparison the configuration documents
(controller/config/testdef.py, SafetySection): "this many consecutive cycles -> stop" is ``>=``, "older
than" / "error rate that stops" / "|x| limit" are strict ``>``. The verdict's reason is what the run's
metrics.json and the abort classifier key on; its detail is what the operator reads (expected vs got,
and the cycle).
"""
from __future__ import annotations

import math

import pytest

from controller.config.testdef import SafetySection
from controller.runtime.safety import INDICATE, STOP, SafetyMonitor

DT_S = 1e-3


def nominal(**over):
    """The keyword arguments of one healthy cycle, with ``over`` replacing some."""
    kw = dict(cycle=7, feedback_new=True, feedback_age_s=0.001, measured_m=0.003, force_n=100.0,
              target_m=0.003, command_m=0.003, valve_v=0.5, late=False, tracking=True, rig_fault=None)
    kw.update(over)
    return kw


def monitor(**cfg):
    return SafetyMonitor(SafetySection(**cfg), DT_S)


def test_a_healthy_cycle_has_no_verdict_and_counts_nothing():
    m = monitor()
    for c in range(100):
        assert m.check(**nominal(cycle=c)) is None
    assert m.indications == {}
    assert m.e2e_error_rate == 0.0


def test_a_rig_fault_stops_before_anything_else():
    m = monitor()
    v = m.check(**nominal(rig_fault="STROKE_LIMIT", measured_m=math.nan, late=True, cycle=12))
    assert (v.level, v.reason) == (STOP, "rig_fault")
    assert v.detail == "rig reports FAULT (STROKE_LIMIT) at cycle 12"


def test_feedback_missing_for_the_configured_cycles_stops_and_fewer_are_ridden_through():
    m = monitor(feedback_timeout_cycles=4)
    for c in range(3):
        assert m.check(**nominal(cycle=c, feedback_new=False)) is None
    assert m.check(**nominal(cycle=3, feedback_new=True)) is None      # a new frame resets the count
    for c in range(4, 7):
        assert m.check(**nominal(cycle=c, feedback_new=False)) is None
    v = m.check(**nominal(cycle=7, feedback_new=False))
    assert (v.level, v.reason) == (STOP, "feedback_timeout")
    assert v.detail == "no new feedback for 4 cycles, limit 4 (cycle 7)"


def test_feedback_older_than_the_wall_time_limit_stops():
    m = monitor(feedback_timeout_s=0.1)
    assert m.check(**nominal(feedback_age_s=0.1)) is None               # "older than": strict
    v = m.check(**nominal(feedback_age_s=0.15, cycle=9))
    assert (v.level, v.reason) == (STOP, "feedback_timeout")
    assert v.detail == "expected feedback age <= 100 ms, got 150.0 ms (cycle 9)"


@pytest.mark.parametrize("field, name", [("measured_m", "measured displacement"), ("force_n", "measured force"),
                                         ("target_m", "target"), ("command_m", "command"),
                                         ("valve_v", "valve voltage")])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_stops_and_is_named(field, name, value):
    v = monitor().check(**nominal(**{field: value}, cycle=5))
    assert (v.level, v.reason) == (STOP, "non_finite")
    assert v.detail == f"{name} is {value} at cycle 5"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_displacement_beyond_its_limit_stops_either_way(sign):
    m = monitor(max_disp_m=0.08, max_tracking_error_m=1.0, tracking_warn_m=0.5)
    assert m.check(**nominal(measured_m=sign * 0.08, target_m=sign * 0.08)) is None
    v = m.check(**nominal(measured_m=sign * 0.0801, target_m=sign * 0.08, cycle=3))
    assert (v.level, v.reason) == (STOP, "displacement_limit")
    assert v.detail == f"expected |disp_m| <= 0.08, got {sign * 0.0801:.6g} (cycle 3)"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_force_beyond_its_limit_stops_either_way(sign):
    m = monitor(max_force_n=30e3)
    assert m.check(**nominal(force_n=sign * 30e3)) is None
    v = m.check(**nominal(force_n=sign * 30001.0, cycle=4))
    assert (v.level, v.reason) == (STOP, "force_limit")
    assert v.detail == f"expected |force_n| <= 30000, got {sign * 30001.0:.6g} (cycle 4)"


def test_the_error_rate_window_slides():
    m = monitor(e2e_window_frames=10)
    for _ in range(10):
        m.note_frame(True)
    assert m.e2e_error_rate == 1.0
    for k in range(1, 11):
        m.note_frame(False)
        assert m.e2e_error_rate == pytest.approx((10 - k) / 10, abs=1e-15)   # the oldest bad frame leaves
    assert m.e2e_error_rate == 0.0


def test_the_error_rate_counts_the_frames_seen_until_the_window_is_full():
    m = monitor(e2e_window_frames=10)
    m.note_frame(True)
    m.note_frame(False)
    m.note_frame(False)
    m.note_frame(False)
    assert m.e2e_error_rate == 0.25


def test_an_error_rate_above_the_stop_rate_stops_once_enough_frames_were_seen():
    m = monitor(e2e_window_frames=200, e2e_stop_rate=0.10)
    for _ in range(49):
        m.note_frame(True)
    v = m.check(**nominal())                     # 49 frames: too few to judge a rate, but warned
    assert (v.level, v.reason) == (INDICATE, "e2e_warn")
    m.note_frame(True)
    v = m.check(**nominal(cycle=50))
    assert (v.level, v.reason) == (STOP, "e2e_error_rate")
    assert v.detail == "expected feedback error rate <= 10.0%, got 100.0% over the last 50 frames (cycle 50)"


def test_a_window_shorter_than_50_frames_is_judged_when_full():
    m = monitor(e2e_window_frames=10, e2e_stop_rate=0.10, e2e_warn_rate=0.05)
    for _ in range(9):
        m.note_frame(True)
    assert m.check(**nominal()).reason == "e2e_warn"
    m.note_frame(False)
    assert m.check(**nominal()).reason == "e2e_error_rate"


def test_an_error_rate_at_the_stop_rate_is_only_indicated():
    m = monitor(e2e_window_frames=100, e2e_stop_rate=0.10, e2e_warn_rate=0.005)
    for k in range(100):
        m.note_frame(k % 10 == 0)                 # exactly 10 %
    assert m.e2e_error_rate == pytest.approx(0.10, abs=1e-15)
    v = m.check(**nominal())
    assert (v.level, v.reason) == (INDICATE, "e2e_warn")
    assert v.detail == "feedback error rate 10.0% at cycle 7"


def test_an_error_rate_at_the_warn_rate_is_not_indicated():
    m = monitor(e2e_window_frames=200, e2e_warn_rate=0.005)
    for k in range(200):
        m.note_frame(k == 199)                    # 1 of 200 = 0.5 %
    assert m.check(**nominal()) is None
    m.note_frame(True)                           # 2 of 200 (a good frame left)
    assert m.check(**nominal()).reason == "e2e_warn"


def test_a_streak_of_late_cycles_stops_and_shorter_ones_are_indicated():
    m = monitor(overrun_streak=20)
    for c in range(19):
        v = m.check(**nominal(cycle=c, late=True))
        assert (v.level, v.reason, v.detail) == (INDICATE, "late_cycle", f"late cycle {c}")
    assert m.check(**nominal(cycle=19, late=False)) is None            # an on-time cycle ends the streak
    for c in range(20, 39):
        assert m.check(**nominal(cycle=c, late=True)).level == INDICATE
    v = m.check(**nominal(cycle=39, late=True))
    assert (v.level, v.reason) == (STOP, "overrun_streak")
    assert v.detail == "20 consecutive late cycles, limit 20 (cycle 39)"
    assert m.indications == {"late_cycle": 38}


def test_tracking_error_beyond_the_limit_stops_and_beyond_the_warn_level_is_indicated():
    m = monitor(max_tracking_error_m=0.01, tracking_warn_m=0.002)
    assert m.check(**nominal(target_m=0.002, measured_m=0.0)) is None
    assert m.check(**nominal(target_m=-0.005, measured_m=-0.004)) is None    # the difference, not the sum
    v = m.check(**nominal(target_m=0.01, measured_m=0.0, cycle=8))
    assert (v.level, v.reason) == (INDICATE, "tracking_warn")
    assert v.detail == "tracking error 10.00 mm at cycle 8"
    v = m.check(**nominal(target_m=0.0, measured_m=0.0105, cycle=9))
    assert (v.level, v.reason) == (STOP, "tracking_error")
    assert v.detail == "expected |target - measured| <= 0.01 m, got 0.0105 (cycle 9)"
    assert m.indications == {"tracking_warn": 1}


def test_tracking_error_is_not_judged_while_not_tracking():
    m = monitor(max_tracking_error_m=0.01, tracking_warn_m=0.002)
    assert m.check(**nominal(target_m=0.05, measured_m=0.0, tracking=False)) is None


def test_indications_are_counted_per_reason():
    m = monitor(e2e_window_frames=10, e2e_stop_rate=0.5, e2e_warn_rate=0.05)
    m.check(**nominal(late=True))
    m.check(**nominal(late=True))
    m.check(**nominal(target_m=0.005, measured_m=0.0))
    m.note_frame(True)
    m.check(**nominal(late=True))                 # the error rate outranks the late cycle
    assert m.indications == {"late_cycle": 2, "tracking_warn": 1, "e2e_warn": 1}


def test_a_stop_outranks_an_indication_of_the_same_cycle():
    m = monitor()
    v = m.check(**nominal(late=True, target_m=0.005, measured_m=0.0, force_n=4e4))
    assert v.reason == "force_limit"
    assert m.indications == {}
