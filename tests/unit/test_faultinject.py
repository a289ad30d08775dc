"""Controller-side fault injection: parsing (errors name the key and what is allowed) and the injector."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.runtime.faultinject import CycleInjector, fault_from_mapping, faults_from_tables, parse_cycle_fault
from rths_common.errors import ConfigError

DT = 1e-3


def test_parse_each_kind_with_defaults_and_units():
    s = parse_cycle_fault("stall:at_s=2.5,duration_s=0.02")
    assert (s.kind, s.at_s, s.duration_s) == ("stall", 2.5, 0.02)
    lf = parse_cycle_fault("late_feedback")
    assert (lf.fraction, lf.max_cycles, lf.seed, lf.at_s, lf.duration_s) == (0.3, 2, None, 0.0, math.inf)
    j = parse_cycle_fault("jitter:max_s=0.0008,fraction=0.2,seed=4")
    assert (j.max_s, j.fraction, j.seed) == (0.0008, 0.2, 4)


@pytest.mark.parametrize("text, key, words", [
    ("stal:at_s=1", "fault", ["unknown fault kind 'stal'", "stall, late_feedback, jitter"]),
    ("stall:at=1,duration_s=0.01", "faults.stall.at", ["unknown key 'at'", "at_s, duration_s"]),
    ("stall:at_s=1", "faults.stall.duration_s", ["needs duration_s"]),
    ("stall:at_s=1,duration_s=abc", "faults.stall.duration_s", ["expected a number", "'abc'"]),
    ("stall:at_s=1,duration_s=0", "faults.stall.duration_s", ["in (0, 10] s", "0.0"]),
    ("stall:at_s=-1,duration_s=0.01", "faults.stall.at_s", [">= 0 s"]),
    ("late_feedback:fraction=1.5", "faults.late_feedback.fraction", ["in (0, 1]", "1.5"]),
    ("late_feedback:max_cycles=2.5", "faults.late_feedback.max_cycles", ["expected an integer"]),
    ("late_feedback:max_cycles=0", "faults.late_feedback.max_cycles", ["1..50"]),
    ("jitter:fraction=0.1", "faults.jitter.max_s", ["needs max_s"]),
    ("jitter:max_s=0.001,seed=-2", "faults.jitter.seed", [">= 0"]),
    ("stall:at_s=1,duration_s", "faults.stall", ["expected key=value"]),
    ("throttle:period_s=0.1", "faults.throttle.stall_s", ["needs stall_s"]),
    ("throttle:stall_s=0.1", "faults.throttle.stall_s", ["in (0, period_s = 0.1) s"]),
    ("throttle:stall_s=0.01,period_s=0", "faults.throttle.period_s", ["in (0, 10] s"]),
])
def test_bad_faults_are_refused_naming_the_key(text, key, words):
    with pytest.raises(ConfigError) as err:
        parse_cycle_fault(text)
    assert err.value.key == key
    for w in words:
        assert w in str(err.value)


def test_tables_round_trip_and_refuse_non_tables():
    faults = [parse_cycle_fault(t) for t in ("stall:at_s=2,duration_s=0.05", "late_feedback:fraction=0.1",
                                             "jitter:max_s=0.002,duration_s=3")]
    again = faults_from_tables([f.as_table() for f in faults])
    assert again == tuple(faults)
    assert "duration_s" not in faults[1].as_table()  # to the end: not written (TOML has no inf)
    with pytest.raises(ConfigError, match="expected a table"):
        faults_from_tables(["stall"])
    with pytest.raises(ConfigError, match="unknown fault kind None"):
        fault_from_mapping({"at_s": 1.0})


def test_stall_delays_the_cycle_at_its_test_time_only():
    inj = CycleInjector([parse_cycle_fault("stall:at_s=0.0125,duration_s=0.02"),
                         parse_cycle_fault("stall:at_s=0.5,duration_s=0.005")], DT)
    delays = np.array([inj.delay_s(j) for j in range(1000)])
    assert np.flatnonzero(delays).tolist() == [13, 500]  # the first cycle at or after at_s
    assert delays[13] == 0.02 and delays[500] == 0.005


def test_throttle_stalls_every_period_from_at_s_inside_its_window():
    f = parse_cycle_fault("throttle:stall_s=0.008,period_s=0.1,at_s=0.25,duration_s=0.5")
    assert (f.stall_s, f.period_s) == (0.008, 0.1) and faults_from_tables([f.as_table()]) == (f,)
    inj = CycleInjector([f], DT)
    delays = np.array([inj.delay_s(j) for j in range(2000)])
    assert np.flatnonzero(delays).tolist() == [250, 350, 450, 550, 650]  # t in [0.25, 0.75) s
    assert set(delays[delays > 0]) == {0.008}
    assert "every 100 ms" in f.describe()


def _stale_runs(fresh: np.ndarray) -> list[int]:
    runs, n = [], 0
    for f in fresh:
        if f:
            if n:
                runs.append(n)
            n = 0
        else:
            n += 1
    return runs


def test_late_feedback_holds_samples_back_in_order_by_at_most_max_cycles():
    inj = CycleInjector([parse_cycle_fault("late_feedback:fraction=0.3,max_cycles=2,seed=1")], DT)
    got, fresh = [], []
    for j in range(20000):
        disp, force, new, age = inj.feedback(j, float(j), -float(j), True)
        got.append(disp)
        fresh.append(new)
        assert force == -disp and age == j - disp  # the sample of cycle disp, received then
        assert 0 <= age <= 2
    got = np.array(got)
    assert np.all(np.diff(got) >= 0)  # never an older sample after a newer one
    stale = 1.0 - np.mean(fresh)
    # 30 % of the samples late by 1-2 cycles; a late one also holds back the next (FIFO), so the
    # cycles without a new sample are about the late fraction (here 0.29-0.32)
    assert 0.27 < stale < 0.33, stale
    assert max(_stale_runs(np.array(fresh))) == 2
    assert inj.stale_cycles == int(round(stale * 20000))


def test_late_feedback_first_sample_is_never_held_and_seed_repeats():
    a = CycleInjector([parse_cycle_fault("late_feedback:fraction=1.0,max_cycles=3")], DT, seed=7)
    b = CycleInjector([parse_cycle_fault("late_feedback:fraction=1.0,max_cycles=3")], DT, seed=7)
    c = CycleInjector([parse_cycle_fault("late_feedback:fraction=1.0,max_cycles=3,seed=8")], DT, seed=7)
    ra = [a.feedback(j, float(j), 0.0, True) for j in range(300)]
    rb = [b.feedback(j, float(j), 0.0, True) for j in range(300)]
    rc = [c.feedback(j, float(j), 0.0, True) for j in range(300)]
    assert ra[0] == (0.0, 0.0, True, 0)
    assert ra == rb and ra != rc
    assert all(math.isfinite(r[0]) for r in ra)


def test_late_feedback_acts_only_inside_its_window_and_on_received_samples():
    inj = CycleInjector([parse_cycle_fault("late_feedback:fraction=1.0,max_cycles=1,at_s=0.1,duration_s=0.1")],
                        DT)
    out = [inj.feedback(j, float(j), 0.0, True) for j in range(400)]
    disp = np.array([o[0] for o in out])
    fresh = np.array([o[2] for o in out])
    # every sample one cycle late inside [0.1, 0.2) s: one cycle without a new sample, then a
    # steady one-cycle lag; at 0.2 s the late sample and the on-time one arrive together
    assert fresh[:100].all() and not fresh[100] and fresh[101:].all()
    assert np.array_equal(disp[101:200], np.arange(100, 199)) and disp[100] == 99
    assert np.array_equal(disp[200:], np.arange(200, 400))
    # a cycle that received nothing gets nothing new, and that is not counted as injected
    before = inj.stale_cycles
    assert inj.feedback(400, 400.0, 0.0, False)[2] is False
    assert inj.stale_cycles == before


def test_jitter_delays_a_fraction_of_cycles_within_its_bound():
    inj = CycleInjector([parse_cycle_fault("jitter:max_s=0.0008,fraction=0.2,seed=3")], DT)
    d = np.array([inj.delay_s(j) for j in range(20000)])
    assert 0.18 < np.mean(d > 0) < 0.22
    assert d.max() <= 0.0008
