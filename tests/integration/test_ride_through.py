"""Riding through controller stalls and late feedback: the demo case in lockstep (issue 11, item 3).

The demo case (``hybrid_vrths_elcentro.toml``: vRTHS partition, El Centro 100 %, OSI K 2 / D 15,
default rig) with the demo's ride-through limits (``controller.commands.demo``), on the in-process rig, the
record shortened to its first 8 s (the strong motion; + 1 s free vibration). Stalls of S = 5, 10, 20
and 50 ms are injected at the instant of the highest target velocity between 2 and 5 s (a held valve
command does the most harm there), under the demo's law (the rig's P loop) and the seed's PID + MCS.

The bounds are the issue's: DONE, J2 <= 2 x the stall-free J2 + 1 pp, and never above the
uncompensated run (both computed here, once per session). With 30 % of the feedback 1-2 cycles late
the case must stay DONE; we also hold it to the stall bound (OSI must keep identifying).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from controller.commands.demo import DEMO_RIG_WATCHDOG_S, DEMO_SAFETY, scenario_path
from controller.commands.runner import run_test
from controller.config.testdef import load_test
from controller.runtime.telemetry import FRAME_DTYPE, FRAMES_BIN, read_telemetry
from rths_common.link import bus as busmod
from rths_common.link.codec import load_database

pytestmark = pytest.mark.integration

DT_S = 1e-3
OSI = scenario_path("hybrid_vrths_elcentro.toml")
NONE = scenario_path("hybrid_vrths_elcentro_none.toml")
SHORT = {"hybrid.duration_s": 6.0, "hybrid.pad_s": 0.5}
STALLS_MS = (5, 10, 20, 50)
RUNNING = 3


def run_case(path: Path, law: str, faults: list[str], run_dir: Path, **bus_extra):
    cfg = load_test(path, {"output.report": False, "output.can_log": "none", "test.clock": "lockstep",
                           "control.law": law, **DEMO_SAFETY, **SHORT}, faults=faults)
    extra = {"rate_hz": 1000.0, "watchdog_s": DEMO_RIG_WATCHDOG_S, **bus_extra}
    spec = dataclasses.replace(busmod.resolve("rigsim", "default"), extra=tuple(extra.items()))
    _, metrics = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=path.parent, realtime_privileges=False,
                          run_dir=run_dir)
    return metrics


@pytest.fixture(scope="session")
def reference_runs(tmp_path_factory):
    """Per law, computed on first use: the stall-free OSI and uncompensated runs, and the stall instant."""
    cache: dict[str, dict] = {}
    base = tmp_path_factory.mktemp("ride_through")

    def get(law: str) -> dict:
        if law not in cache:
            osi = run_case(OSI, law, [], base / f"{law}-osi")
            none = run_case(NONE, law, [], base / f"{law}-none")
            assert osi["final_state"] == none["final_state"] == "DONE"
            tel = read_telemetry(base / f"{law}-osi")
            target = tel["target_m"][tel["state"] == RUNNING]
            lo, hi = int(2.0 / DT_S), int(5.0 / DT_S)
            j = lo + int(np.argmax(np.abs(np.diff(target[lo:hi + 1]))))
            cache[law] = {"osi": osi, "none": none, "at_s": round(j * DT_S, 3)}
        return cache[law]

    return get


def _command_ticks(run_dir: Path) -> np.ndarray:
    """cycle_count of every RTHS_Command the controller sent (frames.bin)."""
    db = load_database()
    msg = db.get_message_by_name("RTHS_Command")
    frames = np.fromfile(run_dir / FRAMES_BIN, dtype=FRAME_DTYPE)
    sent = frames[(frames["rx"] == 0) & (frames["id"] == msg.frame_id)]
    return np.array([msg.decode(bytes(f["data"][:f["dlc"]]))["cycle_count"] for f in sent], dtype=np.int64)


def _check_bounds(m: dict, ref: dict) -> None:
    assert m["final_state"] == "DONE", (m.get("abort_reason"), m.get("abort_detail"))
    j2, j2_free, j2_none = m["rths"]["J2_pct"], ref["osi"]["rths"]["J2_pct"], ref["none"]["rths"]["J2_pct"]
    assert j2 <= 2.0 * j2_free + 1.0, (j2, j2_free)
    assert j2 <= j2_none, (j2, j2_none)


def _stall_case(law: str, stall_ms: int, reference_runs, tmp_path: Path) -> None:
    ref = reference_runs(law)
    fault = f"stall:at_s={ref['at_s']},duration_s={stall_ms / 1e3}"
    m = run_case(OSI, law, [fault], tmp_path / "run")
    _check_bounds(m, ref)
    # the stall happened: the loop skipped S deadlines once, and the command's tick carried them
    (stall,) = m["ride_through"]["stalls"]
    assert stall["missed_cycles"] == stall_ms and stall["injected"]
    assert abs(stall["record_t_s"] - ref["at_s"]) < DT_S
    jumps = np.diff(_command_ticks(tmp_path / "run"))
    assert sorted(jumps[jumps > 1].tolist()) == [stall_ms + 1]
    # ... and the rig moved on without commands while the test paused: the error jumped
    assert stall["peak_error_m"] > 2.0 * stall["peak_error_before_m"], stall


@pytest.mark.parametrize("stall_ms", STALLS_MS)
def test_demo_case_rides_through_a_stall(stall_ms, reference_runs, tmp_path):
    _stall_case("pid", stall_ms, reference_runs, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("stall_ms", STALLS_MS)
def test_demo_case_with_pid_mcs_rides_through_a_stall(stall_ms, reference_runs, tmp_path):
    _stall_case("mcs_pid", stall_ms, reference_runs, tmp_path)


@pytest.mark.parametrize("law", ["pid", pytest.param("mcs_pid", marks=pytest.mark.slow)])
def test_demo_case_stays_done_with_30_percent_late_feedback(law, reference_runs, tmp_path):
    ref = reference_runs(law)
    m = run_case(OSI, law, ["late_feedback:fraction=0.3,max_cycles=2,seed=0"], tmp_path / "run")
    _check_bounds(m, ref)
    rt = m["ride_through"]
    assert 0.25 < rt["no_new_feedback_fraction"] < 0.35, rt  # the injection acted, as seen in real time
    tel = read_telemetry(tmp_path / "run")
    running = tel["state"] == RUNNING
    # OSI kept identifying (with 1-2 repeated samples treated as missing it made no update at all)
    assert tel["comp_updates"][running][-1] > 0.5 * running.sum() / 2


@pytest.mark.parametrize("stall_ms", [4, 8])
def test_demo_case_stays_done_on_a_machine_that_stops_every_100_ms(stall_ms, reference_runs, tmp_path):
    """The pattern a VM under its host's CPU quota shows here under load (throttle: a stall every
    100 ms, 55 of them in the record): DONE, and never-worse in issue 13's form (<= 0.1 x the
    uncompensated J2). The single-stall bound is not asserted: 55 stalls are not one."""
    ref = reference_runs("pid")
    m = run_case(OSI, "pid", [f"throttle:stall_s={stall_ms / 1e3},at_s=1.0"], tmp_path / "run")
    assert m["final_state"] == "DONE", (m.get("abort_reason"), m.get("abort_detail"))
    assert m["ride_through"]["stalls_total"] == 55  # t = 1.0, 1.1, ... 6.4 s of the 6.5 s record
    assert m["rths"]["J2_pct"] <= 0.1 * ref["none"]["rths"]["J2_pct"], m["rths"]["J2_pct"]


@pytest.mark.slow
def test_osi_as_published_survives_a_throttled_machine_through_its_health_monitor(tmp_path):
    """The published case's third safeguard: on the whole record with a stall every 100 ms the
    method without the health monitor diverges (tracking-limit abort 16 s in); with it, DONE."""
    path = scenario_path("hybrid_vrths_elcentro_osi_as_published.toml")
    cfg = load_test(path, {"output.report": False, "output.can_log": "none", "test.clock": "lockstep",
                           **DEMO_SAFETY}, faults=["throttle:stall_s=0.008,at_s=1.0"])
    spec = dataclasses.replace(busmod.resolve("rigsim", "default"),
                               extra=(("rate_hz", 1000.0), ("watchdog_s", DEMO_RIG_WATCHDOG_S)))
    _, m = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=path.parent, realtime_privileges=False,
                    run_dir=tmp_path / "run")
    assert m["final_state"] == "DONE", (m.get("abort_reason"), m.get("abort_detail"))
    assert m["rths"]["J2_pct"] < 0.6 * 32.1  # well below the uncompensated case (32.1 %, docs/osi.md)


def test_without_the_valve_hold_a_20_ms_stall_breaks_the_bound(reference_runs, tmp_path):
    """The rig's valve hold is what rides a stall through: holding the last command until the
    watchdog (valve_hold_s = 0) moves the piston on at the held velocity (0.23 m/s here)."""
    ref = reference_runs("pid")
    m = run_case(OSI, "pid", [f"stall:at_s={ref['at_s']},duration_s=0.02"], tmp_path / "run", valve_hold_s=0.0)
    assert m["final_state"] == "DONE"
    assert m["rths"]["J2_pct"] > 2.0 * ref["osi"]["rths"]["J2_pct"] + 1.0
    # 20 ms at the held velocity: the piston ends more than 3 mm past the paused target
    assert m["ride_through"]["stalls"][0]["peak_error_m"] > 3e-3


def test_law_is_told_once_at_the_first_measurement_after_the_gap(monkeypatch, tmp_path):
    """The MCS restarts its reference model when the measurement taken after the gap arrives: the
    cycle after the one that resumed (that one still reads the answer to the command before)."""
    from controller.control.law import DisplacementLaw

    steps, calls = [0], []
    step, interrupted = DisplacementLaw.step, DisplacementLaw.interrupted

    def count_step(self, *args, **kwargs):
        steps[0] += 1
        return step(self, *args, **kwargs)

    def spy(self):
        calls.append(steps[0])  # law steps so far = index of the cycle being computed
        interrupted(self)

    monkeypatch.setattr(DisplacementLaw, "step", count_step)
    monkeypatch.setattr(DisplacementLaw, "interrupted", spy)
    monkeypatch.setitem(SHORT, "hybrid.duration_s", 1.0)
    m = run_case(OSI, "mcs_pid", ["stall:at_s=0.5,duration_s=0.01"], tmp_path / "run")
    assert m["final_state"] == "DONE"
    resumed = m["ride_through"]["stalls"][0]["cycle"]
    assert calls == [resumed + 1]


@pytest.mark.parametrize("passed", [None, 0, 3])
def test_osi_gets_two_repeated_samples_as_they_are_and_longer_runs_as_missing(monkeypatch, tmp_path, passed):
    """Late feedback in runs of up to 5 cycles: OSI's nan_inputs count the stale cycles beyond the
    first ``stale_cycles_passed`` (default 2) of each run, deterministically."""
    monkeypatch.setitem(SHORT, "hybrid.duration_s", 1.0)
    if passed is not None:
        monkeypatch.setitem(SHORT, "compensation.params.stale_cycles_passed", passed)
    n_passed = 2 if passed is None else passed
    m = run_case(OSI, "pid", ["late_feedback:fraction=0.1,max_cycles=5,seed=2"], tmp_path / "run")
    assert m["final_state"] == "DONE"
    tel = read_telemetry(tmp_path / "run")
    running = tel["state"] == RUNNING
    stale = (tel["feedback_new"][running] == 0).astype(int)
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, stale, 0])).reshape(-1, 2), axis=1).ravel()
    assert runs.max() >= 4 and (runs <= 2).sum() > 10  # both kinds happened
    assert int(tel["comp_nan_inputs"][running][-1]) == int(np.sum(np.maximum(runs - n_passed, 0)))


def test_jitter_is_what_the_timing_telemetry_and_the_late_indication_see(monkeypatch, tmp_path):
    """Lockstep jitter: the lateness is recorded (not waited for); beyond half a period it is a late
    cycle for the safety checks, beyond a period a stall whose deadlines the tick carries."""
    monkeypatch.setitem(SHORT, "hybrid.duration_s", 1.0)
    m = run_case(OSI, "pid", ["jitter:max_s=0.003,fraction=0.05,seed=1"], tmp_path / "run")
    assert m["final_state"] == "DONE"
    tel = read_telemetry(tmp_path / "run")
    late_us = tel["lateness_us"][tel["state"] == RUNNING]
    assert 0.03 < np.mean(late_us > 0) < 0.07 and late_us.max() <= 3000.0
    assert m["timing"]["missed_cycles"] == int(np.sum(late_us > 500.0))  # late_fraction 0.5
    assert m["indications"]["late_cycle"] > 0
    skipped = int(np.sum(late_us // 1000.0))
    assert m["ride_through"]["missed_cycles"] == skipped > 0
    jumps = np.diff(_command_ticks(tmp_path / "run"))
    assert int(np.sum(jumps[jumps > 1] - 1)) == skipped
