"""The parts of riding through a stall that are pure: MCS across a gap, the stall metrics, the config."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.config.testdef import load_test
from controller.control.law import ControlConfig, DisplacementLaw
from controller.control.mcs import MCS
from controller.reports.ridethrough import describe_stall, stall_metrics
from controller.runtime.telemetry import telemetry_dtype
from rths_common.errors import ConfigError

DT = 1e-3


def _adapted_mcs() -> MCS:
    """An MCS that has tracked a 2 Hz demand through a 10-sample lag (gains and model error non-zero)."""
    mcs = MCS(DT, alpha_per_v2_s=100.0, gain_limit_v_per_v=4.0, leakage_per_s=0.05, normalization_v=1.0)
    r = np.sin(2 * np.pi * 2.0 * np.arange(600) * DT)
    for k in range(600):
        mcs.step(r[k], r[max(0, k - 10)])
    assert abs(mcs.K) > 1e-3 and abs(mcs.error_v) > 1e-3
    return mcs


def test_mcs_restarts_its_model_from_the_first_measurement_after_a_gap_and_keeps_its_gains():
    jumped = 0.8  # the measurement after the gap: the plant ran on while the model did not
    base = _adapted_mcs()
    without = _adapted_mcs()
    ki, kri = base._ki, base._kri
    base.interrupted()
    base.step(0.5, jumped)
    without.step(0.5, jumped)
    assert base.error_v == 0.0                       # the model starts where the plant is
    assert abs(without.error_v) > 0.1                # otherwise the gap is an output error of 0.3 V
    rho = math.exp(-0.05 * DT)
    assert base._ki == pytest.approx(rho * ki) and base._kri == pytest.approx(rho * kri)  # gains kept
    assert base.K == pytest.approx(rho * ki)         # no proportional kick (β y_e x = 0)


def test_law_forwards_the_gap_to_mcs_only():
    law = DisplacementLaw(ControlConfig(law="mcs_pid"), DT)
    law.step(0.001, 0.0)
    assert law.mcs._primed
    law.interrupted()
    assert not law.mcs._primed
    DisplacementLaw(ControlConfig(law="pid"), DT).interrupted()  # nothing to restart: no error


def _telemetry(err_m: np.ndarray, fresh: np.ndarray | None = None) -> np.ndarray:
    n = err_m.size
    tel = np.zeros(n, dtype=telemetry_dtype([]))
    tel["cycle"] = np.arange(n) + 100          # 100 ramp-in cycles before RUNNING
    tel["state"] = 3
    tel["target_m"] = 0.0
    tel["measured_m"] = -err_m
    tel["feedback_new"] = 1 if fresh is None else fresh
    return tel


def test_stall_metrics_peak_recovery_and_floors():
    rng = np.random.default_rng(0)
    n = 3000
    err = 1e-5 * rng.standard_normal(n)
    j = 1500                                     # resumed at RUNNING cycle 1500
    decay = 1e-3 * np.exp(-np.arange(200) / 10.0) * np.cos(np.arange(200))
    err[j:j + 200] += decay
    tel = _telemetry(err)
    ev = [{"kind": "stall", "cycle": 100 + j, "running_cycle": j, "missed_cycles": 20, "lateness_s": 0.02,
           "injected": True}, {"kind": "stall", "cycle": 50, "running_cycle": None, "missed_cycles": 3}]
    floors = np.zeros((n + 1, 3))
    floors[j + 1:j + 50, 2] = 2e-4               # floor 3 disturbed after the stall
    sub = {"floors_m": floors, "reference_floors_m": np.zeros_like(floors), "n_sub": np.array(1)}
    out = stall_metrics(tel, ev, DT, substructure=sub, injection={"faults": []})
    assert out["stalls_recorded"] == 2 and out["missed_cycles"] == 23 and out["stalls_outside_running"] == 1
    (s,) = out["stalls"]
    assert s["peak_error_m"] == pytest.approx(np.max(np.abs(err[j:j + 1000])))
    assert s["peak_error_before_m"] == pytest.approx(np.max(np.abs(err[j - 500:j])))
    # recovery: from where |e| stays within the threshold for 50 ms
    thr = s["recovery_threshold_m"]
    k = int(round(s["recovery_s"] / DT))
    assert np.all(np.abs(err[j + k:j + k + 50]) <= thr) and np.any(np.abs(err[j + k - 1]) > thr)
    assert 0.02 < s["recovery_s"] < 0.1
    assert s["floor_peak_error_m"] == [0.0, 0.0, 2e-4] and s["floor_peak_error_before_m"] == [0.0, 0.0, 0.0]
    assert "20.0 ms" in describe_stall(s) and "3: 0.200 mm" in describe_stall(s)


def test_stall_that_never_recovers_says_so():
    err = np.concatenate([1e-5 * np.ones(1000), 1e-3 * np.ones(1000)])
    tel = _telemetry(err, fresh=np.r_[np.ones(1500), np.zeros(500)])
    out = stall_metrics(tel, [{"kind": "stall", "cycle": 1100, "running_cycle": 1000, "missed_cycles": 5,
                               "lateness_s": 0.005}], DT)
    (s,) = out["stalls"]
    assert s["recovery_s"] is None and "not back" in describe_stall(s)
    assert out["no_new_feedback_fraction"] == 0.25


def test_faults_come_from_the_file_and_the_command_line_and_are_validated(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('[test]\nkind = "tracking"\n[target]\nkind = "sine"\namplitude_m = 0.001\n'
                    'frequency_hz = 1.0\nduration_s = 1.0\n'
                    '[[faults]]\nkind = "stall"\nat_s = 0.5\nduration_s = 0.01\n')
    cfg = load_test(path, faults=["late_feedback:fraction=0.2"])
    assert [f["kind"] for f in cfg.faults] == ["stall", "late_feedback"]
    assert cfg.faults[1] == {"kind": "late_feedback", "fraction": 0.2, "max_cycles": 2, "at_s": 0.0}
    path.write_text(path.read_text().replace("duration_s = 0.01", "duration = 0.01"))
    with pytest.raises(ConfigError) as err:
        load_test(path)
    assert err.value.key == "faults.stall.duration" and str(path) in str(err.value)
    with pytest.raises(ConfigError, match="unknown fault kind 'freeze'"):
        load_test(path, faults=["freeze:at_s=1"])


def test_many_stalls_list_the_injected_and_the_worst_and_keep_the_totals():
    """A loaded machine stalls hundreds of times a run; metrics.json must stay small (it also goes to
    a pipe with `rths run --json`) but keep every injected stall and the worst ones."""
    from controller.reports import ridethrough as rt

    n = 4000
    dt = 1e-3
    tel = np.zeros(n, dtype=[("cycle", "<i8"), ("state", "i1"), ("target_m", "<f8"), ("measured_m", "<f8"),
                             ("feedback_new", "i1")])
    tel["cycle"] = np.arange(n)
    tel["state"] = rt.RUNNING_CODE
    tel["feedback_new"] = 1
    events = []
    for i, c in enumerate(range(100, 3900, 30)):  # 127 stalls, the error after stall i grows with i
        tel["measured_m"][c:c + 5] = -1e-6 * (i + 1)
        events.append({"kind": "stall", "cycle": c, "running_cycle": c, "lateness_s": 0.01,
                       "missed_cycles": 10, "injected": i == 3})
    out = rt.stall_metrics(tel, events, dt)
    assert out["stalls_recorded"] == 127
    listed = out["stalls"]
    assert len(listed) == rt.MAX_LISTED + 1 == out["stalls_listed"]
    assert [s["cycle"] for s in listed] == sorted(s["cycle"] for s in listed)
    assert any(s["injected"] and s["cycle"] == 190 for s in listed)
    worst = sorted(s["peak_error_m"] for s in listed if not s["injected"])
    assert worst[0] == pytest.approx(1e-6 * (127 - rt.MAX_LISTED + 1))
    assert out["peak_error_max_m"] == pytest.approx(127e-6)
